"""One shard of a sweep: its points run as one batch (``run_batch`` of the experiment), each
point's record written atomically to ``DIR/points/<id>.json``.

Run as ``python -m hysteretic_torchrl.sweeps.worker SHARD.json`` by the local engine (one
process per shard, so that a shard that dies takes no other with it), or called as
:func:`run_shard` in a Ray task (which returns the records to the driver instead).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

from hysteretic_torchrl.output.files import write_json, write_text


def point_path(out: Path, point_id: str) -> Path:
    return Path(out) / "points" / f"{point_id}.json"


def progress_path(out: Path, shard_id: str) -> Path:
    return Path(out) / "shards" / shard_id / "progress"  # removed with its folder


def run_shard(spec: dict[str, Any], report_progress: bool = False) -> list[dict[str, Any]]:
    """The records of a shard's points: ``{"id", "point", "replicate", "seed", "results",
    "report"}``, ``results`` the experiment's own results object and ``report`` the rest of
    what ``reproduce`` reports (config, wall time, ...). ``report_progress``: write the share
    of the run done to :func:`progress_path` every few seconds (experiments that step in
    windows of a known number)."""
    import importlib
    import inspect

    from hysteretic_torchrl.experiments import EXPERIMENTS

    experiment = EXPERIMENTS[spec["experiment"]]
    module = importlib.import_module(f"hysteretic_torchrl.experiments.{experiment.module}")
    configs = [experiment.config(**{**c, "out": Path(c["out"])}) for c in spec["configs"]]
    if hasattr(module, "run_batch"):
        hooks = len(inspect.signature(module.run_batch).parameters) > 1
        if report_progress and hooks and hasattr(configs[0], "steps"):
            total = configs[0].steps // 1000  # the pursuit figures' windows
            path = progress_path(spec["sweep_out"], spec["id"])
            reports = module.run_batch(configs, _Progress(path, total))
        else:
            reports = module.run_batch(configs)
    else:  # an experiment that cannot batch points: one after the other
        reports = [module.run(config) for config in configs]
    records = []
    for point, report in zip(spec["points"], reports, strict=True):
        rest = {k: v for k, v in report.items() if k != "results"}
        records.append({**point, "results": report["results"], "report": rest})
    return records


class _Progress:
    """``on_window(done)``: the share done, written at most every 2 s."""

    def __init__(self, path: Path, total: int) -> None:
        self.path, self.total, self.last = path, total, 0.0

    def __call__(self, done: int) -> None:
        now = time.monotonic()
        if now - self.last >= 2.0 or done >= self.total:
            self.last = now
            write_text(self.path, f"{done / self.total:.4f}\n")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    spec = json.loads(Path(argv[0]).read_text())
    import torch

    torch.set_num_threads(int(spec.get("threads", 1)))
    for record in run_shard(spec, report_progress=True):
        write_json(point_path(spec["sweep_out"], record["id"]), record)
    return 0


if __name__ == "__main__":
    sys.exit(main())
