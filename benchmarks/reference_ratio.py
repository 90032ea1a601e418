"""The library's commands against the plain compiled references, as whole processes.

Each experiment's ``hysteretic-torchrl reproduce ...`` command and its numba reference
(``benchmarks/numba_reference/<experiment>.py``, the same protocol written as one njit loop)
run back to back with the same sizes, each as a whole process timed from start to exit:
imports, the library's compile (Inductor, its disk cache as the user has it) and numba's JIT
(no cache: every process compiles) included, since users pay them. The two are repeated
``--repeats`` times, interleaved (the order alternates), and we print the medians of the wall
and CPU times and the ratios library / reference, with the machine's load average before and
after. Both run with one thread. The results of the two are printed side by side too: they
agree within noise, not bit for bit (the reference has its own random numbers).

numba is a benchmark-only dependency: ``.venv/bin/pip install numba``.

    python benchmarks/reference_ratio.py fig4 [--runs 20 --steps 1000000] [--repeats 3]
    python benchmarks/reference_ratio.py table2 [--trials 3000 --plays 7500]
    python benchmarks/reference_ratio.py fig6 [--runs 20 --steps 1000000] [--initial-q 0]
    python benchmarks/reference_ratio.py fig2 [--runs 20 --trials 5000]
    python benchmarks/reference_ratio.py fig4 --per-agent-step [--batches 20 60 1000 10000]

``--per-agent-step`` times the reference's step alone instead: ns per agent-step for a short
run of B runs (trials for table2) at each batch size, the JIT warmed and the arrays built
outside the timing, both loop orders: run by run (what the reference's protocol does) and
lockstep (the whole batch one step at a time, the library's order). Batch sizes whose tables
exceed ``--max-gb`` are skipped and said so. ``--json PATH`` writes what is printed.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent
REFERENCES = ROOT / "numba_reference"
EXPERIMENTS = ("fig4", "table2", "fig6", "fig2")
# Every process with one thread (the library's --threads is 1 by default).
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}


def library_command() -> list[str]:
    """``hysteretic-torchrl`` of this interpreter's environment (``-m`` if not installed)."""
    script = Path(sys.executable).parent / "hysteretic-torchrl"
    return [str(script)] if script.exists() else [sys.executable, "-m", "hysteretic_torchrl"]


def size_flags(args) -> list[str]:
    """The sizes both commands get, as flags."""
    if args.experiment == "table2":
        return ["--trials", str(args.trials), "--plays", str(args.plays)]
    if args.experiment == "fig2":
        return ["--runs", str(args.runs), "--trials", str(args.trials)]
    flags = ["--runs", str(args.runs), "--steps", str(args.steps)]
    if args.experiment == "fig6":
        flags += ["--initial-q", str(args.initial_q)]
    return flags


def timed(command: list[str], env: dict) -> tuple[float, float]:
    """Run a whole process; its wall time and CPU time (user + system, it and its children)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    done = subprocess.run(command, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode:
        sys.exit(f"{' '.join(command)} failed ({done.returncode}):\n{done.stderr[-3000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def library_results(experiment: str, out: Path) -> dict:
    """The library's final values (table2: the optimal shares) from its JSON."""
    report = json.loads((out / f"{experiment}.json").read_text())
    if experiment == "table2":
        return {
            game: {name: cell["optimal_fraction"] for name, cell in cells.items()}
            for game, cells in report["results"].items()
        }
    return {name: r["final"]["mean"] for name, r in report["results"].items()}


def reference_results(experiment: str, path: Path) -> dict:
    report = json.loads(path.read_text())
    if experiment == "table2":
        return report["optimal_fraction"]
    return {name: r["mean"] for name, r in report["final"].items()}


def compare(args) -> dict:
    env = {**os.environ, **ONE_THREAD}
    lib_env = dict(env)
    flags = size_flags(args)
    times = {"library": [], "reference": []}
    results = {}
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="reference_ratio_") as tmp:
        for repeat in range(args.repeats):
            out = Path(tmp) / f"library_{repeat}"  # fresh: a checkpoint there would resume
            if args.cold_cache:  # no kernel on disk: Inductor's and the stored blocks'
                lib_env["TORCHINDUCTOR_CACHE_DIR"] = str(Path(tmp) / f"inductor_{repeat}")
                lib_env["XDG_CACHE_HOME"] = str(Path(tmp) / f"cache_{repeat}")
            ref_json = Path(tmp) / f"reference_{repeat}.json"
            library = [*library_command(), "reproduce", args.experiment, *flags]
            library += ["--no-progress", "--out", str(out)]
            reference = [sys.executable, str(REFERENCES / f"{args.experiment}.py"), *flags]
            reference += ["--json", str(ref_json)]
            runs = {"library": (library, lib_env), "reference": (reference, env)}
            order = ("library", "reference") if repeat % 2 == 0 else ("reference", "library")
            for name in order:
                wall, cpu = timed(*runs[name])
                times[name].append({"wall_s": wall, "cpu_s": cpu})
                print(
                    f"repeat {repeat + 1}/{args.repeats} {name:9s} {wall:8.1f} s wall "
                    f"{cpu:8.1f} s cpu",
                    flush=True,
                )
            results[repeat] = {
                "library": library_results(args.experiment, out),
                "reference": reference_results(args.experiment, ref_json),
            }
    load_after = os.getloadavg()
    medians = {
        name: {key: statistics.median(t[key] for t in samples) for key in ("wall_s", "cpu_s")}
        for name, samples in times.items()
    }
    ratio = {key: medians["library"][key] / medians["reference"][key] for key in medians["library"]}
    report = {
        "experiment": args.experiment,
        "sizes": flags,
        "repeats": args.repeats,
        "cold_cache": args.cold_cache,
        "times": times,
        "median": medians,
        "ratio_library_over_reference": ratio,
        "results": results,
        "load_average_before": load_before,
        "load_average_after": load_after,
        "cpus": os.cpu_count(),
    }
    print(f"\n{args.experiment} {' '.join(flags)}, medians of {args.repeats}:")
    for name, m in medians.items():
        print(f"  {name:9s} {m['wall_s']:8.1f} s wall {m['cpu_s']:8.1f} s cpu")
    print(f"  ratio library / reference: {ratio['wall_s']:.2f}x wall, {ratio['cpu_s']:.2f}x cpu")
    print(
        f"  load average before {load_before[0]:.2f}, after {load_after[0]:.2f} "
        f"({os.cpu_count()} cpus)"
    )
    print_results(args.experiment, results)
    return report


