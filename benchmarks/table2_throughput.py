"""Throughput of the Table II workload: the library against plain NumPy, in the same run.

Both run the same program: the batch (2 games x 4 learners x trials), Boltzmann exploration
over FMQ's heuristic value (c = 0 for all but FMQ), the asymmetric TD update and FMQ's
statistics, one play at a time. The NumPy reference is vectorized over trials like the library.
We report the median of repeated runs and the ratio of the two measured in the same process,
since this machine is noisy; `--full` also times the whole `reproduce table2` command (import,
run and files).

    python benchmarks/table2_throughput.py [--trials 3000] [--plays 1500] [--repeats 3] [--full]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from hysteretic_torchrl.envs import MatrixGameEnv
from hysteretic_torchrl.experiments import table2
from hysteretic_torchrl.objectives.learners import LEARNERS, resolve

N_GAMES, N_LEARNERS, N_AGENTS = 2, 4, 2


def numpy_table2(trials: int, plays: int, seed: int, config: table2.Table2Config) -> np.ndarray:
    """Plain NumPy Table II, vectorized over (game, learner, trial); returns the optimal share
    per game and learner."""
    rng = np.random.default_rng(seed)
    payoff = (
        np.stack(
            [
                MatrixGameEnv.climbing().expected_payoff.numpy(),
                MatrixGameEnv.penalty(config.penalty_k).expected_payoff.numpy(),
            ]
        )
        .reshape(N_GAMES, 1, 1, 9)
        .astype(np.float32)
    )
    # Each learner's decrease rate from the registry; FMQ's heuristic weighted by c, the
    # others' by 0 (the library batches them so).
    learners = resolve(config.learners)
    rates = [LEARNERS[n].rates(config.alpha, config.beta) for n in learners]
    beta = np.array([r["beta"] for r in rates], np.float32).reshape(1, -1, 1, 1)
    weights = [config.c if n == "fmq" else 0.0 for n in learners]
    c = np.array(weights, np.float32).reshape(1, -1, 1, 1, 1)
    alpha = np.float32(config.alpha)
    shape = (N_GAMES, N_LEARNERS, trials, N_AGENTS, 3)
    q = np.zeros(shape, np.float32)
    max_r = np.full(shape, -np.inf, np.float32)
    max_count = np.zeros(shape, np.float32)
    count = np.zeros(shape, np.float32)
    temperature = np.float32(config.temperature)
    lowest = np.finfo(np.float32).min
    for _ in range(plays):
        ev = q + c * (max_count / np.maximum(count, 1)) * np.maximum(max_r, lowest)
        logits = np.maximum((ev - ev.max(-1, keepdims=True)) / temperature, -80.0)
        cdf = np.exp(logits).cumsum(-1)
        u = rng.random(shape[:-1], dtype=np.float32) * cdf[..., -1]
        action = (cdf[..., 0] <= u).astype(np.int64) + (cdf[..., 1] <= u)
        cell = action[..., 0] * 3 + action[..., 1]
        reward = np.take_along_axis(np.broadcast_to(payoff, (*shape[:3], 9)), cell[..., None], -1)
        a = action[..., None]
        best = np.take_along_axis(max_r, a, -1)
        higher = reward[..., None] > best
        same = reward[..., None] == best
        np.put_along_axis(max_r, a, np.where(higher, reward[..., None], best), -1)
        seen = np.take_along_axis(max_count, a, -1)
        np.put_along_axis(max_count, a, np.where(higher, 1.0, seen + same), -1)
        np.put_along_axis(count, a, np.take_along_axis(count, a, -1) + 1, -1)
        q_sa = np.take_along_axis(q, a, -1)[..., 0]
        delta = reward - q_sa
        np.put_along_axis(q, a, (q_sa + np.where(delta >= 0, alpha, beta) * delta)[..., None], -1)
        temperature = np.float32(max(temperature * np.float32(config.decay), 1e-30))
    mean = payoff.reshape(N_GAMES, 1, 1, 9)
    optimal = np.take_along_axis(mean, cell[..., None], -1)[..., 0] == mean.max(-1)
    return optimal.mean(-1)


def library_table2(trials: int, plays: int, seed: int) -> dict:
    config = table2.Table2Config(trials=trials, plays=plays, seed=seed, progress=False)
    return table2.run(config)


def time_full_command(trials: int, plays: int) -> float:
    with tempfile.TemporaryDirectory() as out:
        cmd = [
            sys.executable,
            "-m",
            "hysteretic_torchrl",
            "reproduce",
            "table2",
            "--trials",
            str(trials),
            "--plays",
            str(plays),
            "--out",
            out,
            "--no-progress",
        ]
        start = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=3000)
    parser.add_argument("--plays", type=int, default=1500)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--full", action="store_true", help="also time the whole command")
    parser.add_argument("--json", type=Path, help="write the figures here")
    args = parser.parse_args()

    agent_steps = N_GAMES * N_LEARNERS * args.trials * args.plays * N_AGENTS
    config = table2.Table2Config(progress=False)
    lib, ref = [], []
    for r in range(args.repeats):  # interleaved, so both see the same machine load
        start = time.perf_counter()
        library_table2(args.trials, args.plays, r)
        lib.append(time.perf_counter() - start)
        start = time.perf_counter()
        numpy_table2(args.trials, args.plays, r, config)
        ref.append(time.perf_counter() - start)
    lib_s, ref_s = statistics.median(lib), statistics.median(ref)
    figures = {
        "workload": f"{N_GAMES * N_LEARNERS} cells x {args.trials} trials x {args.plays} plays",
        "agent_steps": agent_steps,
        "library_s": lib_s,
        "numpy_s": ref_s,
        "library_agent_steps_per_s": agent_steps / lib_s,
        "numpy_agent_steps_per_s": agent_steps / ref_s,
        "speedup_vs_numpy": ref_s / lib_s,
        "threads": torch.get_num_threads(),
        "repeats": args.repeats,
    }
    print(
        f"Table II workload: {figures['workload']} ({agent_steps / 1e6:.0f} M agent-steps), "
        f"median of {args.repeats}"
    )
    print(
        f"  library (TorchRL env + modules + losses): {lib_s:6.2f} s "
        f"{agent_steps / lib_s / 1e6:6.1f} M agent-steps/s"
    )
    print(
        f"  NumPy, vectorized over trials:            {ref_s:6.2f} s "
        f"{agent_steps / ref_s / 1e6:6.1f} M agent-steps/s"
    )
    print(f"  ratio library / NumPy speed: {ref_s / lib_s:.2f}x")
    if args.full:
        full = time_full_command(3000, 7500)
        figures["full_command_s"] = full
        print(f"  full `reproduce table2` (3000 x 7500, import and files included): {full:.1f} s")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")


if __name__ == "__main__":
    main()
