"""Fig. 4: captures per 1000 steps in the two-predator pursuit, over 5e6 steps.

The paper's protocol (Sec. V-B): a 10 x 10 torus, two predators, alpha = 0.1, gamma = 0.9,
epsilon-greedy with epsilon = 0.1 for every learner, beta = 0.01 for the hysteretic ones, 20
runs of 5e6 steps each; the task goes on for ever (a capture re-places everyone), and the figure
plots the number of captures per 1000 steps, averaged over the runs.

The three independent learners run as one batch (learner, run); the centralized learner, whose
table covers the 25 joint actions, steps beside them in its own batch. Both step through
:class:`~hysteretic_torchrl.engine.fused.FusedTeamLoop` (``Team.step`` on plain tensors, bit
for bit).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path

import numpy as np
import torch

from hysteretic_torchrl.engine.runner import Runner
from hysteretic_torchrl.engine.teams import Team, stochastic_game_teams
from hysteretic_torchrl.envs import PursuitEnv, TensorStep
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
from hysteretic_torchrl.experiments.configs import FIG4_LEARNERS, WINDOW, Fig4Config
from hysteretic_torchrl.objectives.learners import resolve
from hysteretic_torchrl.output.files import check_out

LEARNERS = FIG4_LEARNERS
PAPER_PROTOCOL, PAPER = paper.FIG4_PROTOCOL, paper.FIG4


def make_teams(
    config: Fig4Config, device: torch.device, batch: Sequence[Fig4Config] | None = None
) -> list[Team]:
    """The learners' teams: those that batch together share one (batch ``(learner, run)``),
    the centralized one has its own; ``batch``: one point per config along a leading dim
    (:func:`~hysteretic_torchrl.engine.teams.stochastic_game_teams`)."""
    make_env = partial(
        PursuitEnv,
        both_onto_prey=config.both_onto_prey,
        prey_stay_probability=config.prey_stay_probability,
    )
    return stochastic_game_teams(make_env, config, device, batch)


def run(config: Fig4Config, on_window: Callable[[int], None] | None = None) -> dict:
    """Train every learner and return captures per 1000 steps (see :func:`main` for files);
    ``on_window(windows_done)`` is called after every 1000 steps (and the checkpoint due
    then)."""
    return run_batch([config], on_window)[0]


def run_batch(
    configs: Sequence[Fig4Config], on_window: Callable[[int], None] | None = None
) -> list[dict]:
    """:func:`run` for points that differ only in seed and rates, side by side in one batch
    (each point's report is the one :func:`run` gives it alone)."""
    config = configs[0]
    device = resolve_device(config.device)
    teams = make_teams(config, device, configs)
    n_windows = config.steps // WINDOW
    # Captures of every window of 1000 steps, per point, team row and run; on the device.
    captures = {
        f"captures_{i}": torch.zeros(
            *t.q_table.batch_size, n_windows, dtype=torch.int64, device=device
        )
        for i, t in enumerate(teams)
    }
    runner, wall = run_windows(
        "fig4",
        configs,
        teams,
        captures,
        [_tally] * len(teams),
        lambda i, w: (captures[f"captures_{i}"][..., w],),
        on_window,
        build="rows",  # the fastest for both teams (benchmarks/README.md)
    )

    reports = []
    for p, point in enumerate(configs):
        per_learner = {}
        for team, counts in zip(teams, captures.values(), strict=True):
            for row, name in enumerate(team.learners):
                per_learner[name] = counts[p, row].cpu().numpy().astype(np.float64)
        reports.append(summarize(point, per_learner, runner, wall, device))
    return reports


def _tally(out: TensorStep) -> tuple[torch.Tensor]:
    """A step's captures per env (the loop views them as (point, learner, run))."""
    return (out.info["captures"],)


def summarize(
    config: Fig4Config,
    per_learner: dict[str, np.ndarray],
    runner: Runner,
    wall: float,
    device: torch.device,
) -> dict:
    """Curves on the paper's axis (steps) and final values (the last 5% of the steps)."""
    names = resolve(config.learners)
    ends, last, results = learner_curves(
        {name: per_learner[name] for name in names}, PAPER, config.points, 0.05
    )
    x = ends * WINDOW
    steps_now = (runner.blocks - runner.resumed_blocks) * WINDOW
    report = {
        "experiment": "fig4",
        "seed": config.seed,
        "runs": config.runs,
        "steps": config.steps,
        "x_steps": x.tolist(),
        "final_over_last_steps": last * WINDOW,
        "wall_time_s": runner.elapsed_s,
        "steps_per_s": steps_now / wall if steps_now else None,
        "resumed_at_step": min(runner.resumed_blocks, config.steps // WINDOW) * WINDOW,
        "config": config_dict(config),
        "environment": environment_info(device),
        "results": results,
    }
    report.update(protocol(report, PAPER_PROTOCOL))
    return report


def main(config: Fig4Config, on_window: Callable[[int], None] | None = None) -> dict:
    """Run Fig. 4 and write ``fig4.json``, the CSV curves and ``fig4.png`` to ``config.out``
    (beside the checkpoint ``fig4_checkpoint.pt``)."""
    check_out(config.out, "fig4", config)
    report = run(config, on_window)
    write_curve_report(
        report,
        Path(config.out),
        x_key="x_steps",
        paper=PAPER,
        title=f"Pursuit, {report['runs']} runs (Fig. 4)",
        xlabel="steps",
        ylabel="captures per 1000 steps",
    )
    return report
