"""Steps per second of the stochastic-game envs with their learners, at batch 1, 20, 60, 1000.

For each env (ball balancing, two-predator pursuit, partially observable pursuit) and batch size
B (runs stepping together) we time, per step of the whole batch: the env's own ``_step``,
TorchRL's ``env.step``, and a full training step of a team of independent (hysteretic) learners
and of the centralized learner (not in the partially observable pursuit: 16**4 x 5**4 values),
three ways: the TorchRL way (``Team.step`` = policy + ``env.step`` + in-place update, then
``step_mdp`` + ``maybe_reset``), the experiments' fused loop on plain tensors
(:class:`~hysteretic_torchrl.engine.fused.FusedTeamLoop`, bit for bit the same), and that
loop compiled (``--compile-batches``; ~10 s to build per graph, not counted). The matrix game's
``env.step`` at the same batch is timed in the same run as a reference, since this machine is
noisy; medians of repeated blocks, one torch thread.

    python benchmarks/stochastic_games_throughput.py [--batches 1 20 60 1000]
        [--compile-batches 20 60] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from functools import partial
from pathlib import Path

import torch

from hysteretic_torchrl.engine.fused import FusedTeamLoop
from hysteretic_torchrl.engine.teams import make_team
from hysteretic_torchrl.envs import (
    BallBalancingEnv,
    MatrixGameEnv,
    PartiallyObservablePursuitEnv,
    PursuitEnv,
)
from hysteretic_torchrl.modules import EpsilonGreedy

# env, alpha, beta (the paper's for its figure), whether the centralized learner runs there.
ENVS = {
    "ball_balancing": (BallBalancingEnv, 0.9, 0.1, True),
    "pursuit": (PursuitEnv, 0.1, 0.01, True),
    "po_pursuit": (PartiallyObservablePursuitEnv, 0.3, 0.03, False),
}


def per_step_us(fn, steps: int, repeats: int) -> float:
    """Median over ``repeats`` blocks of the time per call of ``fn(steps)`` (one block)."""
    fn(min(steps, 50))  # warm up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn(steps)
        times.append((time.perf_counter() - start) / steps * 1e6)
    return statistics.median(times)


def repeat(step):
    def block(steps: int) -> None:
        for _ in range(steps):
            step()

    return block


def team_step(team):
    state = {"td": team.env.reset()}

    def step():
        td = team.step(state["td"])
        state["td"] = team.env.maybe_reset(team.env.step_mdp(td))

    return repeat(step)


def fused_steps(team, compile: bool):
    loop = FusedTeamLoop(team, compile=compile)
    state = {"observation": team.env.reset()["agents", "observation"]}

    def block(steps: int) -> None:
        state["observation"] = loop.run(state["observation"], steps)

    if compile:
        block(2)  # build the graph outside the timing
    return block


def time_team(make_team, args, batch: int) -> dict:
    timings = {
        "torchrl": per_step_us(team_step(make_team()), args.steps, args.repeats),
        "fused": per_step_us(fused_steps(make_team(), False), args.steps, args.repeats),
    }
    if batch in args.compile_batches:
        timings["compiled"] = per_step_us(fused_steps(make_team(), True), args.steps, args.repeats)
    return timings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=list(ENVS), choices=list(ENVS))
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 20, 60, 1000])
    parser.add_argument("--compile-batches", type=int, nargs="*", default=[20, 60])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(1)
    device = torch.device("cpu")
    rows = []
    with torch.inference_mode():
        for name in args.envs:
            make, alpha, beta, with_centralized = ENVS[name]
            for batch in args.batches:
                env = make(batch_size=(batch,), seed=0)
                td = env.reset()
                td["agents", "action"] = torch.zeros(batch, env.n_agents, dtype=torch.long)
                bare = per_step_us(repeat(lambda env=env, td=td: env._step(td)), args.steps, 5)
                full = per_step_us(repeat(lambda env=env, td=td: env.step(td)), args.steps, 5)
                ref_env = MatrixGameEnv(batch_size=(batch,), seed=0)
                ref_td = ref_env.reset()
                ref_td["agents", "action"] = torch.zeros(batch, 2, dtype=torch.long)
                ref = per_step_us(repeat(lambda e=ref_env, t=ref_td: e.step(t)), args.steps, 5)
                common = dict(
                    runs=batch,
                    alpha=alpha,
                    beta=beta,
                    gamma=0.9,
                    explorer=partial(EpsilonGreedy, 0.1),
                    seed=0,
                    device=device,
                )
                row = {
                    "env": name,
                    "batch": batch,
                    "env_step_us": full,
                    "env__step_us": bare,
                    "matrix_game_env_step_us": ref,
                    "env_step_vs_matrix_game": full / ref,
                }
                teams = {"hysteretic": partial(make_team, make, ["hysteretic"], **common)}
                if with_centralized:
                    teams["centralized"] = partial(make_team, make, ["centralized"], **common)
                line = f"{name:15s} B={batch:5d}  _step {bare:6.0f} us  env.step {full:6.0f} us"
                for team_name, build in teams.items():
                    for way, us in time_team(build, args, batch).items():
                        row[f"{team_name}_team_step_us_{way}"] = us
                        row[f"{team_name}_run_steps_per_s_{way}"] = batch * 1e6 / us
                        line += f"  {team_name} {way} {us:6.0f} us"
                rows.append(row)
                print(f"{line}  | matrix env.step {ref:5.0f} us", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
