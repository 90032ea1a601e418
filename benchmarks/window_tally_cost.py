"""What counting per step costs in Fig. 6's inner loop: the compiled fused step of the 60-run
batch (3 learners x 20 runs), bare, with the counts taken by a per-step ``record`` callback
(two in-place adds, as fig6 did), and with them folded into the step (``tally``, as it does
now). Medians of 7 blocks of 1000 steps (fig6's window) after a warm-up, one torch thread; the
three loops are timed in turn in every round, so they see the same machine.

    python benchmarks/window_tally_cost.py [--runs 20] [--rounds 7] [--window 1000]
"""

import argparse
import statistics
import time

import torch

from hysteretic_torchrl.engine.fused import FusedTeamLoop
from hysteretic_torchrl.experiments import fig6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20, help="runs per learner")
    parser.add_argument("--rounds", type=int, default=7, help="timed blocks of each loop")
    parser.add_argument("--window", type=int, default=1000, help="steps a block")
    args = parser.parse_args()
    torch.set_num_threads(1)
    window = args.window
    config = fig6.Fig6Config(runs=args.runs, progress=False)
    teams = {
        name: fig6.make_teams(config, torch.device("cpu"))[0]
        for name in ("bare", "record", "tally")
    }
    batch = teams["bare"].q_table.batch_size
    captures = torch.zeros(*batch, dtype=torch.int32)
    rewards = torch.zeros(*batch)

    def record(out):
        captures.add_(out.info["captures"].view(batch))
        rewards.add_(out.reward.sum(-1).view(batch))

    def tally(out):
        return out.info["captures"].view(batch), out.reward.sum(-1).view(batch)

    with torch.inference_mode():
        loops = {
            "bare": FusedTeamLoop(teams["bare"], compile=True),
            "record": FusedTeamLoop(teams["record"], compile=True),
            "tally": FusedTeamLoop(teams["tally"], compile=True, tally=tally),
        }
        kwargs = {
            "bare": {},
            "record": {"record": record},
            "tally": {"totals": (captures, rewards)},
        }
        observations = {k: t.env.reset()["agents", "observation"] for k, t in teams.items()}
        times = {k: [] for k in loops}
        for round_ in range(args.rounds + 1):  # round 0 compiles and warms up
            for name, loop in loops.items():
                start = time.perf_counter()
                observations[name] = loop.run(observations[name], window, **kwargs[name])
                if round_:
                    times[name].append((time.perf_counter() - start) / window * 1e6)
    us = {k: statistics.median(v) for k, v in times.items()}
    for name in loops:
        print(
            f"{name:6s} {us[name]:6.1f} us per step ({us[name] / us['bare']:.2f} x bare) -> "
            f"3e7 steps in {us[name] * 3e7 / 3.6e9:.2f} h"
        )


if __name__ == "__main__":
    main()
