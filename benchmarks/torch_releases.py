"""One command under several torch releases, back to back: wall time and results.

Each ``--python`` is the interpreter of a virtual environment with the package installed
(e.g. ``.venv/bin/python`` with torch 2.13.0 and ``.venv-torch-2.14.1/bin/python``, as
``make test-torch`` makes it). The command (``hysteretic-torchrl reproduce ...`` with the
arguments after ``--``) runs once per environment to warm its caches (the kernels stored, as
users have them after their first run), then ``--repeats`` times in each, interleaved, each
a whole process timed from start to exit. We print the medians, each release's ratio to the
first's, the compiled path each took (its stderr notice, if any), and whether each gave the
first's results (``results`` of ``OUT/<experiment>.json``) exactly. A ``--python`` may start
with environment settings, ``"HYSTERETIC_TORCHRL_COMPILER=torch.compile .venv/bin/python"``:
the same torch through another compiled path.

    python benchmarks/torch_releases.py --python .venv/bin/python .venv-torch-2.14.1/bin/python \\
        [--repeats 3] [--json PATH] -- reproduce fig4 --runs 20 --steps 1000000
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def run(variant: str, command: list[str], out: Path) -> tuple[float, str, str]:
    """Wall seconds, torch's version and the stderr lines the package wrote, of one run into
    an ``out`` of its own (emptied: a figure's rerun would resume from its checkpoint)."""
    shutil.rmtree(out, ignore_errors=True)
    *settings, python = shlex.split(variant)
    env = {**os.environ, **ONE_THREAD, **dict(s.split("=", 1) for s in settings)}
    start = time.perf_counter()
    done = subprocess.run(
        [python, "-m", "hysteretic_torchrl", *command, "--out", str(out), "--no-progress"],
        capture_output=True,
        text=True,
        env=env,
    )
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"{python}: exit {done.returncode}: {done.stderr.strip()[-500:]}")
    version = subprocess.run(
        [python, "-c", "import torch; print(torch.__version__)"], capture_output=True, text=True
    ).stdout.strip()
    if settings:
        version += f" ({' '.join(settings)})"
    notices = [line for line in done.stderr.splitlines() if line.startswith("hysteretic_torchrl:")]
    return wall, version, " | ".join(notices)


def results(out: Path, experiment: str) -> object:
    return json.loads((out / f"{experiment}.json").read_text())["results"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--python", nargs="+", required=True)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", default=None)
    parser.add_argument("command", nargs=argparse.REMAINDER)
    args = parser.parse_args()
    command = [c for c in args.command if c != "--"]
    if len(command) < 2 or command[0] != "reproduce":
        parser.error("give the command after --: reproduce EXPERIMENT [flags]")
    experiment = command[1]
    with tempfile.TemporaryDirectory() as folder:
        outs = [Path(folder) / f"env{i}" for i in range(len(args.python))]
        walls: list[list[float]] = [[] for _ in args.python]
        info = []
        for python, out in zip(args.python, outs, strict=True):  # warm each one's caches
            _, version, notices = run(python, command, out)
            info.append({"variant": python, "torch": version, "notices": notices})
        for r in range(args.repeats):
            order = list(range(len(args.python)))
            if r % 2:
                order.reverse()
            for i in order:
                walls[i].append(run(args.python[i], command, outs[i])[0])
        first = results(outs[0], experiment)
        report = {"command": command, "repeats": args.repeats, "releases": []}
        for i, entry in enumerate(info):
            median = statistics.median(walls[i])
            entry.update(
                wall_s=median,
                walls_s=walls[i],
                ratio_to_first=median / statistics.median(walls[0]),
                same_results_as_first=results(outs[i], experiment) == first,
            )
            report["releases"].append(entry)
            print(
                f"torch {entry['torch']:14s}\n    {median:7.2f} s (median of {args.repeats}; "
                f"{min(walls[i]):.2f}-{max(walls[i]):.2f})  x{entry['ratio_to_first']:.2f}  "
                f"same results: {entry['same_results_as_first']}  {entry['notices']}",
                flush=True,
            )
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    sys.exit(main())
