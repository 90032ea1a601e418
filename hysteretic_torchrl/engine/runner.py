"""One runner for the long tabular experiments (Figs. 2, 4, 6 and the next ones): teams stepping
in blocks through their fused loops, with progress, atomic checkpoints and resume.

An experiment builds its teams (:func:`~hysteretic_torchrl.engine.teams.make_teams`) and
the tensors its results accumulate in, then hands a block function to :meth:`Runner.run`. Every
``checkpoint_every`` blocks the runner writes everything a resumed run needs (the learners'
tensors, the explorers' and envs' states and generators, the observations, the results so
far) to ``OUT/<experiment>_checkpoint.pt`` (temp file + rename: a kill leaves the previous
one); a rerun with the same config goes on from it and ends bit for bit where an uninterrupted
run ends. The checkpoint's identity is the config minus its runtime-only fields
(:func:`~hysteretic_torchrl.output.files.identity`), handed in by the experiment.
"""

from __future__ import annotations

import pickle
import time
import zipfile
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import torch

from hysteretic_torchrl.atomic import atomic_write
from hysteretic_torchrl.engine import store
from hysteretic_torchrl.engine.balance import Balance
from hysteretic_torchrl.engine.fused import FusedTeamLoop
from hysteretic_torchrl.engine.split import SplitTeamLoop
from hysteretic_torchrl.engine.teams import Team
from hysteretic_torchrl.engine.threads import in_callers_mode, usable_cpus
from hysteretic_torchrl.envs import TensorStep

