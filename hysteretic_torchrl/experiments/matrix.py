"""Repeated matrix games: the share of trials whose last joint action is optimal, for every
learner of the registry on the paper's games and the stochastic climbing games.

The protocol is the paper's (Sec. III-C): a trial is ``plays`` plays of the game from Q = 0 with
Boltzmann exploration, ``T_init = 5000`` and ``T <- 0.99 T`` per play; a trial succeeds when its
last joint action is optimal (in expectation, for the stochastic games); 3000 trials per cell.
Learners that bring their own exploration (their loss class has ``own_exploration``) act with
it instead, for the same number of plays. Table II (:mod:`~hysteretic_torchrl.experiments.table2`)
is this experiment on two games with the paper's four learners.

Every learner that batches with others shares one team, batch ``(game, learner, trial)``; each
team steps through :class:`~hysteretic_torchrl.engine.fused.FusedTeamLoop`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import torch

from hysteretic_torchrl.engine.fused import FusedTeamLoop
from hysteretic_torchrl.engine.split import SplitTeamLoop
from hysteretic_torchrl.engine.teams import Team, group_seeds, make_team, point_values
from hysteretic_torchrl.engine.threads import usable_cpus
from hysteretic_torchrl.envs import MatrixGameEnv, TensorStep
from hysteretic_torchrl.experiments import paper
from hysteretic_torchrl.experiments.batching import batch_identity
from hysteretic_torchrl.experiments.common import (
    announce,
    config_dict,
    environment_info,
    progress_bar,
    protocol,
    protocol_note,
    resolve_device,
    torch_threads,
    wilson_interval,
    write_json,
    write_text,
)
from hysteretic_torchrl.experiments.configs import (
    MATRIX_COMPILE_MIN_PLAYS,
    MatrixConfig,
    should_compile,
)
from hysteretic_torchrl.modules import BoltzmannExploration
from hysteretic_torchrl.objectives.learners import LEARNERS, batches, resolve, settings
from hysteretic_torchrl.output import drawing, figures
from hysteretic_torchrl.output.files import check_out

# The games by name: ``make(penalty_k) -> MatrixGameEnv`` (payoff tables: docs/benchmarks.md).
GAMES: dict[str, Callable[[float], MatrixGameEnv]] = {
    "climbing": lambda k: MatrixGameEnv.climbing(),
    "penalty": lambda k: MatrixGameEnv.penalty(k),
    "partially_stochastic_climbing": lambda k: MatrixGameEnv.partially_stochastic_climbing(),
    "fully_stochastic_climbing": lambda k: MatrixGameEnv.stochastic_climbing(),
}
PAPER_PROTOCOL = paper.TABLE2_PROTOCOL
TITLES = {
    "climbing": "Climbing",
    "penalty": "Penalty",
    "partially_stochastic_climbing": "Partially stochastic climbing",
    "fully_stochastic_climbing": "Fully stochastic climbing",
}


def stack(games: Sequence[MatrixGameEnv], points: int | None = None, **kwargs) -> MatrixGameEnv:
    """One env playing ``games`` side by side (:meth:`MatrixGameEnv.stack`); games with fewer
    payoff outcomes than the others get outcomes of probability 0, which are never drawn.
    ``points``: the same games once per point of a batch (a leading batch dim)."""
    outcomes = max(g.payoff.shape[-1] for g in games)
    pad = [outcomes - g.payoff.shape[-1] for g in games]
    payoff = torch.stack(
        [torch.cat([g.payoff, g.payoff[..., -1:].expand(*g.payoff.shape[:-1], p)], -1)
         for g, p in zip(games, pad, strict=True)]
    )  # fmt: skip
    probabilities = torch.stack(
        [torch.cat([g.probabilities, torch.zeros(*g.payoff.shape[:-1], p)], -1)
         for g, p in zip(games, pad, strict=True)]
    )  # fmt: skip
    if points is not None:
        payoff = payoff.expand(points, *payoff.shape).clone()
        probabilities = probabilities.expand(points, *probabilities.shape).clone()
    return MatrixGameEnv(payoff, probabilities, n_agents=games[0].n_agents, **kwargs)


def make_teams(
    config: Any,
    games: Sequence[str],
    learners: Sequence[str],
    device: torch.device,
    batch: Sequence[Any] | None = None,
) -> list[Team]:
    """The learners' teams, batch ``(game, learner, trial)``: the learners that batch together
    share one (the paper's four: the asymmetric rule with FMQ's heuristic weighted by ``c``, 0
    for the plain learners), each other one gets its own; seeds ``(env, explorer)`` per team.
    ``batch``: configs that differ only in seed and rates, one point each along a leading dim
    (see :func:`~hysteretic_torchrl.engine.teams.make_team`)."""
    envs = [GAMES[name](config.penalty_k) for name in games]
    groups = batches(learners)
    seed, alpha, beta = point_values(config, batch)
    seeds = group_seeds(seed, 2 * len(groups))
    return [
        make_team(
            partial(stack, envs, None if batch is None else len(batch)),
            group,
            runs=config.trials,
            alpha=alpha,
            beta=beta,
            gamma=0.0,
            explorer=partial(BoltzmannExploration, config.temperature, config.decay),
            seed=seeds[2 * i],
            explore_seed=seeds[2 * i + 1],
            device=device,
            prefix=(len(games),),
            options=_options(config),
        )
        for i, group in enumerate(groups)
    ]


def _options(config: Any) -> dict[str, dict[str, float]]:
    """Per learner, its loss's keyword arguments beyond the registry's: FMQ's ``c`` from
    ``--c``, then each learner's settings of ``--learners``."""
    found = settings(config.learners)
    return {**found, "fmq": {"c": config.c, **found.get("fmq", {})}}


