"""Two teams on two threads (Figs. 2 and 4): block times with the heavier team split or not,
and where each thread's time goes.

Each round runs the library's own command code (``fig2.run`` / ``fig4.run``, compiled, one
torch thread) once per split: ``kept`` (the split stored beside the blocks, or timed and
chosen as a first run would), ``none`` (the teams as they are) and any ``TEAM:ENVS`` given
(that team's first ENVS envs on the calling thread, the rest after the other team). The
loops' methods are wrapped to time, per block, the wall time, and each thread's busy time:
the kernels, the draws, the trial sums (fig2), the rest of the loops' calls, and the runner's
work between blocks (its checks). Medians over the blocks after the first ``--skip`` (the
traces and loads, the first calls' page faults), rounds interleaved; beside them the whole
run's time, its blocks' and the time between them, and its start: the time spent tracing the
blocks (and loading their stored kernels, or compiling them), the first block's wall time and
the slowest block's after it. A split never seen before compiles its
parts' kernels once (then stored).

    python benchmarks/balance_cost.py [--experiments fig2 fig4] [--splits kept none 0:45]
        [--rounds 2] [--skip 40] [--runs 20] [--trials 800] [--steps 300000] [--json PATH]
"""

from __future__ import annotations

import argparse
import collections
import json
import statistics
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import torch

from hysteretic_torchrl.engine import runner, store
from hysteretic_torchrl.engine.fused import FusedTeamLoop
from hysteretic_torchrl.experiments import fig2, fig4


class Timeline:
    """Busy intervals (thread, phase, loop, start, end) and the blocks' bounds."""

    def __init__(self) -> None:
        self.intervals: list[tuple[str, str, str, float, float]] = []
        self.blocks: list[tuple[float, float]] = []
        self._lock = threading.Lock()

    def add(self, phase: str, who: str, start: float, end: float) -> None:
        thread = threading.current_thread().name  # MainThread, or the runner's team_*
        with self._lock:
            self.intervals.append((thread, phase, who, start, end))

    def per_block(self, skip: int) -> dict:
        """The whole run's block time and the time between blocks (s); medians over the
        blocks after ``skip`` (ms): a block's wall time and the gap to the next (the runner's
        work between blocks), each loop's time per phase, and each thread's busy time (its
        idle time: the rest of the block; the runner's pool threads take either team)."""
        blocks, every = self.blocks[skip:], self.blocks
        walls = [end - start for start, end in every]
        out = {
            "blocks": len(blocks),
            # The start: the blocks traced (and their kernels loaded, or compiled), the first
            # block's wall time (the teams' traces), the slowest block after it (a split's).
            "traces_s": sum(b - a for _, p, _, a, b in self.intervals if p == "trace"),
            "first_block_s": walls[0],
            "slowest_later_block_s": max(walls[1:], default=0.0),
            "blocks_s": sum(end - start for start, end in every),
            "between_s": sum(b[0] - a[1] for a, b in zip(every, every[1:], strict=False)),
            "wall_ms": statistics.median((end - start) * 1e3 for start, end in blocks),
            "between_ms": statistics.median(
                (b[0] - a[1]) * 1e3 for a, b in zip(blocks, blocks[1:], strict=False)
            ),
        }

        def median_ms(spans: list[tuple[float, float]]) -> float:
            return statistics.median(
                sum(max(0.0, min(b, end) - max(a, start)) for a, b in spans) * 1e3
                for start, end in blocks
            )

        for who, phase in sorted({(w, p) for _, p, w, _, _ in self.intervals if p != "trace"}):
            spans = [(a, b) for _, p, w, a, b in self.intervals if (w, p) == (who, phase)]
            out[f"{who} {phase}_ms"] = median_ms(spans)
        for thread in sorted({t for t, *_ in self.intervals}):
            busy = median_ms([(a, b) for t, _, _, a, b in self.intervals if t == thread])
            out[f"{thread} busy_ms"] = busy
        return out


@contextmanager
def instrumented(timeline: Timeline, split):
    """The loops' methods timed into ``timeline``; the runner's kept split replaced by
    ``split`` (``"kept"``: left as it is)."""
    saved = []

    def wrap(owner, name: str, phase: str) -> None:
        original = getattr(owner, name)
        saved.append((owner, name, original))

        def timed(self, *args, **kwargs):
            start = time.perf_counter()
            try:
                return original(self, *args, **kwargs)
            finally:
                team = getattr(self, "team", None)
                who = "trial sums" if team is None else loop_name(team)
                timeline.add(phase, who, start, time.perf_counter())

        setattr(owner, name, timed)

    def each_team(self, step):
        start = time.perf_counter()
        original_each_team(self, step)
        timeline.blocks.append((start, time.perf_counter()))

    original_each_team = runner.Runner.each_team
    saved.append((runner.Runner, "each_team", original_each_team))
    runner.Runner.each_team = each_team
    wrap(FusedTeamLoop, "_compiled", "trace")
    wrap(FusedTeamLoop, "_run_kernel", "kernel")
    wrap(FusedTeamLoop, "own_draws", "draws")
    wrap(FusedTeamLoop, "run", "loop")
    wrap(fig2._TrialReturns, "flush", "sums")
    if split != "kept":
        saved.append((store, "load_split", store.load_split))
        store.load_split = lambda names: split
    try:
        yield
    finally:
        for owner, name, original in reversed(saved):
            setattr(owner, name, original)


