"""``Team.step`` on plain tensors: the inner loop of the long tabular runs (Figs. 2, 4, 6).

At the batch sizes of the paper's protocols (tens of runs), a step of ``Team.step`` costs more in
TensorDicts and TorchRL's ``env.step`` checks and copies than in its own arithmetic
(benchmarks/README.md). :class:`FusedTeamLoop` runs the same modules, draws and arithmetic on plain tensors
through the env's :meth:`~hysteretic_torchrl.envs.MultiAgentEnv.tensor_step`, and a test checks
it against ``Team.step`` (+ ``step_mdp`` + ``maybe_reset``) bit for bit.
"""

from __future__ import annotations

import inspect
import math
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Protocol

import torch

from hysteretic_torchrl.engine import compilers
from hysteretic_torchrl.engine.teams import Team
from hysteretic_torchrl.engine.threads import in_callers_mode, usable_cpus
from hysteretic_torchrl.envs import MultiAgentEnv, TensorStep
from hysteretic_torchrl.modules.exploration import _Exploration
from hysteretic_torchrl.objectives import AsymmetricTDLoss
from hysteretic_torchrl.objectives.asymmetric_td import Transition, Update, apply_update_

# Steps traced into one compiled call. Replayed from C a call costs next to nothing, and more
# steps a call only make a longer first build: fig4's block builds in 2.5x less time at 1 than
# at 4 and runs no slower (benchmarks/README.md, "The first run").
UNROLL = 1
# Inductor's CPU code gathers table rows lane by lane into vectors: for rows of a few actions
# the scalar code is the faster (fig4's independent learners, 5 actions), for wider rows the
# vector code (its centralized learner, 25; benchmarks/README.md). The "auto" build.
SIMD_MIN_ACTIONS = 8
# Inductor's options of each C++ build of a block. "rows": vector code over the batch's rows
# only. Its loops run in the buffers' own order, not reordered after the inputs' strides, so
# that a matrix game's `exp` runs over the trials, not over the 3 actions of the tables'
# innermost dim; and loops shorter than a vector (agents, actions) stay scalar instead of
# masked. The fastest for the matrix games and fig4, slower for fig6's gathers
# (benchmarks/README.md). Its scalar tails' `exp` is libm's, the vector loops' Sleef's, and
# eager's MKL's: each may differ from the others in the last bit (benchmarks/README.md).
BUILDS: dict[str, dict] = {
    "scalar": {"cpp.simdlen": 1},  # no vector ISA has 1 lane
    "vector": {},
    "rows": {"pick_loop_orders": False, "cpp.enable_loop_tail_vec": False},
}
# Inductor compiles one graph at a time (its config is global): loops in threads take turns.
_COMPILING = threading.Lock()
# A block that runs natively has its draws made in chunks, the next chunk in a helper thread
# while the kernel steps through the one before (benchmarks/README.md).
PREFETCH_CHUNKS = 8
_HELPERS: list[ThreadPoolExecutor] = []  # the helper threads, made at first use
_HELPERS_LOCK = threading.Lock()


class Kernel(Protocol):
    """A compiled block: ``kernel(leaves, calls)`` makes ``calls`` calls on ``leaves``."""

    native: bool

    def __call__(self, args: Sequence[Any], calls: int) -> None: ...


