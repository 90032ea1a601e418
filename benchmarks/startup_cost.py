"""What a command pays before its first step: the libraries' imports, with the cyclic garbage
collector on and paused.

What it measures: the wall time of fresh processes that import what ``reproduce table2``
imports before it runs (torch, tensordict and torchrl through the experiment's module, and
matplotlib's pyplot), three ways: the collector on (Python's default), and paused with its
objects frozen after (what the CLI does, ``cli._collector_paused``), each process timed whole
from outside; medians of ``--repeats`` rounds, the variants interleaved so that drift hits them
alike. Then the same for a whole ``reproduce table2`` at ``--plays`` plays (its kernel stored
by a first, untimed run): the CLI as it is against the CLI with its pause replaced by a
context that does nothing.

    python benchmarks/startup_cost.py [--repeats 5] [--plays 7500] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile

from threads_beside_busy import timed  # a whole process, timed from outside

IMPORTS = (
    "import torch, tensordict, torchrl; import hysteretic_torchrl.experiments.table2; "
    "from hysteretic_torchrl.experiments.common import pyplot; pyplot()"
)
VARIANTS = {
    "imports, collector on": IMPORTS,
    "imports, collector paused, frozen after": (
        "import gc; gc.disable(); " + IMPORTS + "; gc.freeze(); gc.enable()"
    ),
}
# The CLI without its pause: the context manager replaced by one that does nothing.
UNPAUSED = (
    "import contextlib, sys; import hysteretic_torchrl.cli as cli; "
    "cli._collector_paused = contextlib.nullcontext; sys.exit(cli.main(sys.argv[1:]))"
)
PAUSED = "import sys; import hysteretic_torchrl.cli as cli; sys.exit(cli.main(sys.argv[1:]))"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--plays", type=int, default=7500)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    out = tempfile.mkdtemp(prefix="startup_cost_")
    reproduce = ["reproduce", "table2", "--plays", str(args.plays), "--out", out, "--no-progress"]
    commands = {name: [sys.executable, "-c", code] for name, code in VARIANTS.items()}
    commands["reproduce table2, collector on"] = [sys.executable, "-c", UNPAUSED, *reproduce]
    commands["reproduce table2 (the CLI: paused)"] = [sys.executable, "-c", PAUSED, *reproduce]
    timed(commands["reproduce table2 (the CLI: paused)"])  # compiles or loads the kernel once
    times: dict[str, list[float]] = {name: [] for name in commands}
    for _ in range(args.repeats):
        for name, command in commands.items():
            times[name].append(timed(command))
    results = {name: statistics.median(t) for name, t in times.items()}
    for name, t in results.items():
        print(f"{name:45s} {t:6.2f} s  (all: {', '.join(f'{x:.2f}' for x in times[name])})")
    names = list(commands)
    print(f"imports paused / on: {results[names[1]] / results[names[0]]:.2f}")
    print(f"reproduce table2 paused / on: {results[names[3]] / results[names[2]]:.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"plays": args.plays, "seconds": times, "medians": results}, f, indent=1)


if __name__ == "__main__":
    main()