def loop_name(team) -> str:
    """A loop's team by its learners and envs (a part of a team: its envs)."""
    return f"{'+'.join(team.learners)} x{team.q_table.batch_size.numel()}"


def exclusive(timeline: Timeline) -> None:
    """Make each thread's intervals exclusive: an outer call's time less its inner calls'
    (a loop's run holds its draws and its kernel)."""
    by_thread = collections.defaultdict(list)
    for interval in timeline.intervals:
        by_thread[interval[0]].append(interval)
    out = []
    for thread, intervals in by_thread.items():
        intervals.sort(key=lambda x: (x[3], -x[4]))
        stack: list[list] = []
        for _, phase, who, start, end in intervals:
            while stack and stack[-1][3] <= start:
                out.extend(_close(thread, stack.pop()))
            if stack:  # nested: the parent's time stops here and resumes after
                stack[-1][4].append((start, end))
            stack.append([phase, who, start, end, []])
        while stack:
            out.extend(_close(thread, stack.pop()))
    timeline.intervals = out


def _close(thread: str, frame: list) -> list[tuple[str, str, str, float, float]]:
    phase, who, start, end, holes = frame
    pieces, at = [], start
    for a, b in sorted(holes):
        if a > at:
            pieces.append((thread, phase, who, at, a))
        at = max(at, b)
    if end > at:
        pieces.append((thread, phase, who, at, end))
    return pieces


def parse_split(text: str) -> str | tuple[int, int] | None:
    """``kept``, ``none`` (None) or ``TEAM:ENVS``."""
    if text in ("kept", "none"):
        return None if text == "none" else "kept"
    team, envs = text.split(":")
    return (int(team), int(envs))


def run_once(experiment: str, split, args: argparse.Namespace) -> dict:
    """One run of ``experiment``'s command code with ``split``, timed."""
    timeline = Timeline()
    with tempfile.TemporaryDirectory() as out, instrumented(timeline, split):
        common = dict(
            runs=args.runs, out=out, progress=False, compile=True, threads=1, checkpoint_every=0
        )
        start = time.perf_counter()
        if experiment == "fig2":
            fig2.run(fig2.Fig2Config(trials=args.trials, **common))
        else:
            fig4.run(fig4.Fig4Config(steps=args.steps, **common))
        wall = time.perf_counter() - start
    exclusive(timeline)
    return {"run_s": wall, **timeline.per_block(args.skip)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--experiments", nargs="+", default=["fig2", "fig4"])
    parser.add_argument("--splits", nargs="+", default=["kept", "none"])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--skip", type=int, default=40, help="blocks left out at the start")
    parser.add_argument("--runs", type=int, default=20, help="runs per learner")
    parser.add_argument("--trials", type=int, default=800, help="fig2: trials per run")
    parser.add_argument("--steps", type=int, default=300_000, help="fig4: steps per run")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    results: dict[str, dict[str, list[dict]]] = {}
    for _ in range(args.rounds):  # interleaved, so that every split sees the same hour
        for experiment in args.experiments:
            for text in args.splits:
                measured = run_once(experiment, parse_split(text), args)
                results.setdefault(experiment, {}).setdefault(text, []).append(measured)
                print(
                    f"{experiment} {text}: run {measured['run_s']:.1f} s, a block "
                    f"{measured['wall_ms']:.2f} ms",
                    flush=True,
                )
    medians = {
        experiment: {
            text: {key: statistics.median(m[key] for m in runs) for key in runs[0]}
            for text, runs in splits.items()
        }
        for experiment, splits in results.items()
    }
    for experiment, splits in medians.items():
        keys = sorted({key for values in splits.values() for key in values} - {"blocks"})
        print(f"\n{experiment}, medians of {args.rounds} rounds", *splits, sep="  |  ")
        for key in keys:
            cells = [
                f"{values[key]:8.2f}" if key in values else f"{'':8}" for values in splits.values()
            ]
            print(f"  {key:60}", *cells)
    if args.json is not None:
        args.json.write_text(json.dumps({"rounds": results, "medians": medians}, indent=1))


if __name__ == "__main__":
    main()