CHECKPOINT_VERSION = 4
Tally = Callable[[TensorStep], tuple[torch.Tensor, ...]]


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed (corrupt, truncated, of another config or
    version); the message is one line that names the file."""


class Runner:
    """Teams stepping in blocks of steps, each through its
    :class:`~hysteretic_torchrl.engine.fused.FusedTeamLoop`.

    Args:
        experiment: the experiment's name (``fig4``): names the checkpoint file.
        identity: what the run's results depend on (a config's, or a batch's, as
            :func:`~hysteretic_torchrl.experiments.batching.batch_identity` makes it): it
            decides which checkpoint resumes.
        teams: the teams, stepped one after the other in each block.
        results: the tensors the block function accumulates into, saved in checkpoints; on
            resume each gets the saved values (along the last dim, as far as both reach: a
            longer run extends a shorter one's per-window results).
        block_steps: steps of every team per block.
        tallies: one :class:`FusedTeamLoop` tally per team (or None).
        keeps: one :class:`FusedTeamLoop` keep per team (or None).
        checkpoint_every: blocks between checkpoints (0: none).
        out: where the checkpoint lives.
        resume: go on from the checkpoint if there is one.
        compile: compile each team's step.
        parallel: the threads the run may use (None: the CPUs this process may run on).
            :meth:`each_team` steps the teams side by side, one thread each, up to this many;
            the threads left over step a compiled CPU team in parts side by side (one part
            per thread left, plus its own, of its batch rows: learners, points or games:
            :class:`~hysteretic_torchrl.engine.split.SplitTeamLoop`), or else make an
            unsplit loop's draws a chunk ahead (:class:`FusedTeamLoop`'s ``prefetch``). Two
            compiled CPU teams on two threads are timed for a few blocks, and the heavier
            one, where it pays, then steps in two parts of its envs, the second after the
            lighter team (:mod:`~hysteretic_torchrl.engine.balance`). Teams and parts
            share no tensor, the draws are each team's own, so the results are the same bit
            for bit. Only loops whose blocks run without the
            GIL (:attr:`FusedTeamLoop.native`) step side by side: eager steps in two threads
            wait on each other's Python, and run slower than one after the other.
        build: the compiled kernels' C++ (:class:`FusedTeamLoop`'s ``build``).
        announce: where to say, in one line, that a step is being compiled (None: nowhere).
        progress_bar: ``progress_bar(total, desc, enabled)``, a tqdm-like bar (``update``,
            ``n``, ``close``) for :meth:`run`; None: no bar.

    Raises:
        CheckpointError: ``resume`` and the checkpoint cannot be resumed.
    """

    def __init__(
        self,
        experiment: str,
        identity: dict,
        teams: Sequence[Team],
        results: dict[str, torch.Tensor],
        *,
        block_steps: int,
        tallies: Sequence[Tally | None] | None = None,
        keeps: Sequence[Tally | None] | None = None,
        checkpoint_every: int = 0,
        out: Path,
        resume: bool = True,
        compile: bool = False,
        parallel: int | None = None,
        build: str = "auto",
        announce: Callable[[str], None] | None = None,
        progress_bar: Callable[[int, str, bool], Any] | None = None,
    ) -> None:
        self.experiment = experiment
        self.identity = identity
        self.progress_bar = progress_bar or _SilentBar
        self.teams = list(teams)
        self.results = results
        self.block_steps = block_steps
        self.checkpoint_every = checkpoint_every
        self.path = Path(out) / f"{experiment}_checkpoint.pt"
        tallies = tallies or [None] * len(self.teams)
        keeps = keeps or [None] * len(self.teams)
        threads = usable_cpus() if parallel is None else parallel
        self.parallel = min(len(self.teams), threads)
        prefetch = threads > self.parallel  # a thread left over: the draws made ahead
        # The threads the teams leave over step a team in parts side by side (fig6's one
        # team; where the teams already fill the threads, more threads than cores measured
        # no faster, fig2's two teams slower: benchmarks/README.md), else make the draws ahead.
        parts = threads - len(self.teams) + 1

        def splits(team: Team) -> bool:
            cpu = team.env.device.type == "cpu"
            return compile and cpu and parts > 1 and team.rows is not None

        # The threads left over go to the split where there is one (not to draws ahead too).
        prefetch = prefetch and not any(splits(team) for team in self.teams)
        self.loops: list[FusedTeamLoop | SplitTeamLoop] = []
        self._options = []  # each team's loop options
        for team, tally, keep in zip(self.teams, tallies, keeps, strict=True):
            loop = dict(compile=compile, tally=tally, announce=announce, keep=keep, build=build)
            self._options.append(loop)
            if splits(team):  # its rows: fig6's team in halves of its envs measured slower
                rows = team.q_table.batch_size[team.rows_dim]
                self.loops.append(SplitTeamLoop(team, min(rows, parts), **loop))
            else:
                self.loops.append(FusedTeamLoop(team, prefetch=prefetch, **loop))
        self._pool: ThreadPoolExecutor | None = None
        # Two teams on two threads: timed first, then the heavier one's envs in two parts
        # (engine/balance.py).
        cpu = all(team.env.device.type == "cpu" for team in self.teams)
        two = len(self.teams) == self.parallel == threads == 2
        can = all(team.envs is not None for team in self.teams)
        self._balance = Balance() if compile and cpu and two and can else None
        self._heavy: int | None = None  # the team split, once it is
        self._other: ThreadPoolExecutor | None = None  # the thread of the light team and part 2
        # A split chosen by timing, its parts' kernels building in a thread of their own while
        # the teams step as they are: (team, its split loop, the build's future).
        self._building: tuple[int, SplitTeamLoop, Future] | None = None
        self._args: dict[int, tuple] = {}  # each team's last block's totals and kept values
        self.blocks = 0  # blocks done, resumed ones included
        self.elapsed_s = 0.0  # wall time of the blocks done, resumed ones included
        self.resumed_blocks = 0
        self.observations = [team.env.reset()["agents", "observation"] for team in self.teams]
        if resume and self.path.exists():
            self._restore(self._load())
            self.resumed_blocks = self.blocks

    # -- stepping ------------------------------------------------------------------------------
    def step(
        self,
        team: int,
        totals: tuple[torch.Tensor, ...] = (),
        record: Callable[[TensorStep], None] | None = None,
        kept: tuple[torch.Tensor, ...] = (),
    ) -> None:
        """One block of team ``team``'s steps (see :meth:`FusedTeamLoop.run`)."""
        loop = self.loops[team]
        self._args[team] = (totals, kept)
        self.observations[team] = loop.run(
            self.observations[team], self.block_steps, record, totals, kept
        )

    def each_team(self, step: Callable[[int], None]) -> None:
        """``step(i)`` for every team ``i``, in :attr:`parallel` threads where that is more
        than one and every loop is :attr:`~FusedTeamLoop.native` (each thread with the
        caller's inference mode and torch threads, which are per thread); returns when all
        are done and raises the first team's error."""
        if self._building is not None and self._building[2].done():
            self._switch()
        if self.parallel <= 1 or not all(loop.native for loop in self.loops):
            for i in range(len(self.teams)):
                step(i)
            return
        if self._heavy is not None:  # the heavy team here, its second part after the other
            if self._other is None:
                self._other = ThreadPoolExecutor(1, thread_name_prefix="team")
                self.loops[self._heavy].executor = self._other
            light = self._other.submit(in_callers_mode(step), 1 - self._heavy)
            step(self._heavy)
            light.result()
            return
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.parallel, thread_name_prefix="team")

        def timed(i: int) -> float:
            start = time.perf_counter()
            step(i)
            return time.perf_counter() - start

        task = in_callers_mode(timed)
        futures = [self._pool.submit(task, i) for i in range(len(self.teams))]
        seconds = tuple(future.result() for future in futures)
        if self._balance is not None:
            self._rebalance(seconds)

    def _rebalance(self, seconds: tuple[float, ...]) -> None:
        """After a native block of the two teams side by side (``seconds`` each): at the
        first, the split kept for their blocks, if any; else, once they are timed
        (:class:`Balance`), the split that pays (or none), kept for later runs."""
        names = [getattr(loop, "block_name", None) for loop in self.loops]
        if self._balance.seen == 0 and all(names):
            kept = store.load_split(names)
            if kept is not False:
                self._split(kept)
                return
        if not self._balance.add(seconds):
            return
        choice = self._balance.choice(tuple(t.q_table.batch_size.numel() for t in self.teams))
        if all(names):
            store.save_split(names, choice)
        self._split(choice, background=True)

    def _split(self, choice: tuple[int, int] | None, background: bool = False) -> None:
        """Step team ``choice[0]`` in two parts of its envs, the first ``choice[1]`` of them
        on the calling thread, the others on the other one after the other team (None: the
        teams as they are). ``background``: the teams step as they are while a thread builds
        the parts' kernels (a first run's build, seconds of Inductor), then switch at a
        block's end; the parts give the whole team's results, so the bits are the same
        whichever block that is."""
        self._balance = None
        if choice is None:
            return
        heavy, envs = choice
        n = self.teams[heavy].q_table.batch_size.numel() if heavy in (0, 1) else 0
        if not 0 < envs < n:  # a foreign file's: the teams as they are
            return
        bounds = [(0, envs), (envs, n)]
        split = SplitTeamLoop(
            self.teams[heavy], 2, by_envs=True, bounds=bounds, **self._options[heavy]
        )
        draws = getattr(self.loops[heavy], "_draws", {}).get(self.block_steps)
        if not background or draws is None or heavy not in self._args:
            self.loops[heavy], self._heavy = split, heavy
            return
        # Copies of what a block is given, made here, between blocks: the parts' kernels are
        # traced and checked on them while the teams step on the originals.
        totals, kept = self._args[heavy]
        copies = [
            self.observations[heavy].clone(),
            self.block_steps,
            tuple(None if x is None else x.clone() for x in draws),
            tuple(t.clone() for t in totals),
            tuple(k.clone() for k in kept),
        ]
        builder = ThreadPoolExecutor(1, thread_name_prefix="build")
        future = builder.submit(in_callers_mode(split.prepare), *copies)
        builder.shutdown(wait=False)  # its thread ends with the build
        self._building = (heavy, split, future)

    def _switch(self) -> None:
        """Step the team whose parts' kernels were building in parts, from this block on,
        where every part runs natively (else the teams stay as they are)."""
        heavy, split, future = self._building
        self._building = None
        if future.result():
            self.loops[heavy], self._heavy = split, heavy

    def close(self) -> None:
        """Stop :meth:`each_team`'s threads (a later call starts them again); a build of
        parts still going is waited for (its kernels are stored for later runs)."""
        if self._building is not None:
            self._switch()
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None
        if self._other is not None:
            self._other.shutdown()
            self._other = None
        for loop in self.loops:
            if isinstance(loop, SplitTeamLoop):
                loop.close()

    def run(
        self,
        block: Callable[[int], None],
        finished: Callable[[int], bool],
        *,
        progress: Callable[[int], int],
        total: int,
        desc: str,
        show: bool = True,
        on_block: Callable[[int], None] | None = None,
    ) -> float:
        """Run ``block(b)`` for the blocks ``b = blocks done, ...`` until ``finished(blocks
        done)``; ``progress(blocks done)`` is the bar's position out of ``total``;
        ``on_block(blocks done)`` is called after each block and its checkpoint. Returns the
        wall time of the blocks run now."""
        start = time.perf_counter()
        bar = self.progress_bar(total, desc, show)
        bar.update(min(progress(self.blocks), total))
        try:
            while not finished(self.blocks):
                block(self.blocks)
                self.blocks += 1
                bar.update(min(progress(self.blocks), total) - bar.n)
                every = self.checkpoint_every
                if every and (self.blocks % every == 0 or finished(self.blocks)):
                    self.save(self.elapsed_s + time.perf_counter() - start)
                if on_block is not None:
                    on_block(self.blocks)
        finally:
            self.close()
        bar.close()
        wall = time.perf_counter() - start
        self.elapsed_s += wall
        return wall

    # -- checkpoints ---------------------------------------------------------------------------
    def save(self, elapsed_s: float) -> Path:
        """Write the checkpoint atomically (an interrupted write leaves the previous one)."""
        teams = []
        for team, observation in zip(self.teams, self.observations, strict=True):
            teams.append(
                {
                    "learners": list(team.learners),
                    "tensors": dict(team.loss.learner_tensors()),
                    "learner_generator": team.loss.generator.get_state(),
                    "explore_state": list(team.explorer.explore_state()),
                    "explore_generator": team.explorer.generator.get_state(),
                    "env_state": list(team.env.tensor_state()),
                    "env_generator": team.env._generator.get_state(),
                    "observation": observation,
                }
            )
        state = {
            "version": CHECKPOINT_VERSION,
            "experiment": self.experiment,
            "identity": self.identity,
            "blocks": self.blocks,
            "block_steps": self.block_steps,
            "elapsed_s": elapsed_s,
            "results": {name: tensor.cpu() for name, tensor in self.results.items()},
            "teams": teams,
        }
        return atomic_write(self.path, lambda tmp: torch.save(state, tmp))

    def _load(self) -> dict:
        fix = "rerun with --no-resume to start over, or pick another --out"
        try:
            state = torch.load(self.path, map_location="cpu", weights_only=True, mmap=True)
        except (RuntimeError, EOFError, OSError, pickle.UnpicklingError, zipfile.BadZipFile) as e:
            reason = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise CheckpointError(f"{self.path} is corrupt or truncated ({reason}): {fix}") from e
        if not isinstance(state, dict) or state.get("version") != CHECKPOINT_VERSION:
            raise CheckpointError(
                f"{self.path} is not a checkpoint of this version ({CHECKPOINT_VERSION}): {fix}"
            )
        if state.get("experiment") != self.experiment:
            raise CheckpointError(f"{self.path} is a {state.get('experiment')} checkpoint: {fix}")
        if ("batch" in state["identity"]) != ("batch" in self.identity) or (
            "batch" in self.identity and state["identity"] != self.identity
        ):
            raise CheckpointError(f"{self.path} was written by another batch of points: {fix}")
        # A field added since the checkpoint was written counts as its default's value.
        diff = {
            k: (state["identity"].get(k), v)
            for k, v in self.identity.items()
            if state["identity"].get(k, v) != v
        }
        if diff:
            what = ", ".join(f"{k}={old!r} there, {new!r} now" for k, (old, new) in diff.items())
            raise CheckpointError(
                f"{self.path} was written by another config ({what}): rerun with that config, "
                f"or {fix}"
            )
        if state["block_steps"] != self.block_steps or len(state["teams"]) != len(self.teams):
            raise CheckpointError(f"{self.path} holds another layout of blocks or teams: {fix}")
        return state

    def _restore(self, state: dict) -> None:
        for team, saved in zip(self.teams, state["teams"], strict=True):
            if saved["learners"] != list(team.learners):
                raise CheckpointError(f"{self.path} holds other learners: {saved['learners']}")
            device = team.env.device
            for name, tensor in team.loss.learner_tensors().items():
                tensor.copy_(saved["tensors"][name])
            team.loss.generator.set_state(saved["learner_generator"])
            team.explorer.set_explore_state(tuple(t.to(device) for t in saved["explore_state"]))
            team.explorer.generator.set_state(saved["explore_generator"])
            # .reshape: a checkpoint of a single run holds no leading point dim.
            now = team.env.tensor_state()
            team.env.set_tensor_state(
                tuple(
                    t.to(device).reshape(n.shape).clone()
                    for t, n in zip(saved["env_state"], now, strict=True)
                )
            )
            team.env._generator.set_state(saved["env_generator"])
        self.observations = [
            saved["observation"].to(now.device).reshape(now.shape).clone()
            for now, saved in zip(self.observations, state["teams"], strict=True)
        ]
        for name, tensor in self.results.items():
            saved = state["results"][name]
            n = min(saved.shape[-1], tensor.shape[-1]) if tensor.ndim else None
            if tensor.ndim:
                tensor[..., :n] = saved[..., :n].to(tensor.device)
            else:
                tensor.copy_(saved)
        self.blocks, self.elapsed_s = state["blocks"], state["elapsed_s"]


class _SilentBar:
    """A progress bar that shows nothing (a :class:`Runner` given none)."""

    def __init__(self, total: int, desc: str, enabled: bool = True) -> None:
        self.n = 0

    def update(self, n: int) -> None:
        self.n += n

    def close(self) -> None:
        pass
