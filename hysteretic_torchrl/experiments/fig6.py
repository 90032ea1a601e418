"""Fig. 6: captures per 1000 steps in the partially observable four-predator pursuit, over 3e7
steps.

The paper's protocol (Sec. VI): a 7 x 7 torus, four predators perceiving each other and the prey
coarsely (16**4 observations each), alpha = 0.3, gamma = 0.9, epsilon-greedy with epsilon = 0.05,
beta = 0.03 for the hysteretic learners, 20 runs; the figure plots the number of captures per
1000 steps, averaged over the runs, for Distributed and Hysteretic Q-learning (Decentralized
Q-learning is said to learn nothing in 1e7 steps; we run it too). There is no centralized learner:
its table would hold 16**4 x 5**4 values.

The three independent learners run as one batch (learner, run) built by
:func:`~hysteretic_torchrl.engine.teams.make_teams`. A full run takes hours, so it writes a
checkpoint every ``checkpoint_every`` steps (:class:`~hysteretic_torchrl.engine.runner.Runner`),
and a rerun with the same config goes on from it: the result is bit for bit the one of an
uninterrupted run. A rerun with more ``--steps`` extends a finished run.

The inner loop is :class:`~hysteretic_torchrl.engine.fused.FusedTeamLoop`: ``Team.step``
+ ``step_mdp`` on plain tensors (the same modules, draws and arithmetic, without the TensorDict
and TorchRL ``env.step`` plumbing, which costs more than the step itself here).
"""

from __future__ import annotations

import resource
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path

import numpy as np
import torch

from hysteretic_torchrl.engine.teams import Team, stochastic_game_teams
from hysteretic_torchrl.envs import PartiallyObservablePursuitEnv, TensorStep
from hysteretic_torchrl.experiments import paper
from hysteretic_torchrl.experiments.common import (
    config_dict,
    environment_info,
    learner_curves,
    protocol,
    resolve_device,
    run_windows,
    write_curve_report,
)
from hysteretic_torchrl.experiments.configs import FIG6_LEARNERS, WINDOW, Fig6Config
from hysteretic_torchrl.output.files import check_out

LEARNERS = FIG6_LEARNERS
PAPER_PROTOCOL, PAPER, PAPER_AT_1E7 = paper.FIG6_PROTOCOL, paper.FIG6, paper.FIG6_AT_1E7
CHECKPOINT = "fig6_checkpoint.pt"


def make_teams(
    config: Fig6Config, device: torch.device, batch: Sequence[Fig6Config] | None = None
) -> list[Team]:
    """The learners' teams (the paper's three batch together, ``(learner, run)``);
    ``batch``: one point per config along a leading dim
    (:func:`~hysteretic_torchrl.engine.teams.stochastic_game_teams`)."""
    make_env = partial(
        PartiallyObservablePursuitEnv,
        reward_timing=config.reward_timing,
        after_capture=config.after_capture,
        collisions=config.collisions,
        collision_reward=config.collision_reward,
        teammate_order=config.teammate_order,
    )
    return stochastic_game_teams(make_env, config, device, batch)


def run(config: Fig6Config, on_window: Callable[[int], None] | None = None) -> dict:
    """Train every learner and return captures per 1000 steps (see :func:`main` for files).

    ``on_window(windows_done)`` is called after every 1000 steps (and the checkpoint due then).
    """
    return run_batch([config], on_window)[0]


