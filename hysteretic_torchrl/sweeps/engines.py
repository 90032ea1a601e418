"""Where a sweep's shards run: local processes, or Ray tasks on a local Ray or a cluster.

Both engines run every shard at most twice (a shard that fails or dies is retried once) and then
report it; the other shards still finish. ``on_done(shard, records)`` is called in the
sweep's process as each shard ends (the local engine's workers have written their records
already; Ray's come back as the task's value and ``on_done`` writes them).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

ATTEMPTS = 2  # a shard that fails is retried once
Done = Callable[[dict[str, Any], list[dict[str, Any]] | None], None]


def run_local(
    shards: Sequence[dict[str, Any]],
    workers: int,
    out: Path,
    on_done: Done,
    on_progress: Callable[[list[float]], None] | None = None,
) -> list[dict[str, Any]]:
    """Every shard in its own process (``python -m hysteretic_torchrl.sweeps.worker``), at
    most ``workers`` at a time; returns the shards that failed twice (each with its log).
    ``on_progress(shares)``: every 2 s, the share done of each running shard that says."""
    pending = [(shard, 1) for shard in shards]
    running: list[tuple[subprocess.Popen, dict[str, Any], int, Any]] = []
    failed = []
    env = dict(os.environ)
    shown = 0.0
    try:
        while pending or running:
            while pending and len(running) < workers:
                shard, attempt = pending.pop(0)
                running.append((*_start(shard, out, env), attempt))
            time.sleep(0.05)
            if on_progress is not None and time.monotonic() - shown >= 2.0:
                shown = time.monotonic()
                on_progress([s for s in (_share(shard, out) for _, shard, _, _ in running) if s])
            for entry in list(running):
                process, shard, log, attempt = entry
                if process.poll() is None:
                    continue
                running.remove(entry)
                log.close()
                if process.returncode == 0:
                    on_done(shard, None)
                elif attempt < ATTEMPTS:
                    pending.append((shard, attempt + 1))
                else:
                    failed.append(_failure(shard, f"exit status {process.returncode}", out))
    finally:  # interrupted: the shards in flight are lost, their checkpoints stay
        for process, _, log, _ in running:
            process.kill()
            process.wait()
            log.close()
    return failed


def _start(shard: dict[str, Any], out: Path, env: dict[str, str]):
    spec = _log_path(shard, out).with_suffix(".json")
    spec.write_text(json.dumps(shard))
    log = open(_log_path(shard, out), "ab")  # noqa: SIM115 (closed when the process ends)
    command = [sys.executable, "-m", "hysteretic_torchrl.sweeps.worker", str(spec)]
    return subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env), shard, log


def _share(shard: dict[str, Any], out: Path) -> float | None:
    from hysteretic_torchrl.sweeps.worker import progress_path

    try:
        return float(progress_path(out, shard["id"]).read_text())
    except (OSError, ValueError):
        return None


def _log_path(shard: dict[str, Any], out: Path) -> Path:
    folder = Path(out) / "shards"
    folder.mkdir(parents=True, exist_ok=True)
    return folder / f"{shard['id']}.log"


def _failure(shard: dict[str, Any], why: str, out: Path) -> dict[str, Any]:
    return {
        "shard": shard["id"],
        "points": [p["id"] for p in shard["points"]],
        "error": why,
        "log": str(_log_path(shard, out)),
    }


def run_ray(
    shards: Sequence[dict[str, Any]],
    workers: int,
    out: Path,
    on_done: Done,
    *,
    address: str | None,
    threads: int,
) -> list[dict[str, Any]]:
    """Every shard as a Ray task (``address``: a cluster's, None: a local Ray), at most
    ``workers`` in flight; Ray retries a task whose worker dies or raises once."""
    import ray

    from hysteretic_torchrl.sweeps.worker import run_shard

    env_vars = {"OMP_NUM_THREADS": str(threads), "RL_LOGGING_LEVEL": "WARNING"}
    ray.init(
        address=address,
        runtime_env={"env_vars": env_vars},
        include_dashboard=False,
        log_to_driver=False,
        ignore_reinit_error=True,
    )
    task = ray.remote(num_cpus=threads, max_retries=ATTEMPTS - 1, retry_exceptions=True)(run_shard)
    pending = list(shards)
    in_flight: dict[Any, dict[str, Any]] = {}
    failed = []
    try:
        while pending or in_flight:
            while pending and len(in_flight) < workers:
                shard = pending.pop(0)
                in_flight[task.remote(shard)] = shard
            ready, _ = ray.wait(list(in_flight), num_returns=1)
            shard = in_flight.pop(ready[0])
            try:
                records = ray.get(ready[0])
            except Exception as error:  # the task's error, after its retry
                failed.append(_failure(shard, f"{type(error).__name__}: {error}"[:300], out))
                continue
            on_done(shard, records)
    finally:
        for ref in in_flight:
            ray.cancel(ref, force=True)
    return failed


def ray_available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True
