"""What the experiments share: devices, the environment recorded beside results, learning
curves binned and written, the paper's protocol beside a run's, and the pursuit figures'
protocol of windows (:func:`run_windows`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hysteretic_torchrl.engine.runner import Runner, Tally
from hysteretic_torchrl.engine.teams import Team
from hysteretic_torchrl.engine.threads import torch_threads
from hysteretic_torchrl.experiments.batching import batch_identity
from hysteretic_torchrl.experiments.configs import WINDOW, should_compile
from hysteretic_torchrl.output import drawing

# Re-exported: the names experiments (and users' scripts) have imported from here.
from hysteretic_torchrl.output.figures import plot_curves, pyplot, save_figure  # noqa: F401
from hysteretic_torchrl.output.files import (  # noqa: F401
    atomic_write,
    csv_log_dirs,
    finish_csv_log,
    identity,
    write_json,
    write_text,
)
from hysteretic_torchrl.output.progress import PROGRESS_FORMAT, announce, progress_bar  # noqa: F401
from hysteretic_torchrl.output.stats import (  # noqa: F401
    bootstrap_ci95,
    curve_summary,
    final_summary,
    wilson_interval,
)
from hysteretic_torchrl.streams import derive_seeds  # noqa: F401


def resolve_device(name: str) -> torch.device:
    """The device called ``name``, refused with a ValueError if it is not available here."""
    try:
        device = torch.device(name)
    except RuntimeError as err:
        raise ValueError(f"unknown device {name!r}") from err
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' requested but CUDA is not available on this machine")
    return device


def config_dict(config: Any) -> dict:
    """A JSON-friendly dict of a config dataclass."""
    return {
        k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(config).items()
    }


def environment_info(device: torch.device) -> dict:
    """Versions and device, recorded beside every result."""
    import torchrl

    return {
        "torch": str(torch.__version__),  # a plain str: torch's own type unpickles only with torch
        "torchrl": str(torchrl.__version__),
        "device": str(device),
        "threads": torch.get_num_threads(),
    }


def log_curves(out: Path, name: str, x: np.ndarray, curves: dict[str, dict], x_name: str) -> Path:
    """Write the mean curves through TorchRL's CSV logger (one CSV per learner and statistic,
    under ``out/<name>_curves``, moved there whole when written); returns that folder."""
    from torchrl.record.loggers.csv import CSVLogger

    partial, final = csv_log_dirs(out, f"{name}_curves")
    logger = CSVLogger(exp_name=final.name, log_dir=str(partial))
    for learner, curve in curves.items():
        for stat in ("mean", "low", "high"):
            for step, value in zip(x.tolist(), curve[stat], strict=True):
                logger.log_scalar(f"{learner}_{stat}", float(value), step=int(step))
    logger.log_hparams({"x": x_name})
    return finish_csv_log(partial, final)


def learner_curves(
    per_learner: dict[str, np.ndarray], paper: dict[str, float], points: int, last: float
) -> tuple[np.ndarray, int, dict]:
    """Each learner's ``[runs, n]`` series binned into ``points`` means over runs (the curve,
    with its 95% band) and its last ``last`` fraction averaged into the final value.

    Returns ``(bin_ends, n_last, results)``: the end index of each bin, the number of entries
    the final value averages, and ``results[learner] = {"curve", "final", "paper_final"}``.
    """
    n = next(iter(per_learner.values())).shape[1]
    edges = np.linspace(0, n, min(points, n) + 1).astype(int)
    n_last = max(1, int(n * last))
    results = {}
    for name, series in per_learner.items():
        bins = zip(edges[:-1], edges[1:], strict=True)
        binned = np.stack([series[:, a:b].mean(1) for a, b in bins], 1)
        results[name] = {
            "curve": curve_summary(binned),
            "final": final_summary(series[:, -n_last:].mean(1)),
            "paper_final": paper.get(name),  # None: the paper has no such curve
        }
    return edges[1:], n_last, results


def protocol(report: dict, paper: dict[str, int]) -> dict:
    """The paper's protocol lengths (``{"runs": 20, "steps": 5_000_000}``) beside the run's,
    and whether the run is long enough for its numbers to be compared with the paper's."""
    return {
        "paper_protocol": dict(paper),
        "comparable_with_paper": all(report[key] >= value for key, value in paper.items()),
    }


