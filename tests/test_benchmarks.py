"""Every benchmark script still runs against the library, at a tiny size.

Benchmarks are read months after they are written; one that no longer runs is found here
rather than by its next reader (two had broken unnoticed). What they measure is never
checked: timings belong in ``benchmarks/``, not in tests.
"""

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"

# Each script with the smallest arguments that still run every path of it.
SMOKE = {
    "balance_cost.py": [
        "--experiments", "fig2", "--splits", "none", "0:3", "--rounds", "1",
        "--runs", "2", "--trials", "3", "--skip", "0",
    ],
    "compiled_paths.py": [
        "--teams", "table2", "--rounds", "1", "--paths", "torch.compile", "--runs", "2",
    ],
    "compile_threshold.py": ["--steps", "20", "--repeats", "1", "--experiments", "table2"],
    "device_throughput.py": [
        "--device", "cpu", "--trials", "30", "--plays", "100", "--runs", "2", "--steps", "2000",
    ],
    "dqn_loop.py": ["--batches", "2", "--repeats", "1", "--no-climbing"],
    "drqn_speed.py": [
        "--frames", "300", "--batch-size", "2", "--repeats", "1", "--runs", "2",
        "--json", "{tmp}/d.json",
    ],
    "first_run.py": [
        "--commands", "table2", "--rounds", "1", "--extra", "--trials 10 --plays 20",
    ],
    "fused_block_cost.py": ["--teams", "table2", "--rounds", "1", "--variants", "unroll 1"],
    "reference_ratio.py": [
        "table2", "--plays", "20", "--trials", "30", "--repeats", "1", "--json", "{tmp}/r.json",
    ],
    "startup_cost.py": ["--repeats", "1", "--plays", "20"],
    "stochastic_games_throughput.py": [
        "--envs", "pursuit", "--batches", "2", "--compile-batches", "--steps", "5",
        "--repeats", "1",
    ],
    "table2_throughput.py": ["--trials", "20", "--plays", "20", "--repeats", "1"],
    "torch_releases.py": [
        "--python", "{python}", "--repeats", "1", "--",
        "reproduce", "table2", "--trials", "10", "--plays", "20",
    ],
    "threads_beside_busy.py": ["--plays", "20", "--trials", "30", "--repeats", "1"],
    "window_tally_cost.py": ["--runs", "2", "--rounds", "1", "--window", "20"],
}  # fmt: skip


def test_every_benchmark_has_a_smoke_run():
    scripts = {path.name for path in BENCHMARKS.glob("*.py")}
    assert scripts == set(SMOKE), "add the new benchmark (or drop the old one) in SMOKE"


# Slow (`make test-slow`): each script is a process of its own, most of them compiling.
@pytest.mark.slow
@pytest.mark.parametrize("script", sorted(SMOKE))
def test_benchmark_runs(script, tmp_path):
    if script == "reference_ratio.py" and importlib.util.find_spec("numba") is None:
        pytest.skip("the numba references need numba (a benchmark-only dependency)")
    args = [arg.format(tmp=tmp_path, python=sys.executable) for arg in SMOKE[script]]
    done = subprocess.run(
        [sys.executable, str(BENCHMARKS / script), *args],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=900,
    )
    assert done.returncode == 0, done.stderr[-3000:]
