"""Table II: the share of trials whose last joint action is optimal, Climbing and Penalty games.

The paper's protocol (Sec. III-C): a trial is 7500 plays of the game from Q = 0; every learner
uses alpha = 0.1 and Boltzmann exploration with T_init = 5000 and T <- 0.99 T per play; hysteretic
learners use beta = 0.01 and FMQ the weight c = 10. A trial succeeds when its last joint action is
optimal; 3000 trials per cell.

All eight cells run as one tensor program: the batch is (game, learner, trial). Each learner is
the asymmetric TD rule with its own decrease rate beta, exploring by Boltzmann over FMQ's
heuristic value Q + c * freq(maxR) * maxR, which is Q itself for the learners with c = 0. This
is :mod:`~hysteretic_torchrl.experiments.matrix` on the paper's two games and four learners.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

from hysteretic_torchrl.engine.teams import Team
from hysteretic_torchrl.experiments import matrix, paper
from hysteretic_torchrl.experiments.configs import TABLE2_LEARNERS, Table2Config
from hysteretic_torchrl.output.files import check_out

LEARNERS = TABLE2_LEARNERS
PAPER_PROTOCOL, PAPER = paper.TABLE2_PROTOCOL, paper.TABLE2
TITLE = "Table II"


def _games(config: Table2Config) -> list[str]:
    return [game.strip() for game in config.games.split(",") if game.strip()]


def make_teams(config: Table2Config, device: torch.device) -> list[Team]:
    """The learners' teams (:func:`~hysteretic_torchrl.experiments.matrix.make_teams`)."""
    from hysteretic_torchrl.objectives.learners import resolve

    return matrix.make_teams(config, _games(config), resolve(config.learners), device)


def run(config: Table2Config) -> dict:
    """Run every cell of Table II and return the results (see :func:`main` for the files)."""
    return matrix.run_games(config, "table2", _games(config), PAPER)


def run_batch(configs: Sequence[Table2Config]) -> list[dict]:
    """:func:`run` for points that differ only in seed and rates, side by side in one batch."""
    return matrix.run_games_batch(configs, "table2", _games(configs[0]), PAPER)


def markdown(report: dict) -> str:
    """Our Table II beside the paper's, with 95% intervals."""
    return matrix.markdown(report, TITLE)


def plot(report: dict, path: Path) -> Path:
    """Grouped bars: ours (with 95% CI) and the paper's, per game and learner."""
    return matrix.plot(report, path, TITLE)


def main(config: Table2Config) -> dict:
    """Run Table II and write ``table2.json``, ``table2.md`` and ``table2.png`` to ``config.out``."""
    out = check_out(config.out, "table2", config)
    report = run(config)
    matrix.write_report(report, out, TITLE)
    return report