def play(config: Any, teams: Sequence[Team], desc: str) -> dict[str, torch.Tensor]:
    """``config.plays`` plays of every team; per learner, the trials of each game whose last
    joint action is optimal, ``[*points, n_games]`` (``points``: the batch's leading dim of
    points, if it has one)."""
    plays, block = config.plays, 100
    optimal = {}
    bar = progress_bar(plays * len(teams), desc, config.progress)
    with torch.inference_mode(), torch_threads(config.threads):
        # The compile decision counts every team's plays: a run of many learners repays the
        # builds of its one-learner teams too (each of those alone runs ~1e8 plays).
        envs = sum(team.env.batch_size.numel() for team in teams)
        for team in teams:
            loop = _team_loop(config, team, envs)
            observation = team.env.reset()["agents", "observation"]
            kept = torch.empty(
                block, team.env.batch_size.numel(), dtype=torch.bool, device=observation.device
            )
            try:
                for done in range(0, plays, block):
                    steps = min(block, plays - done)
                    observation = loop.run(observation, steps, kept=(kept[:steps],))
                    bar.update(steps)
            finally:
                if isinstance(loop, SplitTeamLoop):
                    loop.close()
            last = kept[steps - 1].view(*team.q_table.batch_size)  # [*points, game, row, trial]
            for row, name in enumerate(team.learners):
                optimal[name] = last[..., row, :].sum(-1).cpu()
    bar.close()
    return optimal


def _team_loop(config: Any, team: Team, envs: int) -> FusedTeamLoop | SplitTeamLoop:
    """The loop of ``team``'s plays: compiled where the run (``envs``: every team's, plays
    of ``config.plays`` each) is long enough, and then, on CPU, its rows (the games, or a
    sweep's points) in parts side by side, a thread each: the same bits."""
    compile = should_compile(config.compile, config.plays * envs, MATRIX_COMPILE_MIN_PLAYS)
    # Every play keeps whether its joint action is optimal, so that every block (the last one
    # too) is the same kernel; the last play's is the result. One play a compiled call: at
    # thousands of trials a call's overhead is nothing beside its work, and the kernel builds
    # in two thirds of four plays' time. Vector code over the trials ("rows"): the plays'
    # `exp` over 8 trials at once, not over a row's 3 actions (benchmarks/README.md).
    loop = dict(compile=compile, announce=announce, keep=_optimal, unroll=1, build="rows")
    rows = 1 if team.rows is None else team.q_table.batch_size[team.rows_dim]
    threads = usable_cpus() if config.parallel_teams is None else config.parallel_teams
    parts = min(threads, rows)
    if compile and parts > 1 and team.env.device.type == "cpu":
        return SplitTeamLoop(team, parts, **loop)
    return FusedTeamLoop(team, **loop)


def _optimal(out: TensorStep) -> tuple[torch.Tensor]:
    """Whether each env's joint action is optimal (in expectation)."""
    return (out.info["optimal"],)


def run_games(
    config: Any,
    experiment: str,
    games: Sequence[str],
    paper: dict[str, dict[str, float]],
) -> dict:
    """Every (game, learner) cell: the share of optimal trials with its Wilson interval."""
    return run_games_batch([config], experiment, games, paper)[0]


