"""When compiling the fused step pays: its build time against the time it saves per step.

For the teams of each stochastic-game experiment at its paper's batch (20 runs) and of Table II:
the wall time of the first compiled step (trace + Inductor build; `--cold` empties Inductor's
on-disk cache first, otherwise a build of the same shapes reuses it) and the per-step cost eager
and compiled (medians of `--repeats` blocks of `--steps` steps). The break-even length is
build / (eager - compiled); `configs.COMPILE_MIN_STEPS` is set from it.

    python benchmarks/compile_threshold.py [--steps 2000] [--repeats 3] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from hysteretic_torchrl.engine.fused import FusedTeamLoop
from hysteretic_torchrl.engine.teams import stochastic_game_teams
from hysteretic_torchrl.envs import BallBalancingEnv
from hysteretic_torchrl.experiments import fig4, fig6, table2
from hysteretic_torchrl.experiments.configs import (
    Fig2Config,
    Fig4Config,
    Fig6Config,
    Table2Config,
)


def teams_of(name: str):
    cpu = torch.device("cpu")
    if name == "fig2":
        return stochastic_game_teams(BallBalancingEnv, Fig2Config(), cpu)
    if name == "fig4":
        return fig4.make_teams(Fig4Config(), cpu)
    if name == "fig6":
        return fig6.make_teams(Fig6Config(), cpu)
    return table2.make_teams(Table2Config(), cpu)


def per_step_us(loop, observation, steps: int, repeats: int):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        observation = loop.run(observation, steps)
        times.append((time.perf_counter() - start) / steps * 1e6)
    return statistics.median(times), observation


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--experiments", default="fig2,fig4,fig6,table2")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    with torch.inference_mode():
        for name in args.experiments.split(","):
            for i, team in enumerate(teams_of(name)):
                steps = args.steps if name != "table2" else max(args.steps // 20, 50)
                observation = team.env.reset()["agents", "observation"]
                eager, observation = per_step_us(
                    FusedTeamLoop(team), observation, steps, args.repeats
                )
                loop = FusedTeamLoop(team, compile=True)
                start = time.perf_counter()
                observation = loop.run(observation, 1)
                build = time.perf_counter() - start
                compiled, observation = per_step_us(loop, observation, steps, args.repeats)
                saved = eager - compiled
                row = {
                    "experiment": name,
                    "team": i,
                    "learners": team.learners,
                    "batch": list(team.q_table.batch_size),
                    "build_s": build,
                    "eager_us_per_step": eager,
                    "compiled_us_per_step": compiled,
                    "break_even_steps": build * 1e6 / saved if saved > 0 else None,
                }
                rows.append(row)
                print(
                    f"{name} team {i} {','.join(team.learners):40s} build {build:5.1f} s  "
                    f"eager {eager:7.1f} us  compiled {compiled:7.1f} us  "
                    f"break-even {row['break_even_steps'] or float('inf'):9.0f} steps",
                    flush=True,
                )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
