"""One team stepped in parts, side by side: its rows' kernels on several cores, the same bits.

A team's batch rows (its learners, or the points of a sweep) never read each other's tables
or states; they only share the generators their draws come from. :class:`SplitTeamLoop`
makes the whole team's draws of a block, as the team's own
:class:`~hysteretic_torchrl.experiments.fused.FusedTeamLoop` would, then steps a loop per part
(a contiguous range of rows, :attr:`~hysteretic_torchrl.experiments.teams.Team.rows`) on its
slice of them, each in a thread of its own. The parts' learners work on views of the team's
tables, so nothing is copied but the small states (the env's, the observation) at each block,
and the draws are the team's: the results are the whole loop's bit for bit (tested). It pays
where the parts' compiled blocks run without the GIL
(:attr:`~hysteretic_torchrl.experiments.fused.FusedTeamLoop.native`) and a core would idle
otherwise: Fig. 6's one team on two cores (where the teams already fill the cores it measured
no faster, or slower: benchmarks/README.md).
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import torch

from hysteretic_torchrl.envs import TensorStep
from hysteretic_torchrl.experiments.fused import FusedTeamLoop
from hysteretic_torchrl.experiments.native import in_callers_mode
from hysteretic_torchrl.experiments.teams import Team


def part_bounds(rows: int, parts: int) -> list[tuple[int, int]]:
    """``parts`` contiguous ranges of ``rows`` rows, as even as they go (the first ones one
    row longer)."""
    parts = max(1, min(parts, rows))
    sizes = [rows // parts + (i < rows % parts) for i in range(parts)]
    starts = [sum(sizes[:i]) for i in range(parts)]
    return [(start, start + size) for start, size in zip(starts, sizes, strict=True)]


class SplitTeamLoop:
    """:class:`~hysteretic_torchrl.experiments.fused.FusedTeamLoop`'s :meth:`run` for a team
    whose rows step in ``parts`` loops, in threads, once compiled.

    The parts step one after the other until every part's compiled block runs natively (the
    first block compiles them), side by side after. Eager, or for a ``record`` (which runs
    in Python), the whole team's loop steps instead, with the same results. The tally's
    values and kept values must be flat over the envs (``[n_envs, ...]``), the totals shaped
    ``[*batch, ...]``: each part gets its rows of both.

    Args:
        team: a team of :func:`~hysteretic_torchrl.experiments.teams.make_team` whose
            :attr:`~hysteretic_torchrl.experiments.teams.Team.rows` is set.
        parts: loops to step the rows in (at most the rows).
        loop: the loop arguments of every part and of the whole team's loop
            (``compile``, ``tally``, ``keep``, ``announce``, ...).

    Raises:
        ValueError: the team cannot be split (no :attr:`Team.rows`).
    """

    def __init__(self, team: Team, parts: int, **loop) -> None:
        if team.rows is None:
            raise ValueError(f"the team of {team.learners} cannot step in parts")
        self.team = team
        self.whole = FusedTeamLoop(team, **loop)
        self.dim = dim = team.rows_dim
        batch = team.q_table.batch_size
        per_row = batch[dim + 1 :].numel()  # envs of one row
        self.bounds = part_bounds(batch[dim], parts)
        self.envs = [(a * per_row, b * per_row) for a, b in self.bounds]
        loop = {**loop, "prefetch": False}  # the draws are the whole team's, made once
        self.loops = [FusedTeamLoop(team.rows(a, b), **loop) for a, b in self.bounds]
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

        dim = self.dim

        def part(i: int) -> torch.Tensor:
            (a, b), (e, f), loop = self.bounds[i], self.envs[i], self.loops[i]

            def rows(x: torch.Tensor | None, at: int = dim) -> torch.Tensor | None:
                return None if x is None else x.narrow(at, a, b - a)

            loop.team.env.set_tensor_state(tuple(x[e:f] for x in state))  # [n_envs, ...]
            loop.explore.set_explore_state(explore_state)
            mine = (
                rows(draws[0], dim + 1),  # [steps, *batch, ...]
                None if draws[1] is None else draws[1][..., e:f],  # [steps, ..., n_envs]
                rows(draws[2], dim + 1),
            )
            return loop.run(
                rows(observation),
                steps,
                totals=tuple(rows(t) for t in totals),
                kept=tuple(k[:, e:f] for k in kept),  # [steps, n_envs, ...]
                draws=mine,
            )

        if self.native and len(self.loops) > 1:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(len(self.loops) - 1, thread_name_prefix="part")
            task = in_callers_mode(part)
            futures = [self._pool.submit(task, i) for i in range(1, len(self.loops))]
            outs = [part(0)] + [future.result() for future in futures]
        else:  # the first blocks compile: one part after the other
            outs = [part(i) for i in range(len(self.loops))]
        parts_state = [loop.team.env.tensor_state() for loop in self.loops]
        env.set_tensor_state(tuple(torch.cat(xs) for xs in zip(*parts_state, strict=True)))
        explorer.set_explore_state(self.loops[0].explore.explore_state())
        return torch.cat(outs, dim)

    def close(self) -> None:
        """Stop the parts' threads (a later run starts them again)."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
