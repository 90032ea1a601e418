"""What every experiment shares: configs as CLI flags, seeds, progress, statistics and atomic
result files."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hysteretic_torchrl.experiments import drawing
from hysteretic_torchrl.experiments.figures import (  # noqa: F401  (re-exported)
    plot_curves,
    pyplot,
    save_figure,
)
from hysteretic_torchrl.experiments.outputs import (  # noqa: F401  (re-exported)
    atomic_write,
    csv_log_dirs,
    finish_csv_log,
    identity,
    write_json,
    write_text,
)

PROGRESS_FORMAT = (
    "{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}{postfix}]"
)


def derive_seeds(seed: int, n: int) -> list[int]:
    """``n`` independent seeds from one (the env's, the exploration's, ...)."""
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(n, dtype=np.uint64) >> 1]


def resolve_device(name: str) -> torch.device:
    """The device called ``name``, refused with a ValueError if it is not available here."""
    try:
        device = torch.device(name)
    except RuntimeError as err:
        raise ValueError(f"unknown device {name!r}") from err
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' requested but CUDA is not available on this machine")
    return device


@contextmanager
def torch_threads(n: int = 1) -> Iterator[None]:
    """Run the block with ``n`` intra-op threads, restored after. The per-step tensors of the
    tabular runs are tiny: a second thread only spins, and on a busy 2-core machine it ran up to
    10x slower (measured)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def announce(line: str) -> None:
    """A line on stderr above the progress bars (tqdm's write keeps a bar intact)."""
    import sys

    from tqdm.auto import tqdm

    tqdm.write(line, file=sys.stderr)


def progress_bar(total: int, desc: str, enabled: bool = True):
    """A tqdm bar on stderr (a silent stand-in when ``enabled`` is False)."""
    from tqdm.auto import tqdm

    return tqdm(
        total=total,
        desc=desc,
        disable=not enabled,
        bar_format=PROGRESS_FORMAT,
        mininterval=0.5,
        leave=True,
    )


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion (sound near 0 and 1)."""
    if n <= 0:
        return (float("nan"), float("nan"))
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # The interval contains p; the min/max only undo rounding at p = 0 or 1.
    return (max(0.0, min(p, centre - half)), min(1.0, max(p, centre + half)))


def bootstrap_ci95(
    samples: np.ndarray, axis: int = 0, resamples: int = 2000, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """95% percentile-bootstrap interval of the mean along ``axis`` (the runs): the runs are
    resampled with replacement ``resamples`` times and the interval is the 2.5% and 97.5%
    quantiles of the resampled means. It needs no normality and stays within the range of the
    runs' values, so a count (captures) never gets a negative bound; the fixed seed gives the
    same interval every time. One run: the interval is that run's value.

    Examples:
        >>> low, high = bootstrap_ci95(np.array([0.0, 0.0, 0.0, 1.0]))
        >>> float(low), float(high)
        (0.0, 0.75)
    """
    x = np.moveaxis(np.asarray(samples, dtype=np.float64), axis, 0)
    if x.shape[0] < 2:
        return x.mean(0), x.mean(0)
    rng = np.random.default_rng(seed)
    index = rng.integers(0, x.shape[0], size=(resamples, x.shape[0]))
    means = x[index].mean(1)
    low, high = np.percentile(means, [2.5, 97.5], axis=0)
    return low, high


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


def curve_summary(samples: np.ndarray) -> dict:
    """Mean over runs (axis 0) of a ``[runs, points]`` curve with its 95% band
    (:func:`bootstrap_ci95`)."""
    samples = np.asarray(samples, dtype=np.float64)
    low, high = bootstrap_ci95(samples, axis=0)
    return {"mean": samples.mean(0).tolist(), "low": low.tolist(), "high": high.tolist()}


def final_summary(values: np.ndarray) -> dict:
    """Mean over runs of a per-run final value, with its 95% interval
    (:func:`bootstrap_ci95`)."""
    values = np.asarray(values, dtype=np.float64)
    low, high = bootstrap_ci95(values)
    return {
        "mean": float(values[:, None].mean(0)[0]),  # summed down the runs, as the curves are
        "ci95": [float(low), float(high)],
        "interval": "95% percentile bootstrap over runs",
        "runs": int(values.shape[0]),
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