def run_games_batch(
    configs: Sequence[Any],
    experiment: str,
    games: Sequence[str],
    paper: dict[str, dict[str, float]],
) -> list[dict]:
    """:func:`run_games` for points that differ only in seed and rates, side by side in one
    batch (each point's report is the one :func:`run_games` gives it alone)."""
    config = configs[0]
    batch_identity(configs)  # refuses points that do not batch
    device = resolve_device(config.device)
    learners = resolve(config.learners)
    teams = make_teams(config, games, learners, device, configs)
    start = time.perf_counter()
    optimal = play(config, teams, f"{experiment} plays")
    wall = time.perf_counter() - start
    return [
        _report(
            point,
            experiment,
            games,
            paper,
            {k: v[p] for k, v in optimal.items()},
            teams,
            wall,
            device,
        )
        for p, point in enumerate(configs)
    ]


def _report(
    config: Any,
    experiment: str,
    games: Sequence[str],
    paper: dict[str, dict[str, float]],
    optimal: dict[str, torch.Tensor],
    teams: Sequence[Team],
    wall: float,
    device: torch.device,
) -> dict:
    learners = resolve(config.learners)
    results = {}
    for g, game in enumerate(games):
        results[game] = {}
        for name in learners:
            k = int(optimal[name][g])
            own = getattr(LEARNERS[name].loss_class, "own_exploration", False)
            results[game][name] = {
                "optimal_fraction": k / config.trials,
                "ci95": list(wilson_interval(k, config.trials)),
                "optimal_trials": k,
                "paper": paper.get(game, {}).get(name),
                "exploration": "own" if own else "boltzmann",
            }
    agent_steps = teams[0].env.n_agents * len(games) * len(learners) * config.trials
    report = {
        "experiment": experiment,
        "seed": config.seed,
        "trials": config.trials,
        "plays": config.plays,
        "games": list(games),
        "wall_time_s": wall,
        "agent_steps_per_s": agent_steps * config.plays / wall,
        "config": config_dict(config),
        "environment": environment_info(device),
        "results": results,
    }
    report.update(protocol(report, PAPER_PROTOCOL))
    return report


def markdown(report: dict, title: str) -> str:
    """The cells as a table, ours [95% CI] beside the paper's where it has one."""
    games = report["games"]
    names = list(report["results"][games[0]])
    with_paper = [
        g for g in games if any(c["paper"] is not None for c in report["results"][g].values())
    ]
    header = ["learner"]
    for game in games:
        header.append(f"{TITLES[game]} (ours)")
        if game in with_paper:
            header.append(f"{TITLES[game]} (paper)")
    lines = [
        f"{title}: % of {report['trials']} trials whose last joint action is optimal "
        f"({report['plays']} plays, seed {report['seed']}); ours [95% CI]",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    for name in names:
        cells = []
        for game in games:
            r = report["results"][game][name]
            lo, hi = r["ci95"]
            cells.append(f"{100 * r['optimal_fraction']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]")
            if game in with_paper:
                cells.append("-" if r["paper"] is None else f"{100 * r['paper']:.1f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines.append("")
    note = protocol_note(report)
    if note is not None:
        lines += [note, ""]
    lines.append(
        f"Wall time {report['wall_time_s']:.1f} s "
        f"({report['agent_steps_per_s'] / 1e6:.1f} M agent-steps/s)."
    )
    return "\n".join(lines) + "\n"


def plot(report: dict, path: Path, title: str) -> Path:
    """Grouped bars per game: ours (with 95% CI) and the paper's where it has one."""
    return figures.optimal_bars(report, path, title, TITLES)


def write_report(report: dict, out: Path, title: str) -> None:
    """``<experiment>.json``, ``.md`` and ``.png`` in ``out``; the table on stdout."""
    name = report["experiment"]
    # The figure first: a helper process draws it while this one writes the rest.
    drawing.draw(figures.optimal_bars, report, out / f"{name}.png", title, TITLES)
    write_json(out / f"{name}.json", report)
    table = markdown(report, title)
    write_text(out / f"{name}.md", table)
    print(table, end="")


TITLE = "Repeated matrix games"


def main(config: MatrixConfig) -> dict:
    """Run every learner on the games and write ``matrix.json``, ``matrix.md`` and
    ``matrix.png`` to ``config.out``."""
    out = check_out(config.out, "matrix", config)
    games = [g.strip() for g in config.games.split(",") if g.strip()]
    report = run_games(config, "matrix", games, paper.TABLE2)
    write_report(report, out, TITLE)
    return report


def run_batch(configs: Sequence[MatrixConfig]) -> list[dict]:
    """The reports of points that differ only in seed and rates, side by side in one batch."""
    games = [g.strip() for g in configs[0].games.split(",") if g.strip()]
    return run_games_batch(configs, "matrix", games, paper.TABLE2)