class FusedTeamLoop:
    """``Team.step`` + ``step_mdp`` (+ ``maybe_reset``) of a tabular team, on plain tensors.

    Per step it composes the team's pure functions, the ones ``Team.step`` runs: the learner's
    action values (and policy, where it keeps one), the explorer's
    :meth:`~hysteretic_torchrl.modules.EpsilonGreedy.select`, the env's
    :meth:`~hysteretic_torchrl.envs.MultiAgentEnv.tensor_step`, the learner's
    :meth:`~hysteretic_torchrl.objectives.AsymmetricTDLoss.td_step` and the explorer's
    ``next_state``. It holds no rule of its own, so any learner of the registry runs here, and
    the results are those of ``Team.step`` bit for bit on CPU; what goes is most of the
    per-step cost. A learner that overrides ``update_`` instead of ``td_step`` is refused.

    With ``compile=True``, ``unroll`` steps at a time run as one compiled kernel that reads
    their draws from the block's (the draws stay with the modules' generators, drawn a block
    at a time) and writes everything the steps change in place: the learner's tables (a
    functional graph would copy them at every call), the env's and the explorer's states, the
    observation, the totals and the kept values. The kernel comes from the first compiled path
    that runs here (:mod:`~hysteretic_torchrl.engine.compilers`). On the native path (the torch
    releases it was tested on) the block is traced once at its first call, compiled by
    Inductor, then called without ``torch.compile``'s guards, whose checks cost about as much
    as the kernel here, its C calls replayed with the scratch buffers allocated once; the loop
    holds the modules' tensors it was traced with (``epsilon``, ``alpha``, ``beta``,
    ``gamma``, the env's tables), which the kernel reads as arguments, so loops whose modules
    differ only in those values share one kernel, kept on disk for later runs
    (:mod:`~hysteretic_torchrl.engine.private.block_store`). Elsewhere the block goes through
    ``torch.compile``, else runs eager, with one line on stderr saying so. Compiling takes ~5-60
    s once and cuts the step's cost several times on CPU; every kernel's first call is checked
    on copies against the eager steps, and the results are the eager ones bit for bit, except
    that the ball balancing reward's ``exp`` may differ in the last bit. The steps are pure
    functions but for the writes, so a path that fails loses nothing.

    Args:
        team: a team of :func:`~hysteretic_torchrl.engine.teams.make_team` in an env with a
            step on plain tensors.
        compile: run the step as a compiled graph.
        tally: what to count per step, ``tally(out) -> (x_1, ..., x_k)`` from the step's
            :class:`~hysteretic_torchrl.envs.TensorStep`; :meth:`run` adds the ``x_i`` of
            every step into its ``totals``. Counted inside the step (and its compiled kernel),
            this costs nothing like a per-step ``record`` call, whose ops run one by one.
        announce: where to say, in one line, that the step is being compiled (e.g. a
            progress bar's ``write``); None: say nothing.
        keep: what to keep of every step, ``keep(out) -> (y_1, ..., y_k)``; :meth:`run`
            writes step ``t``'s ``y_i`` to row ``t`` of its ``kept[i]``.
        unroll: steps per compiled call (a divisor of the block's steps is used: their gcd).
        prefetch: once the blocks run natively (:attr:`native`), make a block's draws in
            chunks, each chunk's in a helper thread while the kernel steps through the chunk
            before: the same draws of the same generators in the same order, so the same
            results, with the draws' time off the loop's, on a CPU of their own. Not done
            where the env, explorer and learner do not each draw from their own generator.
        store: keep the compiled blocks that run natively on disk, and load them from there
            in later runs (:mod:`~hysteretic_torchrl.engine.private.block_store`); False: every
            block from Inductor (its own disk cache still serves).
        build: Inductor's C++ for the kernel, one of :data:`BUILDS`: ``"scalar"``,
            ``"vector"``, ``"rows"`` (vector code over the batch's rows, short loops scalar),
            or ``"auto"``: scalar below :data:`SIMD_MIN_ACTIONS` actions, vector from there.
            Only the speed differs (and, in a scalar ``exp``, the last bit of its value).

    Raises:
        TypeError: the env has no step on plain tensors, or the learner or explorer has no pure
            step (a subclass that overrides ``update_``/``forward`` only).
        ValueError: ``unroll`` is below 1, or ``build`` is not a build.

    Examples:
        >>> import torch
        >>> from functools import partial
        >>> from hysteretic_torchrl.envs import PursuitEnv
        >>> from hysteretic_torchrl.modules import EpsilonGreedy
        >>> from hysteretic_torchrl.engine.teams import make_team
        >>> team = make_team(PursuitEnv, ["hysteretic"], runs=2, alpha=0.1, beta=0.01,
        ...                  gamma=0.9, explorer=partial(EpsilonGreedy, 0.1), seed=0,
        ...                  device=torch.device("cpu"))
        >>> captures = torch.zeros(1, 2, dtype=torch.long)
        >>> def count(out):
        ...     return (out.info["captures"].view(1, 2),)
        >>> with torch.inference_mode():
        ...     observation = team.env.reset()["agents", "observation"]
        ...     loop = FusedTeamLoop(team, tally=count)
        ...     observation = loop.run(observation, 1000, totals=(captures,))
        >>> observation.shape, captures.shape
        (torch.Size([1, 2, 2]), torch.Size([1, 2]))
    """

    def __init__(
        self,
        team: Team,
        compile: bool = False,
        tally: Callable[[TensorStep], tuple[torch.Tensor, ...]] | None = None,
        announce: Callable[[str], None] | None = None,
        keep: Callable[[TensorStep], tuple[torch.Tensor, ...]] | None = None,
        unroll: int = UNROLL,
        prefetch: bool = False,
        store: bool = True,
        build: str = "auto",
    ) -> None:
        _check_runnable(team)
        if unroll < 1:
            raise ValueError(f"unroll must be at least 1, got {unroll}")
        if build != "auto" and build not in BUILDS:
            raise ValueError(f"build must be 'auto' or one of {sorted(BUILDS)}, got {build!r}")
        if build == "auto":
            build = "scalar" if team.q_table.n_actions < SIMD_MIN_ACTIONS else "vector"
        self.build = build
        self.announce = announce
        self.team = team
        self.tally = tally
        self.explore = team.explorer
        self.batch = team.q_table.batch_size
        q_table = team.q_table
        self._values_shape = (*self.batch, q_table.n_agents, q_table.n_actions)  # action_values'
        self.n_envs = team.env.batch_size.numel()
        self.n_agents = team.env.n_agents
        self.keep = keep
        self.unroll = unroll
        self._unroll = 1
        self._compiling = compile
        self._kernels: dict[tuple, Kernel] = {}
        self.prefetch = prefetch and _distinct_generators(team)
        self.store = store
        self.block_name: str | None = None  # the stored name of the last block compiled
        self._draws: dict[int, tuple[torch.Tensor | None, ...]] = {}  # own_draws'

    @property
    def native(self) -> bool:
        """Whether the loop's blocks run as C calls without the GIL (compiled, each kernel's
        calls replayed: :class:`~hysteretic_torchrl.engine.private.native.CompiledBlock`), so
        that loops in other threads step meanwhile."""
        kernels = self._kernels.values()
        return self._compiling and bool(kernels) and all(k.native for k in kernels)

    def _pure_step(
        self,
        tensors: dict[str, torch.Tensor],
        explore_state: tuple[torch.Tensor, ...],
        observation: torch.Tensor,
        state: tuple[torch.Tensor, ...],
        u: torch.Tensor,
        draws: torch.Tensor | None,
        learner_draws: torch.Tensor | None,
        totals: tuple[torch.Tensor, ...],
    ) -> tuple[TensorStep, Update, tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]]:
        """One step from the draws, mutating nothing: the env's step, the learner's writes, the
        explorer's next state and ``totals`` plus this step's tally (``Team.step``'s order)."""
        learner, explore, env = self.team.loss, self.explore, self.team.env
        # TabularActor.forward
        values = learner.action_values(tensors, observation)
        greedy = learner.policy_action(tensors, observation)
        action = learner.env_action(explore.select(values, u, explore_state, greedy))
        out = env.tensor_step(state, action.view(self.n_envs, -1), draws)
        # AsymmetricTDLoss.update_ on the transition env.step writes
        shape = (*self.batch, self.n_agents)
        continues = None if out.terminated is None else ~out.terminated.view(*self.batch, 1)
        done = None if out.done is None else out.done.view(*self.batch, 1)
        transition = Transition(
            observation,
            action,
            out.reward.view(shape),
            out.next_observation.view(shape),
            continues,
            done,
            learner_draws,
        )
        _, update = learner.td_step(tensors, transition)
        if self.tally is not None:
            tally = self.tally(out)
            totals = tuple(t + x.view(t.shape) for t, x in zip(totals, tally, strict=True))
        return out, update, explore.next_state(explore_state), totals

    def _advance(
        self,
        flat: dict[str, torch.Tensor],
        carried: tuple,
        u: torch.Tensor,
        draws: torch.Tensor | None,
        learner_draws: torch.Tensor | None,
        in_graph: bool = False,
    ) -> tuple[TensorStep, tuple]:
        """One step from ``carried = (explore_state, observation, state, totals)``: the pure
        step, the learner's writes applied to its ``flat`` tensors (``in_graph``: in a graph
        that Inductor compiles, see :func:`apply_update_`); returns the step and what the next
        one carries."""
        explore_state, observation, state, totals = carried
        tensors = {name: x.view(self._shapes[name]) for name, x in flat.items()}
        out, update, explore_state, totals = self._pure_step(
            tensors, explore_state, observation, state, u, draws, learner_draws, totals
        )
        # The learner's tensors are written flat, so that in a compiled block the writes
        # mutate the kernel's inputs themselves, not views of them (copied whole at each step).
        apply_update_(flat, update, in_graph=in_graph)
        return out, (explore_state, out.observation.view(observation.shape), out.state, totals)

    def _block(self, carry: tuple, blocks: tuple) -> list:
        """``unroll`` steps of a block from its step ``t`` on (the :meth:`run` of a compiled
        loop), everything written in place: the learner's tensors, and the explorer's state,
        the observation, the env's state, the totals and ``t`` in ``carry``; every step's
        :attr:`keep` values into row ``t`` of ``blocks``' kept tensors. The steps read their
        draws from row ``t`` of the block's, so one compiled call serves every call of the
        block."""
        flat, *carried, t = carry
        u_block, draws_block, learner_block, kept = blocks
        now = tuple(carried)
        for k in range(self._unroll):
            at = (t + k).view(1)

            def row(block: torch.Tensor | None, at: torch.Tensor = at) -> torch.Tensor | None:
                return None if block is None else block.index_select(0, at)[0]

            out, now = self._advance(
                flat, now, row(u_block), row(draws_block), row(learner_block), in_graph=True
            )
            if self.keep is not None:
                for buffer, value in zip(kept, self.keep(out), strict=True):
                    buffer.index_copy_(0, at, value.unsqueeze(0))
        olds, news = _leaves(tuple(carried)), _leaves(now)
        for old, new in zip(olds, news, strict=True):
            old.copy_(new)
        t.add_(self._unroll)
        return []

    def _compiled(self, args: tuple, leaves: list) -> Kernel | None:
        """:meth:`_block` on ``args`` (``leaves``: theirs) through the first compiled path that
        runs here (:mod:`~hysteretic_torchrl.engine.compilers`), checked at its first call
        against the eager steps; None: eager (each path that failed said so in one line)."""

        skeleton = _unflatten(args, [None] * len(leaves))  # the structure, not the tensors

        def reference(*flat: Any) -> list:
            return self._block(*_unflatten(skeleton, list(flat)))

        cpu = self.team.env.device.type == "cpu"
        name = compilers.path(cpu=cpu)
        while name != "eager":
            try:
                kernel = self._build(name, args, leaves, reference)
                problem = compilers.agrees(kernel, reference, leaves)
            except Exception as error:  # a backend failure: any exception type
                problem = compilers.short(error)
            if problem is None:
                compilers.settled(name, cpu)
                return kernel
            self.block_name = None
            name = compilers.failed(name, problem, cpu)
        compilers.settled(name, cpu)
        return None

    def _build(self, name: str, args: tuple, leaves: list, reference: Callable) -> Kernel:
        """The block compiled through path ``name`` (``native`` or ``torch.compile``)."""
        options = BUILDS[self.build]
        if name == "torch.compile":
            return compilers.GuardedBlock(reference, dict(options))

        def announce() -> None:
            if self.announce is not None:
                self.announce(
                    f"compiling the step of {', '.join(self.team.learners)} once, ~5-60 s "
                    "(kept on disk for later runs of the same shapes)"
                )

        from hysteretic_torchrl.engine import private  # private torch: only when asked

        build = private.compiler()
        kernel, self.block_name = build.compile_block(
            self._block, args, leaves, options, store=self.store, announce=announce
        )
        return kernel

    def _kernel(self, args: tuple, leaves: list) -> Kernel | None:
        """The compiled block for inputs shaped like ``args`` (``leaves``: theirs, as
        :func:`_leaves` lists them; built at the first call); None: run eager."""
        key = tuple(
            (x.shape, x.stride(), x.dtype) if isinstance(x, torch.Tensor) else x for x in leaves
        )
        kernel = self._kernels.get(key)
        if kernel is None:
            with _COMPILING:
                kernel = self._compiled(args, leaves)
            if kernel is None:
                self._compiling = False
                return None
            self._kernels[key] = kernel
        return kernel

    def run(
        self,
        observation: torch.Tensor,
        steps: int,
        record: Callable[[TensorStep], None] | None = None,
        totals: tuple[torch.Tensor, ...] = (),
        kept: tuple[torch.Tensor, ...] = (),
        draws: tuple[torch.Tensor | None, ...] | None = None,
    ) -> torch.Tensor:
        """``steps`` steps from ``observation`` ``[*batch, n_agents]`` (the env's current
        state). The tally of every step is added into ``totals`` (one tensor per value of the
        loop's ``tally``, each value viewed as its total's shape), and the :attr:`keep` values
        of step ``t`` are written to ``kept[i][t]`` (one ``[steps, ...]`` tensor per value).
        ``record(out)`` sees every step's :class:`~hysteretic_torchrl.envs.TensorStep` (flat
        over the batch); it runs in Python, so a loop given one runs eager. ``draws``: the
        block's draws (the explorer's, the env's, the learner's, as :meth:`block_draws` makes
        them), made by the caller; None: the loop makes them. Returns the observation to act
        on next."""
        if (self.tally is None) != (not totals):
            raise ValueError("pass totals exactly when the loop has a tally")
        if (self.keep is None) != (not kept):
            raise ValueError("pass kept exactly when the loop keeps values")
        if any(buffer.shape[0] != steps for buffer in kept):
            raise ValueError(f"each kept tensor needs one row per step ({steps})")
        env = self.team.env
        # Every draw of the block at once (or chunk by chunk, made ahead), from the same
        # generators: on CPU a draw of [steps, *shape] is the steps draws of [*shape] one after
        # the other, bit for bit (tested), and two calls per block instead of per step save
        # ~15 us a step. (CUDA's Philox streams differ between the two: there the run is
        # reproducible but not Team.step's; chunks are only made for CPU's native blocks.)
        compiled = self._compiling and record is None
        if compiled:
            self._unroll = math.gcd(steps, self.unroll)  # what the kernel traces
        chunks = self._chunks(steps) if compiled and draws is None else [steps]
        if draws is None:
            draws = self.own_draws(chunks[0])
        if len(chunks) > 1:  # the block's draws, its first chunk's made
            draws = tuple(_rows(x, steps) for x in draws)
        blocks = (*draws, tuple(kept))
        carry = self._carry(observation, totals)
        kernel, leaves = None, []
        if compiled:
            leaves = _leaves((carry, blocks))
            kernel = self._kernel((carry, blocks), leaves)
        if kernel is None:  # eager: the steps one by one, on views of the block's draws
            for i in range(1, len(chunks)):
                self._fill(draws, chunks, i)
            flat, *now, _ = carry
            now = tuple(now)
            u_block, draws_block, learner_block, _ = blocks
            for t in range(steps):
                out, now = self._advance(
                    flat,
                    now,
                    u_block[t],
                    None if draws_block is None else draws_block[t],
                    None if learner_block is None else learner_block[t],
                )
                if self.keep is not None:
                    for buffer, value in zip(kept, self.keep(out), strict=True):
                        buffer[t] = value
                if record is not None:
                    record(out)
            explore_state, observation, state, running = now
        else:
            self._run_kernel(kernel, leaves, draws, chunks)
            _, explore_state, observation, state, running, _ = carry
        self.explore.set_explore_state(explore_state)
        env.set_tensor_state(state)
        for total, value in zip(totals, running, strict=True):
            total.copy_(value)
        return observation

    def _carry(self, observation: torch.Tensor, totals: tuple[torch.Tensor, ...]) -> tuple:
        """What the steps carry from one to the next: the learner's tensors (flat views, the
        block writes them in place) and copies of the rest (contiguous, so that every call of
        the compiled block sees the same layout)."""
        tensors = self.team.loss.learner_tensors()
        self._shapes = {name: x.shape for name, x in tensors.items()}
        return (
            {name: x.view(-1) for name, x in tensors.items()},
            tuple(t.clone() for t in self.explore.explore_state()),
            observation.clone(),
            tuple(t.clone() for t in self.team.env.tensor_state()),
            tuple(t.contiguous().clone() for t in totals),
            torch.zeros((), dtype=torch.int64, device=observation.device),
        )

    def prepare(
        self,
        observation: torch.Tensor,
        steps: int,
        draws: tuple[torch.Tensor | None, ...],
        totals: tuple[torch.Tensor, ...] = (),
        kept: tuple[torch.Tensor, ...] = (),
    ) -> bool:
        """Build (or load) the compiled block that :meth:`run` calls on arguments shaped like
        these, without stepping: the kernel is traced and checked on copies, so nothing the
        steps change is written, and no generator draws (``draws``: a block's, e.g. an
        earlier block's, as :meth:`block_draws` makes them). A thread may prepare a loop
        while other loops step. Returns whether the block runs natively."""
        if not self._compiling:
            return False
        self._unroll = math.gcd(steps, self.unroll)
        args = (self._carry(observation, totals), (*draws, tuple(kept)))
        self._kernel(args, _leaves(args))
        return self.native

    def block_draws(
        self, steps: int, out: tuple[torch.Tensor | None, ...] | None = None
    ) -> tuple[torch.Tensor | None, ...]:
        """The draws of ``steps`` steps, each ``[steps, ...]`` (None where none is drawn):
        the explorer's, the env's and the learner's, in that order (what :meth:`run`
        reads). ``out``: an earlier block's draws of as many steps, to draw into."""
        team = self.team
        out = out or (None, None, None)
        return (
            self.explore.uniforms(self._values_shape, steps, out[0]),
            team.env.tensor_draws(steps, out[1]),
            team.loss.learner_draws(steps, out[2]),
        )

    def own_draws(self, steps: int) -> tuple[torch.Tensor | None, ...]:
        """:meth:`block_draws` into the loop's own tensors, the same ones at every block of
        ``steps`` steps (a block's draws run to megabytes: fresh ones would cost their pages'
        faults each time, and move the replayed kernel's pointers); overwritten by the next
        call."""
        draws = self.block_draws(steps, self._draws.get(steps))
        self._draws = {steps: draws}  # one size at a time: the runner's blocks
        return draws

    def _chunks(self, steps: int) -> list[int]:
        """The steps of each chunk of a block whose draws are made a chunk ahead (each a
        multiple of the steps per kernel call); ``[steps]``: drawn at once."""
        if not (self.prefetch and self.native):
            return [steps]
        units = steps // self._unroll
        n = min(PREFETCH_CHUNKS, units)
        return [self._unroll * (units // n + (i < units % n)) for i in range(n)]

    def _fill(
        self,
        draws: tuple[torch.Tensor | None, ...],
        chunks: list[int],
        i: int,
    ) -> None:
        """Make chunk ``i``'s draws into its rows of the block's ``draws``."""
        start = sum(chunks[:i])
        made = self.block_draws(chunks[i])
        for block, chunk in zip(draws, made, strict=True):
            if block is not None:
                block[start : start + chunks[i]].copy_(chunk)

    def _run_kernel(
        self,
        kernel: Kernel,
        leaves: list,
        draws: tuple[torch.Tensor | None, ...],
        chunks: list[int],
    ) -> None:
        """The block's kernel calls, chunk by chunk, each chunk's draws made in a helper
        thread while the kernel runs the chunk before (one chunk: at once)."""
        if len(chunks) == 1:
            kernel(leaves, chunks[0] // self._unroll)
            return
        with _HELPERS_LOCK:
            if not _HELPERS:
                _HELPERS.append(ThreadPoolExecutor(usable_cpus(), thread_name_prefix="draws"))
        fill = in_callers_mode(self._fill)
        pending: Future | None = None
        try:
            for i, steps in enumerate(chunks):
                if i + 1 < len(chunks):
                    pending = _HELPERS[0].submit(fill, draws, chunks, i + 1)
                kernel(leaves, steps // self._unroll)
                if pending is not None:
                    pending.result()
                    pending = None
        finally:  # the helper is done with the block's tensors before they are let go
            if pending is not None:
                pending.exception()


def _leaves(tree: Any, out: list | None = None) -> list:
    """``pytree.tree_leaves(tree)`` (a None is a leaf) for the tuples, dicts, tensors and
    Nones of a block's arguments, in a fraction of its time (it runs at every block)."""
    out = [] if out is None else out
    if type(tree) in (tuple, list):
        for x in tree:
            _leaves(x, out)
    elif type(tree) is dict:
        for x in tree.values():
            _leaves(x, out)
    else:
        out.append(tree)
    return out


def _unflatten(tree: Any, flat: list) -> Any:
    """``tree`` (of :func:`_leaves`' containers) with its leaves replaced by ``flat``'s, in
    :func:`_leaves`' order."""
    it = iter(flat)

    def rebuild(x: Any) -> Any:
        if type(x) in (tuple, list):
            return type(x)(rebuild(y) for y in x)
        if type(x) is dict:
            return {k: rebuild(v) for k, v in x.items()}
        return next(it)

    return rebuild(tree)


def _rows(x: torch.Tensor | None, steps: int) -> torch.Tensor | None:
    """A ``[steps, ...]`` tensor whose first rows are ``x``'s (the rest left to fill)."""
    if x is None:
        return None
    block = torch.empty((steps, *x.shape[1:]), dtype=x.dtype, device=x.device)
    block[: x.shape[0]].copy_(x)
    return block


def _distinct_generators(team: Team) -> bool:
    """Whether the env, the explorer and the learner each draw from a generator of their own
    (then drawing their blocks in chunks draws each generator in the same order)."""
    generators = [
        getattr(module, name, None)
        for module, name in (
            (team.env, "_generator"),
            (team.explorer, "generator"),
            (team.loss, "generator"),
        )
    ]
    present = [id(g) for g in generators if g is not None]
    return len(set(present)) == len(present)


def _check_runnable(team: Team) -> None:
    """Refuse, naming it, what the loop would otherwise run wrong: an env without a step on
    plain tensors, a learner or explorer whose rule is not in its pure step."""
    env, learner, explore = team.env, team.loss, team.explorer
    if type(env).tensor_step is MultiAgentEnv.tensor_step:
        raise TypeError(f"{type(env).__name__} has no step on plain tensors (tensor_step)")
    if not isinstance(learner, AsymmetricTDLoss):
        raise TypeError(f"the fused loop runs tabular learners, got {type(learner).__name__}")
    for method in ("update_", "forward"):
        # torchrl's LossModule wraps each subclass's forward: compare what the wrappers wrap.
        own = inspect.unwrap(getattr(type(learner), method))
        if own is not inspect.unwrap(getattr(AsymmetricTDLoss, method)):
            raise TypeError(
                f"{type(learner).__name__} overrides {method}, which the fused loop does not "
                "run: put its rule in td_step"
            )
    if not isinstance(explore, _Exploration) or type(explore).select is _Exploration.select:
        raise TypeError(f"the fused loop cannot run the explorer {type(explore).__name__}")
    if type(explore).forward is not _Exploration.forward:
        raise TypeError(
            f"{type(explore).__name__} overrides forward, which the fused loop does not run: "
            "put its rule in select / next_state"
        )