def print_results(experiment: str, results: dict) -> None:
    """The two programs' results side by side (the first repeat's)."""
    first = results[0]
    if experiment == "table2":
        print("  optimal share (library / reference):")
        for game, cells in first["library"].items():
            pairs = ", ".join(
                f"{name} {100 * share:.1f} / {100 * first['reference'][game][name]:.1f}"
                for name, share in cells.items()
            )
            print(f"    {game}: {pairs}")
        return
    print("  final value (library / reference):")
    for name, value in first["library"].items():
        print(f"    {name:14s} {value:8.2f} / {first['reference'][name]:8.2f}")


def per_agent_step(args) -> dict:
    """ns per agent-step of the reference's step at each batch size, both loop orders."""
    sys.path.insert(0, str(REFERENCES))
    os.environ.update(ONE_THREAD)
    module = __import__(args.experiment)
    agents = {"fig4": 2, "table2": 2, "fig6": 4, "fig2": 2}[args.experiment]
    rows = []
    load_before = os.getloadavg()
    for batch in args.batches:
        size = module.table_bytes(batch)
        if size > args.max_gb * 2**30:
            print(
                f"B = {batch:6d}: skipped, its tables take {size / 2**30:.1f} GiB "
                f"(--max-gb {args.max_gb})"
            )
            rows.append({"batch": batch, "skipped": f"tables {size / 2**30:.1f} GiB"})
            continue
        steps = max(args.min_steps, round(args.agent_steps / (batch * agents)))
        row = {"batch": batch, "steps": steps, "table_gib": size / 2**30}
        for order, lockstep in (("run_by_run", False), ("lockstep", True)):
            row[f"{order}_ns"] = module.per_agent_step(batch, steps, lockstep, args.repeats)
        rows.append(row)
        print(
            f"B = {batch:6d} ({steps} steps): {row['run_by_run_ns']:7.1f} ns per agent-step "
            f"run by run, {row['lockstep_ns']:7.1f} ns lockstep",
            flush=True,
        )
    load_after = os.getloadavg()
    print(
        f"load average before {load_before[0]:.2f}, after {load_after[0]:.2f} "
        f"({os.cpu_count()} cpus)"
    )
    return {
        "experiment": args.experiment,
        "mode": "per_agent_step",
        "what": {
            "fig4": "hysteretic batch (independent learners), pursuit",
            "table2": "FMQ trials, Climbing game",
            "fig6": "hysteretic batch, PO pursuit",
            "fig2": "hysteretic batch, ball balancing",
        }[args.experiment],
        "repeats": args.repeats,
        "rows": rows,
        "load_average_before": load_before,
        "load_average_after": load_after,
    }


def parse(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("experiment", choices=EXPERIMENTS)
    parser.add_argument("--runs", type=int, default=20, help="fig4, fig6, fig2: runs per learner")
    parser.add_argument("--steps", type=int, default=1_000_000, help="fig4, fig6: steps per run")
    parser.add_argument(
        "--trials", type=int, help="table2: trials per cell (3000); fig2: trials per run (5000)"
    )
    parser.add_argument("--plays", type=int, default=7500, help="table2: plays per trial")
    parser.add_argument("--initial-q", type=float, default=0.0, help="fig6: initial Q-values")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved repeats")
    parser.add_argument(
        "--cold-cache",
        action="store_true",
        help="give every library process empty caches (Inductor's, the stored blocks': it "
        "compiles its step again)",
    )
    parser.add_argument(
        "--per-agent-step",
        action="store_true",
        help="time the reference's step alone at each --batches size",
    )
    parser.add_argument("--batches", type=int, nargs="+", default=[20, 60, 1000, 10000])
    parser.add_argument(
        "--agent-steps", type=float, default=4e6, help="--per-agent-step: agent-steps per timing"
    )
    parser.add_argument(
        "--min-steps",
        type=int,
        default=20,
        help="--per-agent-step: at least this many steps per run",
    )
    parser.add_argument(
        "--max-gb",
        type=float,
        default=4.0,
        help="--per-agent-step: skip batches whose tables exceed this (GiB)",
    )
    parser.add_argument("--json", help="write the report to this JSON file")
    args = parser.parse_args(argv)
    if args.trials is None:
        args.trials = 3000 if args.experiment == "table2" else 5000
    return args


def main(argv=None) -> None:
    args = parse(argv)
    report = per_agent_step(args) if args.per_agent_step else compare(args)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
