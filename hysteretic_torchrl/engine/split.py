"""One team stepped in parts, side by side: its kernels on several cores, the same bits.

A team's envs (its learners' runs, or the points of a sweep) never read each other's tables
or states; they only share the generators their draws come from. :class:`SplitTeamLoop`
makes the whole team's draws of a block, as the team's own
:class:`~hysteretic_torchrl.engine.fused.FusedTeamLoop` would, then steps a loop per part
on its slice of them, each in a thread of its own: a contiguous range of its batch rows
(:attr:`~hysteretic_torchrl.engine.teams.Team.rows`: a matrix team's games, each with
its own tables) or of its envs, the batch seen flat
(:attr:`~hysteretic_torchrl.engine.teams.Team.envs`: any sizes, a row cut anywhere).
The parts' learners work on views of the team's tables, so nothing is copied but the small
states (the env's, the observation) at each block, and the draws are the team's: the results
are the whole loop's bit for bit (tested). It pays where the parts' compiled blocks run
without the GIL (:attr:`~hysteretic_torchrl.engine.fused.FusedTeamLoop.native`) and a
core would idle otherwise: Fig. 6's one team on two cores, Table II's two games, and the
heavier of two teams, its second part after the other team on that team's thread
(:mod:`~hysteretic_torchrl.engine.balance`).
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Executor, ThreadPoolExecutor

import torch

from hysteretic_torchrl.engine.fused import FusedTeamLoop
from hysteretic_torchrl.engine.teams import Team
from hysteretic_torchrl.engine.threads import in_callers_mode
from hysteretic_torchrl.envs import TensorStep


def part_bounds(rows: int, parts: int) -> list[tuple[int, int]]:
    """``parts`` contiguous ranges of ``rows`` rows, as even as they go (the first ones one
    row longer)."""
    parts = max(1, min(parts, rows))
    sizes = [rows // parts + (i < rows % parts) for i in range(parts)]
    starts = [sum(sizes[:i]) for i in range(parts)]
    return [(start, start + size) for start, size in zip(starts, sizes, strict=True)]


class SplitTeamLoop:
    """:class:`~hysteretic_torchrl.engine.fused.FusedTeamLoop`'s :meth:`run` for a team
    whose rows step in ``parts`` loops, in threads, once compiled.

    The parts step one after the other until every part's compiled block runs natively (the
    first block compiles them), side by side after. Eager, or for a ``record`` (which runs
    in Python), the whole team's loop steps instead, with the same results. The tally's
    values and kept values must be flat over the envs (``[n_envs, ...]``), the totals shaped
    ``[*batch, ...]``: each part gets its rows of both.

    Args:
        team: a team of :func:`~hysteretic_torchrl.engine.teams.make_team` whose
            :attr:`~hysteretic_torchrl.engine.teams.Team.rows` (or, ``by_envs``,
            :attr:`~hysteretic_torchrl.engine.teams.Team.envs`) is set.
        parts: loops to step the rows (or envs) in, as even as they go (at most the rows).
        by_envs: parts of the team's envs, its batch seen flat, instead of its rows.
        bounds: the parts' ``(start, stop)`` ranges instead, consecutive from 0 to the end.
        executor: where the parts after the first run (each after what it already runs);
            None: threads of the loop's own.
        loop: the loop arguments of every part and of the whole team's loop
            (``compile``, ``tally``, ``keep``, ``announce``, ...).

    Raises:
        ValueError: the team cannot be split so (no :attr:`Team.rows` or :attr:`Team.envs`),
            or ``bounds`` do not cover it in order.
    """

    def __init__(
        self,
        team: Team,
        parts: int,
        *,
        by_envs: bool = False,
        bounds: list[tuple[int, int]] | None = None,
        executor: Executor | None = None,
        **loop,
    ) -> None:
        self.by_envs = by_envs
        view = team.envs if by_envs else team.rows
        if view is None:
            what = "envs" if by_envs else "rows"
            raise ValueError(f"the team of {team.learners} cannot step in parts of {what}")
        self.team = team
        self.whole = FusedTeamLoop(team, **loop)
        self.dim = dim = team.rows_dim
        batch = team.q_table.batch_size
        self.batch = batch
        per_row = 1 if by_envs else batch[dim + 1 :].numel()  # envs of one part unit
        units = batch.numel() if by_envs else batch[dim]
        self.bounds = part_bounds(units, parts) if bounds is None else list(bounds)
        ends = [0] + [b for _, b in self.bounds]
        if (
            [a for a, _ in self.bounds] != ends[:-1]
            or ends[-1] != units
            or any(a >= b for a, b in self.bounds)
        ):
            raise ValueError(f"parts {self.bounds} do not cover 0:{units} in order")
        self.envs = [(a * per_row, b * per_row) for a, b in self.bounds]
        loop = {**loop, "prefetch": False}  # the draws are the whole team's, made once
        self.loops = [FusedTeamLoop(view(a, b), **loop) for a, b in self.bounds]
        self.executor = executor  # where the parts after the first run (None: a pool of ours)
        self._pool: ThreadPoolExecutor | None = None

    @property
    def native(self) -> bool:
        """Whether the parts' blocks run natively (then they step side by side)."""
        return all(loop.native for loop in self.loops)

    def run(
        self,
        observation: torch.Tensor,
        steps: int,
        record: Callable[[TensorStep], None] | None = None,
        totals: tuple[torch.Tensor, ...] = (),
        kept: tuple[torch.Tensor, ...] = (),
    ) -> torch.Tensor:
        """:meth:`FusedTeamLoop.run` of the whole team (see there)."""
        if record is not None or not self.whole._compiling:
            return self.whole.run(observation, steps, record, totals, kept)
        draws = self.whole.own_draws(steps)
        env, explorer = self.team.env, self.team.explorer
        state = env.tensor_state()
        explore_state = explorer.explore_state()

        def part(i: int) -> torch.Tensor:
            loop, (e, f) = self.loops[i], self.envs[i]
            loop.team.env.set_tensor_state(tuple(x[e:f] for x in state))  # [n_envs, ...]
            loop.explore.set_explore_state(explore_state)
            return loop.run(steps=steps, **self._part_args(i, observation, draws, totals, kept))

        if self.native and len(self.loops) > 1:
            executor = self.executor
            if executor is None:
                if self._pool is None:
                    n = len(self.loops) - 1
                    self._pool = ThreadPoolExecutor(n, thread_name_prefix="part")
                executor = self._pool
            task = in_callers_mode(part)
            futures = [executor.submit(task, i) for i in range(1, len(self.loops))]
            outs = [part(0)] + [future.result() for future in futures]
        else:  # the first blocks compile: one part after the other
            outs = [part(i) for i in range(len(self.loops))]
        parts_state = [loop.team.env.tensor_state() for loop in self.loops]
        env.set_tensor_state(tuple(torch.cat(xs) for xs in zip(*parts_state, strict=True)))
        explorer.set_explore_state(self.loops[0].explore.explore_state())
        if self.by_envs:
            return torch.cat(outs).view(*self.batch, *outs[0].shape[1:])
        return torch.cat(outs, self.dim)

    def _part_args(
        self,
        i: int,
        observation: torch.Tensor,
        draws: tuple[torch.Tensor | None, ...],
        totals: tuple[torch.Tensor, ...],
        kept: tuple[torch.Tensor, ...],
    ) -> dict:
        """Part ``i``'s rows of the whole team's block arguments (views: the part writes its
        totals and kept values)."""
        (a, b), (e, f) = self.bounds[i], self.envs[i]
        dim, lead, n_envs = self.dim, len(self.batch), self.batch.numel()

        def rows(x: torch.Tensor | None, at: int = 0) -> torch.Tensor | None:
            # x's part: its batch dims start at dim `at`
            if x is None:
                return None
            if self.by_envs:
                x = x.view(*x.shape[:at], n_envs, *x.shape[at + lead :])
                return x.narrow(at, a, b - a)
            return x.narrow(at + dim, a, b - a)

        mine = (
            rows(draws[0], 1),  # [steps, *batch, ...]
            None if draws[1] is None else draws[1][..., e:f],  # [steps, ..., n_envs]
            rows(draws[2], 1),
        )
        return dict(
            observation=rows(observation.contiguous()),
            totals=tuple(rows(t) for t in totals),
            kept=tuple(k[:, e:f] for k in kept),  # [steps, n_envs, ...]
            draws=mine,
        )

    def prepare(
        self,
        observation: torch.Tensor,
        steps: int,
        draws: tuple[torch.Tensor | None, ...],
        totals: tuple[torch.Tensor, ...] = (),
        kept: tuple[torch.Tensor, ...] = (),
    ) -> bool:
        """Build (or load) every part's compiled block for blocks of ``steps`` steps without
        stepping (:meth:`FusedTeamLoop.prepare`; the arguments are the whole team's, copies
        the caller no longer writes, ``draws`` a block's). Returns whether every part runs
        natively, so that the parts step side by side from their first block."""
        for i, loop in enumerate(self.loops):
            args = self._part_args(i, observation, draws, totals, kept)
            if not loop.prepare(steps=steps, **args):
                return False
        return True

    def close(self) -> None:
        """Stop the parts' threads (a later run starts them again)."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
