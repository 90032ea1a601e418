"""Two teams on two threads, balanced: the heavier team's envs in two parts, so that the threads
finish a block together.

Figs. 2 and 4 step two teams side by side, a thread each, and a block lasts as long as the
heavier team's: its independent learners (60 envs) against the centralized learner (20 envs)
left the other core idle for much of every block (measured in benchmarks/README.md). Once both teams'
blocks run natively, :class:`Balance` times a few of them; where one team takes at least
:data:`MIN_RATIO` times the other's, the runner steps that team in two parts of its flat batch
(:class:`~hysteretic_torchrl.engine.split.SplitTeamLoop` with ``by_envs``): the first
on the calling thread, the second on the other thread after the lighter team, their sizes
set by :func:`split_point` from the timings. The runner keeps the split beside the stored
blocks (:func:`~hysteretic_torchrl.engine.private.block_store.save_split`), so a later run of
the same kernels splits at once, the same way, and compiles no other parts. A part's results
are the whole team's bit for bit (tested), so the split changes the speed only.
"""

from __future__ import annotations

import statistics

SKIP = 10  # native blocks side by side left out before timing: their first calls fault in pages
BLOCKS = 10  # native blocks side by side timed
MIN_RATIO = 1.2  # the heavier team's block time over the lighter's that pays for a split
# A split point is a multiple of the envs / STEPS, so that the timing's noise rarely moves it
# (a new point means new kernels: compiled once, then stored); fig2's 60 envs split better at
# 48 than at the 45 or 50 of a coarser grid (benchmarks/README.md).
STEPS = 20


def split_point(heavy_s: float, light_s: float, n_envs: int) -> int | None:
    """The envs (of the heavier team's ``n_envs``) for the first thread, so that they take as
    long as the lighter team and the other envs on the second (a team's time taken as
    proportional to its envs); None where the teams are close enough or no multiple of
    ``n_envs // STEPS`` lies strictly inside.

    Examples:
        >>> split_point(8.3, 5.1, 60)  # e.g. ms a block of each team
        48
        >>> split_point(5.5, 5.1, 60) is None
        True
    """
    if heavy_s < MIN_RATIO * light_s:
        return None
    share = (heavy_s + light_s) / (2 * heavy_s)
    unit = max(1, n_envs // STEPS)
    envs = round(share * n_envs / unit) * unit
    return envs if 0 < envs < n_envs else None


class Balance:
    """The block times of two teams stepped side by side, until there are enough to choose."""

    def __init__(self) -> None:
        self.seen = 0  # native blocks side by side so far
        self.times: tuple[list[float], list[float]] = ([], [])

    def add(self, seconds: tuple[float, float]) -> bool:
        """Note a native block's time of each team; True once :data:`BLOCKS` are noted."""
        self.seen += 1
        if self.seen > SKIP:
            for times, t in zip(self.times, seconds, strict=True):
                times.append(t)
        return len(self.times[0]) >= BLOCKS

    def choice(self, n_envs: tuple[int, int]) -> tuple[int, int] | None:
        """``(team, envs)``: the team to split and the envs of its first part; None: none."""
        median = [statistics.median(times) for times in self.times]
        heavy = 0 if median[0] >= median[1] else 1
        envs = split_point(median[heavy], median[1 - heavy], n_envs[heavy])
        return None if envs is None else (heavy, envs)
