"""What a command pays around its steps: the libraries' imports with the cyclic garbage
collector on and paused, the figure drawn by a helper process or in the command's own, and the
interpreter's teardown at exit.

What it measures: the wall time of fresh processes that import what ``reproduce table2``
imports before it runs (torch, tensordict and torchrl through the experiment's module), two
ways: the collector on (Python's default), and paused with its objects frozen after (what the
CLI does, ``cli._collector_paused``), each process timed whole from outside; medians of
``--repeats`` rounds, the variants interleaved so that drift hits them alike. Then the same for
a whole ``reproduce table2`` at ``--plays`` plays (its kernel stored by a first, untimed run):
the CLI as it is (``cli.run``), against the CLI with one of its measures undone at a time: its
pause replaced by a context that does nothing; its figure drawn in its own process, matplotlib
loaded with the libraries (``drawing.helper`` replaced by a context that loads it, as the CLI
did before it had the helper); the process ended by ``sys.exit`` after ``cli.main`` (the
interpreter torn down) instead of ``cli.run``'s quick exit. The plays' kernels carry most of
this machine's drift, and none of these measures touches them: beside each whole time we print
the time outside the run (the process's less its report's ``wall_time_s``), where they act.

    python benchmarks/startup_cost.py [--repeats 5] [--plays 7500] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

from threads_beside_busy import timed  # a whole process, timed from outside

IMPORTS = "import torch, tensordict, torchrl; import hysteretic_torchrl.experiments.table2"
VARIANTS = {
    "imports, collector on": IMPORTS,
    "imports, collector paused, frozen after": (
        "import gc; gc.disable(); " + IMPORTS + "; gc.freeze(); gc.enable()"
    ),
}
IMPORTS_ON, IMPORTS_PAUSED = VARIANTS
CLI = "import contextlib, sys; import hysteretic_torchrl.cli as cli; "
# The figure drawn in the command's process, matplotlib loaded in the libraries' pause (the CLI
# before it had the helper).
FIGURE_HERE = """
import contextlib
import hysteretic_torchrl.cli as cli
from hysteretic_torchrl.output import drawing, figures
paused = cli._collector_paused

@contextlib.contextmanager
def loading_pyplot():
    with paused():
        yield
        figures.pyplot()

cli._collector_paused = loading_pyplot
drawing.helper = contextlib.nullcontext
cli.run()
"""
# The CLI, and the CLI with one of its measures undone (the command's flags follow).
COMMANDS = {
    "reproduce table2 (the CLI)": CLI + "cli.run()",
    "reproduce table2, collector on": CLI + "cli._collector_paused = contextlib.nullcontext; "
    "cli.run()",
    "reproduce table2, figure drawn here": FIGURE_HERE,
    "reproduce table2, interpreter torn down": CLI + "sys.exit(cli.main())",
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--plays", type=int, default=7500)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    out = tempfile.mkdtemp(prefix="startup_cost_")
    reproduce = ["reproduce", "table2", "--plays", str(args.plays), "--out", out, "--no-progress"]
    commands = {name: [sys.executable, "-c", code] for name, code in VARIANTS.items()}
    commands.update(
        (name, [sys.executable, "-c", code, *reproduce]) for name, code in COMMANDS.items()
    )
    timed(commands["reproduce table2 (the CLI)"])  # compiles or loads the kernel once
    times: dict[str, list[float]] = {name: [] for name in commands}
    outside: dict[str, list[float]] = {name: [] for name in COMMANDS}
    for _ in range(args.repeats):
        for name, command in commands.items():
            times[name].append(timed(command))
            if name in outside:  # the process's time but the run's (its report's wall time)
                run = json.loads((Path(out) / "table2.json").read_text())["wall_time_s"]
                outside[name].append(times[name][-1] - run)
    results = {name: statistics.median(t) for name, t in times.items()}
    beside = {name: statistics.median(t) for name, t in outside.items()}
    for name, t in results.items():
        print(f"{name:45s} {t:6.2f} s  (all: {', '.join(f'{x:.2f}' for x in times[name])})")
        if name in beside:
            all_outside = ", ".join(f"{x:.2f}" for x in outside[name])
            print(f"{'  outside the run':45s} {beside[name]:6.2f} s  (all: {all_outside})")
    cli, cli_outside = results["reproduce table2 (the CLI)"], beside["reproduce table2 (the CLI)"]
    print(f"imports paused / on: {results[IMPORTS_PAUSED] / results[IMPORTS_ON]:.2f}")
    for name in list(COMMANDS)[1:]:
        print(
            f"the CLI / {name.removeprefix('reproduce table2, ')}: {cli / results[name]:.2f}, "
            f"outside the run {cli_outside - beside[name]:+.2f} s"
        )
    if args.json:
        with open(args.json, "w") as f:
            data = {"plays": args.plays, "seconds": times, "medians": results}
            data.update(outside_the_run=outside, outside_medians=beside)
            json.dump(data, f, indent=1)


if __name__ == "__main__":
    main()