def protocol_note(report: dict) -> str | None:
    """One line saying that a run shorter than the paper's is a smoke test, or None."""
    if report.get("comparable_with_paper", True):
        return None
    paper = report["paper_protocol"]
    ours = " x ".join(f"{report[key]} {key}" for key in paper)
    theirs = " x ".join(f"{value} {key}" for key, value in paper.items())
    return (
        f"note: {ours}, against the paper's {theirs}: a smoke test, whose numbers are not "
        "comparable with the paper's"
    )


def write_curve_report(
    report: dict,
    out: Path,
    *,
    x_key: str,
    paper: dict[str, float],
    title: str,
    xlabel: str,
    ylabel: str,
) -> None:
    """Write a learning-curve experiment's JSON, CSV curves and PNG, and print its finals."""
    name = report["experiment"]
    curves = {learner: r["curve"] for learner, r in report["results"].items()}
    x = np.array(report[x_key])
    # The figure first: a helper process draws it while this one writes the rest.
    drawing.draw(
        plot_curves,
        out / f"{name}.png",
        x,
        curves,
        paper,
        title=title,
        xlabel=xlabel,
        ylabel=ylabel,
    )
    log_curves(out, name, x, curves, xlabel)
    write_json(out / f"{name}.json", report)
    for learner, r in report["results"].items():
        lo, hi = r["final"]["ci95"]
        paper_final = (
            "not in the paper" if r["paper_final"] is None else f"paper ~{r['paper_final']}"
        )
        print(
            f"{learner:17s} final {r['final']['mean']:7.1f} [{lo:.1f}, {hi:.1f}] {ylabel} "
            f"({paper_final})"
        )
    note = protocol_note(report)
    if note is not None:
        print(note)
    print(f"wall time {report['wall_time_s']:.0f} s")


def run_windows(
    experiment: str,
    configs: Sequence[Any],
    teams: Sequence[Team],
    results: dict[str, torch.Tensor],
    tallies: Sequence[Tally],
    totals: Callable[[int, int], tuple[torch.Tensor, ...]],
    on_window: Callable[[int], None] | None = None,
    build: str = "auto",
) -> tuple[Runner, float]:
    """The pursuit figures' protocol: every team ``config.steps`` steps in windows of
    :data:`~hysteretic_torchrl.experiments.configs.WINDOW` steps, team ``i``'s tally adding
    into ``totals(i, window)``, compiled as ``build`` (:class:`FusedTeamLoop`'s); returns the
    runner and the wall time of the windows run now."""
    config = configs[0]
    n_windows = config.steps // WINDOW
    with torch.inference_mode(), torch_threads(config.threads):
        runner = Runner(
            experiment,
            batch_identity(configs),
            teams,
            results,
            block_steps=WINDOW,
            tallies=tallies,
            checkpoint_every=config.checkpoint_every // WINDOW,
            out=config.out,
            resume=config.resume,
            compile=should_compile(config.compile, config.steps),
            parallel=config.parallel_teams,
            build=build,
            announce=announce,
            progress_bar=progress_bar,
        )

        def window(w: int) -> None:
            runner.each_team(lambda i: runner.step(i, totals=totals(i, w)))

        wall = runner.run(
            window,
            lambda w: w >= n_windows,
            progress=lambda w: w * WINDOW,
            total=n_windows * WINDOW,
            desc=f"{experiment} steps",
            show=config.progress,
            on_block=on_window,
        )
    return runner, wall
