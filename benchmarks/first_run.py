"""A first run against the second: whole commands on empty caches, warm caches and eager.

What a new user sees: each command run three ways, as whole processes timed from outside,
the three back to back in every round so that the machine's drift hits them alike:

- ``cold``: the library's cache folder (``$XDG_CACHE_HOME``) and Inductor's
  (``$TORCHINDUCTOR_CACHE_DIR``) both new and empty, so every kernel is built;
- ``warm``: the same command again on the caches the cold run filled;
- ``eager``: the command with ``--no-compile`` (where ``--eager`` names it: the long figures'
  eager runs take minutes).

Each round writes into fresh output folders (a finished run in ``--out`` would only be read
back). Medians of ``--rounds`` rounds, the ratios cold / warm and cold / eager, and whether
the three runs' results are the same (their JSON's ``results``).

    python benchmarks/first_run.py [--commands fig4 fig6 table2] [--eager table2] [--rounds 2]
                                   [--extra "FLAGS"] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# The sizes: Fig. 4 at 20 x 1e6, Fig. 6 at 20 x 2e6, Table II and the matrix games at
# the paper's protocol (seed 2718 for the matrix, as its 150 s was measured).
COMMANDS = {
    "fig4": ["reproduce", "fig4", "--runs", "20", "--steps", "1000000"],
    "fig6": ["reproduce", "fig6", "--runs", "20", "--steps", "2000000"],
    "table2": ["reproduce", "table2"],
    "matrix": ["reproduce", "matrix", "--seed", "2718"],
}


def run(command: list[str], out: Path, env: dict[str, str], *flags: str) -> tuple[float, dict]:
    """The whole process's wall time and its results."""
    cli = [sys.executable, "-m", "hysteretic_torchrl", *command, "--out", str(out)]
    start = time.perf_counter()
    subprocess.run([*cli, "--no-progress", *flags], check=True, capture_output=True, env=env)
    seconds = time.perf_counter() - start
    report = json.loads((out / f"{command[1]}.json").read_text())
    return seconds, report["results"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--commands", nargs="+", default=["fig4", "fig6", "table2"])
    parser.add_argument("--eager", nargs="*", default=["table2"])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument(
        "--extra", default="", help="flags added to every command, e.g. '--trials 10 --plays 20'"
    )
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    times: dict[str, dict[str, list[float]]] = {c: {} for c in args.commands}
    same: dict[str, bool] = {}
    with tempfile.TemporaryDirectory(prefix="first_run_") as scratch:
        root = Path(scratch)
        for r in range(args.rounds):
            for name in args.commands:
                command = COMMANDS[name] + args.extra.split()
                caches = {
                    "XDG_CACHE_HOME": tempfile.mkdtemp(dir=root),
                    "TORCHINDUCTOR_CACHE_DIR": tempfile.mkdtemp(dir=root),
                }
                env = {**os.environ, **caches}
                ways = [("cold", ()), ("warm", ())]
                if name in args.eager:
                    ways.append(("eager", ("--no-compile",)))
                results = []
                for way, flags in ways:
                    out = root / f"{name}_{way}_{r}"
                    seconds, result = run(command, out, env, *flags)
                    times[name].setdefault(way, []).append(seconds)
                    results.append(result)
                    print(f"round {r} {name:7s} {way:5s} {seconds:7.1f} s", flush=True)
                same[name] = same.get(name, True) and all(x == results[0] for x in results)
    medians = {n: {w: statistics.median(t) for w, t in ways.items()} for n, ways in times.items()}
    for name, m in medians.items():
        ratios = f"cold / warm {m['cold'] / m['warm']:.2f}"
        if "eager" in m:
            ratios += f", cold / eager {m['cold'] / m['eager']:.2f}"
        shown = ", ".join(f"{w} {s:.1f} s" for w, s in m.items())
        print(f"{name}: {shown}; {ratios}; results the same: {same[name]}")
    if args.json:
        data = {"commands": {n: COMMANDS[n] for n in args.commands}, "seconds": times}
        data.update(medians=medians, same_results=same)
        args.json.write_text(json.dumps(data, indent=1) + "\n")


if __name__ == "__main__":
    main()