def run_batch(
    configs: Sequence[Fig6Config], on_window: Callable[[int], None] | None = None
) -> list[dict]:
    """:func:`run` for points that differ only in seed and rates, side by side in one batch
    (each point's report is the one :func:`run` gives it alone)."""
    config = configs[0]
    device = resolve_device(config.device)
    teams = make_teams(config, device, configs)
    n_windows = config.steps // WINDOW
    results = {}
    for i, team in enumerate(teams):
        shape = (*team.q_table.batch_size, n_windows)
        # Captures of every window of 1000 steps, per (point, learner, run); on the device.
        results[f"captures_{i}"] = torch.zeros(shape, dtype=torch.int32, device=device)
        # The sum of the four predators' rewards in each window (diagnostic: learning shows
        # here before it shows in captures).
        results[f"rewards_{i}"] = torch.zeros(shape, device=device)
    runner, wall = run_windows(
        "fig6",
        configs,
        teams,
        results,
        [_window_tally] * len(teams),
        lambda i, w: (results[f"captures_{i}"][..., w], results[f"rewards_{i}"][..., w]),
        on_window,
    )
    steps_now = (runner.blocks - runner.resumed_blocks) * WINDOW
    reports = []
    for p, point in enumerate(configs):
        per_learner, reward_sums = {}, {}
        for i, team in enumerate(teams):
            for row, name in enumerate(team.learners):
                for into, key in ((per_learner, "captures"), (reward_sums, "rewards")):
                    into[name] = results[f"{key}_{i}"][p, row].cpu().numpy().astype(np.float64)
        reports.append(
            summarize(
                point,
                per_learner,
                reward_sums,
                device,
                runner.elapsed_s,
                steps_now / wall if steps_now else None,
                min(runner.resumed_blocks, n_windows) * WINDOW,
            )
        )
    return reports


def _window_tally(out: TensorStep) -> tuple[torch.Tensor, torch.Tensor]:
    """A step's captures and the four predators' summed reward, per env (the loop views them
    as (point, learner, run))."""
    return out.info["captures"], out.reward.sum(-1)


def summarize(
    config: Fig6Config,
    per_learner: dict[str, np.ndarray],
    reward_sums: dict[str, np.ndarray],
    device: torch.device,
    wall: float,
    steps_per_s: float | None,
    resumed_at: int,
) -> dict:
    """Curves on the paper's axis (steps), final values (the last 5% of the steps) and, when
    the run gets there, the value at 1e7 steps (the 5% of steps before it); beside each, the
    curve of the reward the four predators collect per 1000 steps (``reward_curve``)."""
    ends, last, results = learner_curves(per_learner, PAPER, config.points, 0.05)
    _, _, reward_results = learner_curves(reward_sums, PAPER, config.points, 0.05)
    n_windows = next(iter(per_learner.values())).shape[1]
    at = 10_000_000 // WINDOW
    for name, r in results.items():
        r["reward_curve"] = reward_results[name]["curve"]
        r["reward_final"] = reward_results[name]["final"]
        r["paper_at_1e7"] = PAPER_AT_1E7.get(name)
        if n_windows >= at:
            series = per_learner[name][:, at - at // 20 : at].mean(1)
            r["at_1e7"] = {"mean": float(series.mean()), "runs": int(series.shape[0])}
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    report = {
        "experiment": "fig6",
        "seed": config.seed,
        "runs": config.runs,
        "steps": n_windows * WINDOW,
        "x_steps": (ends * WINDOW).tolist(),
        "final_over_last_steps": last * WINDOW,
        "wall_time_s": wall,
        "steps_per_s": steps_per_s,
        "resumed_at_step": resumed_at,
        "peak_memory_mb": peak,
        "config": config_dict(config),
        "environment": environment_info(device),
        "results": results,
    }
    report.update(protocol(report, PAPER_PROTOCOL))
    return report


def main(config: Fig6Config, on_window: Callable[[int], None] | None = None) -> dict:
    """Run Fig. 6 and write ``fig6.json``, the CSV curves and ``fig6.png`` to ``config.out``
    (beside the checkpoint ``fig6_checkpoint.pt``)."""
    check_out(config.out, "fig6", config)
    report = run(config, on_window)
    write_curve_report(
        report,
        Path(config.out),
        x_key="x_steps",
        paper=PAPER,
        title=f"Partially observable pursuit, {report['runs']} runs (Fig. 6)",
        xlabel="steps",
        ylabel="captures per 1000 steps",
    )
    return report
