"""Agent-steps per second of Table II and Fig. 6 at large batches on one device: the script to
run when a GPU is lent (Table II at 1e6 trials, Fig. 6 at 1000 runs), and on a CPU at any size.

Each experiment runs through the library's own code (``table2.run``, ``fig6.run``), eager and
compiled, on ``--device``: two blocks first (they compile, or load the stored kernels), then
the timed run. Table II: two blocks again and two more than the plays timed, the difference
of their own wall times (their reports' ``wall_time_s``) the plays' time without the start
both pay (the traces, the loads, the first calls); Fig. 6: a window more than the steps timed,
timed from its first window's end to its last's. Agent-steps per second: Table II's games x
learners x trials x agents a play, Fig. 6's learners x runs x predators a step.
Prints one line per experiment and mode; ``--json`` writes them with the device's name.

    python benchmarks/device_throughput.py --device cuda [--trials 1000000] [--plays 300]
        [--runs 1000] [--steps 5000] [--modes eager compiled] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from hysteretic_torchrl.experiments import fig6, table2
from hysteretic_torchrl.experiments.configs import WINDOW
from hysteretic_torchrl.objectives.learners import resolve


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"{device.type}, torch threads: {torch.get_num_threads()}"


def table2_run(args: argparse.Namespace, compile: bool, plays: int, out: str) -> tuple:
    """A Table II run of ``plays`` plays: its wall time and agent-steps per play."""
    config = table2.Table2Config(
        trials=args.trials, plays=plays, device=args.device, compile=compile, out=out,
        progress=False,
    )  # fmt: skip
    report = table2.run(config)
    wall = report["wall_time_s"]
    return wall, report["agent_steps_per_s"] * wall / plays


def fig6_run(args: argparse.Namespace, compile: bool, steps: int, out: str) -> tuple:
    """A Fig. 6 run of ``steps`` steps: the time of its windows after the first (a window's
    end read after the device's queue has run) and agent-steps per step."""
    config = fig6.Fig6Config(
        runs=args.runs, steps=steps, device=args.device, compile=compile, out=out,
        progress=False, checkpoint_every=0,
    )  # fmt: skip
    ends = []

    def on_window(done: int) -> None:
        if config.device.startswith("cuda"):
            torch.cuda.synchronize()
        ends.append(time.perf_counter())

    fig6.run(config, on_window)
    n_agents = fig6.make_teams(fig6.Fig6Config(runs=1), torch.device("cpu"))[0].env.n_agents
    wall = ends[-1] - ends[0] if len(ends) > 1 else float("nan")
    return wall, len(resolve(config.learners)) * config.runs * n_agents


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--experiments", nargs="+", default=["table2", "fig6"])
    parser.add_argument("--modes", nargs="+", default=["eager", "compiled"])
    parser.add_argument("--trials", type=int, default=1_000_000, help="table2: trials per cell")
    parser.add_argument("--plays", type=int, default=300, help="table2: plays timed")
    parser.add_argument("--runs", type=int, default=1000, help="fig6: runs per learner")
    parser.add_argument("--steps", type=int, default=5 * WINDOW, help="fig6: steps timed")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    # experiment: (run, the steps timed, one block's steps)
    runs = {"table2": (table2_run, args.plays, 100), "fig6": (fig6_run, args.steps, WINDOW)}
    device = torch.device(args.device)
    results = {"device": device_name(device), "torch": torch.__version__, "runs": []}
    for experiment in args.experiments:
        run, size, block = runs[experiment]
        for mode in args.modes:
            compile = mode == "compiled"
            walls = []
            # Two blocks (they compile, or load the stored kernels: a Fig. 6 run of one
            # window builds other kernels than a longer one), then the timed run. Table II:
            # two blocks again and two more than the plays timed, their difference the plays'
            # time (the start they share, the traces and the loads, cancels); Fig. 6: a window
            # more than the steps timed, the time from its first window's end to its last's.
            sizes = (2 * block, 2 * block, 2 * block + size)
            if experiment == "fig6":
                sizes = (2 * block, block + size)
            for steps in sizes:
                with tempfile.TemporaryDirectory() as out:
                    start = time.perf_counter()
                    wall, per_step = run(args, compile, steps, out)
                    walls.append((time.perf_counter() - start, wall))
            timed = walls[-1][1] - (walls[1][1] if experiment == "table2" else 0.0)
            measured = {
                "experiment": experiment,
                "mode": mode,
                "steps_timed": size,
                "timed_s": timed,
                "agent_steps_per_s": per_step * size / timed,
                "first_run_s": walls[0][0],
                "run_walls_s": [wall for _, wall in walls],
            }
            results["runs"].append(measured)
            print(
                f"{experiment:6s} {mode:8s} {measured['agent_steps_per_s']:10.3e} agent-steps/s "
                f"({size} steps in {timed:.2f} s; the first run {walls[0][0]:.1f} s) on "
                f"{results['device']}",
                flush=True,
            )
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
