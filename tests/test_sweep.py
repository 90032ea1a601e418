"""Sweeps: grids, point seeds, batches that give each point its own numbers, shards, resume."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from hysteretic_torchrl.experiments import fig2, fig4, fig6, matrix
from hysteretic_torchrl.experiments.configs import Fig2Config, Fig4Config, Fig6Config, MatrixConfig
from hysteretic_torchrl.streams import Streams
from hysteretic_torchrl.sweeps import engines
from hysteretic_torchrl.sweeps.grid import parse_grid, point_seed, points, shards
from hysteretic_torchrl.sweeps.report import flatten
from hysteretic_torchrl.sweeps.sweep import plan

CLI = [sys.executable, "-m", "hysteretic_torchrl"]


# -- grids ---------------------------------------------------------------------------------------
def test_grid_syntax():
    grid = parse_grid(
        Fig4Config,
        [
            "alpha=0.1:0.3:0.1",
            "beta=log:0.001:0.1:3",
            "runs=1,2",
            "learners=hysteretic+centralized,distributed",
        ],
    )
    assert grid["alpha"] == [0.1, 0.2, 0.3]
    assert grid["beta"] == [0.001, 0.01, 0.1]
    assert grid["runs"] == [1, 2] and all(type(v) is int for v in grid["runs"])
    assert grid["learners"] == ["hysteretic,centralized", "distributed"]
    assert parse_grid(Fig6Config, ["collisions=blocked,penalized"])["collisions"] == [
        "blocked",
        "penalized",
    ]


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("gamma2=0.1", "not a field to sweep"),
        ("out=a,b", "not a field to sweep"),
        ("alpha=0.5:0.1:0.1", "is empty"),
        ("alpha=0.1:0.5:0", "is empty"),
        ("alpha=high", "is not a number"),
        ("runs=1.5", "is not an integer"),
        ("alpha=0.1,0.1", "repeats"),
        ("alpha", "expected FIELD=VALUES"),
        ("beta=log:0:1:3", "needs start, stop > 0"),
    ],
)
def test_bad_grids_are_refused(spec, message):
    with pytest.raises(ValueError, match=message):
        parse_grid(Fig4Config, [spec])


def test_a_point_out_of_range_is_refused_before_any_work(tmp_path):
    base = vars(Fig4Config(out=tmp_path))
    with pytest.raises(ValueError, match="grid point alpha=1.5: alpha must be"):
        plan("fig4", base, ["alpha=0.5,1.5"], out=tmp_path / "s")
    assert not (tmp_path / "s" / "points").exists()


def test_cli_refuses_a_bad_grid_in_one_line(tmp_path):
    out = tmp_path / "s"
    done = subprocess.run(
        [*CLI, "sweep", "fig4", "--grid", "betta=0.1", "--out", str(out)],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "betta" in done.stderr
    assert not (out / "points").exists()


def test_point_seeds():
    a = point_seed(0, {"alpha": 0.1}, 0)
    assert a == point_seed(0, {"alpha": 0.1}, 0)  # the same point, the same seed
    assert len({a, point_seed(0, {"alpha": 0.2}, 0), point_seed(0, {"alpha": 0.1}, 1)}) == 3
    assert point_seed(1, {"alpha": 0.1}, 0) != a
    assert point_seed(0, {"seed": 7, "alpha": 0.1}, 0) == 7  # a swept seed is the seed
    ps = points({"alpha": [0.1, 0.2], "beta": [0.01]}, seed=0, replicates=2)
    assert [p.values["alpha"] for p in ps] == [0.1, 0.1, 0.2, 0.2]
    assert len({p.id for p in ps}) == 4


def test_shards_batch_only_what_batches(tmp_path):
    configs = [
        Fig4Config(out=tmp_path, alpha=a, beta=b, initial_q=q, steps=2000)
        for q in (0.0, 1.0)
        for a in (0.1, 0.2)
        for b in (0.01, 0.1)
    ]
    groups = shards(configs, batch_points=64, workers=1)
    assert sorted(map(sorted, groups)) == [[0, 1, 2, 3], [4, 5, 6, 7]]  # initial_q splits
    assert len(shards(configs, batch_points=3, workers=1)) == 4
    assert len(shards(configs, batch_points=64, workers=5)) == 5
    assert len(shards(configs, batch_points=64, workers=1, batched=False)) == 8


# -- a point's numbers do not depend on its batch ----------------------------------------------
def test_streams_draw_what_each_point_draws_alone():
    streams = Streams([5, 9, 11])
    u = streams.rand((4, 6, 2), batch_dim=1)
    alone = torch.rand((4, 2, 2), generator=torch.Generator().manual_seed(9))
    assert torch.equal(u[:, 2:4], alone)
    state = streams.get_state()
    again = streams.rand((3,), batch_dim=0)
    streams.set_state(state)
    assert torch.equal(streams.rand((3,), batch_dim=0), again)
    with pytest.raises(ValueError, match="does not split into 3 points"):
        streams.rand((4,), batch_dim=0)


def _points(config_cls, tmp_path, **fixed):
    if config_cls is not MatrixConfig:
        fixed["resume"] = False  # the batch's checkpoint is not the point's
    rates = [(0.1, 0.01, 3), (0.3, 0.1, 4), (0.2, 0.05, 8)]
    return [
        config_cls(out=tmp_path, alpha=a, beta=b, seed=s, progress=False, **fixed)
        for a, b, s in rates
    ]


@pytest.mark.parametrize(
    ("module", "config_cls", "fixed"),
    [
        (fig4, Fig4Config, {"runs": 2, "steps": 2000}),
        (fig6, Fig6Config, {"runs": 2, "steps": 2000}),
        (fig2, Fig2Config, {"runs": 2, "trials": 2}),
        (
            matrix,
            MatrixConfig,
            {"trials": 20, "plays": 150, "learners": "hysteretic,fmq,lenient,centralized"},
        ),
    ],
)
def test_a_point_gives_its_own_numbers_in_a_batch(module, config_cls, fixed, tmp_path):
    configs = _points(config_cls, tmp_path, **fixed)
    batch = module.run_batch(configs)
    for config, report in zip(configs, batch, strict=True):
        alone = module.run_batch([config])[0]
        assert report["results"] == alone["results"]
    assert batch[0]["results"] != batch[1]["results"]  # the points did differ


def test_a_batch_refuses_points_that_differ_elsewhere(tmp_path):
    configs = [Fig4Config(out=tmp_path, steps=2000), Fig4Config(out=tmp_path, steps=3000)]
    with pytest.raises(ValueError, match="not in steps"):
        fig4.run_batch(configs)


# -- the command: shards, workers, resume, failures ----------------------------------------------
SWEEP = ["sweep", "fig4", "--runs", "2", "--steps", "2000", "--no-progress"]
GRID = ["--grid", "alpha=0.1,0.3", "--grid", "beta=0.01,0.1"]


def _sweep(out: Path, *extra: str) -> dict:
    done = subprocess.run(
        [*CLI, *SWEEP, *GRID, "--out", str(out), *extra], capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    return json.loads((out / "sweep.json").read_text())


@pytest.mark.slow  # three worker processes, each compiling (`make test-slow`)
def test_sweep_points_do_not_depend_on_workers(tmp_path):
    one = _sweep(tmp_path / "one")
    three = _sweep(tmp_path / "three", "--workers", "3")
    assert [p["results"] for p in one["points"]] == [p["results"] for p in three["points"]]


def test_sweep_points_equal_reproduce_and_reruns_skip_what_is_done(tmp_path):
    one = _sweep(tmp_path / "one")
    assert len(one["points"]) == 4 and one["missing"] == 0
    for name in ("sweep.csv", "sweep.md", "sweep.png"):
        assert (tmp_path / "one" / name).stat().st_size > 0
    point = one["points"][3]
    alone = tmp_path / "alone"
    flags = ["--alpha", str(point["point"]["alpha"]), "--beta", str(point["point"]["beta"])]
    subprocess.run(
        [*CLI, "reproduce", *SWEEP[1:], *flags, "--seed", str(point["seed"]), "--out", str(alone)],
        check=True,
        capture_output=True,
    )
    assert json.loads((alone / "fig4.json").read_text())["results"] == point["results"]
    # a rerun skips every finished point; a lost point is run again, alone
    files = sorted((tmp_path / "one" / "points").glob("*.json"))
    stamps = [f.stat().st_mtime_ns for f in files]
    files[0].unlink()
    again = _sweep(tmp_path / "one")
    assert [p["results"] for p in again["points"]] == [p["results"] for p in one["points"]]
    assert [f.stat().st_mtime_ns for f in files[1:]] == stamps[1:]
    assert _sweep(tmp_path / "one")["points"] == again["points"]  # nothing left to run


def test_a_failing_shard_is_retried_once_and_reported(tmp_path):
    base = vars(Fig4Config(out=tmp_path, runs=1, steps=1000, progress=False))
    sweep = plan("fig4", base, ["beta=0.01,0.1"], out=tmp_path)
    from hysteretic_torchrl.sweeps.sweep import shard_specs

    good, bad = shard_specs(sweep, batch_points=1, workers=2)
    bad = {**bad, "experiment": "no_such_experiment"}
    done = []
    failed = engines.run_local([bad, good], 2, tmp_path, lambda shard, _: done.append(shard["id"]))
    assert done == [good["id"]]
    assert [f["shard"] for f in failed] == [bad["id"]]
    log = Path(failed[0]["log"]).read_text()
    assert log.count("no_such_experiment") >= 2  # two attempts


def test_a_shard_killed_by_a_signal_is_retried_once_and_reported(tmp_path, monkeypatch):
    base = vars(Fig4Config(out=tmp_path, runs=1, steps=1000, progress=False))
    sweep = plan("fig4", base, ["beta=0.01,0.1"], out=tmp_path)
    from hysteretic_torchrl.sweeps.sweep import shard_specs

    good, bad = shard_specs(sweep, batch_points=1, workers=2)
    start, starts = engines._start, []

    def start_or_die(shard, out, env):
        starts.append(shard["id"])
        if shard["id"] != bad["id"]:
            return start(shard, out, env)
        log = open(engines._log_path(shard, out), "ab")  # noqa: SIM115
        die = "import os, signal; os.kill(os.getpid(), signal.SIGKILL)"
        return subprocess.Popen([sys.executable, "-c", die], stdout=log), shard, log

    monkeypatch.setattr(engines, "_start", start_or_die)
    done = []
    failed = engines.run_local([bad, good], 1, tmp_path, lambda shard, _: done.append(shard["id"]))
    assert done == [good["id"]] and starts.count(bad["id"]) == 2
    assert failed[0]["shard"] == bad["id"] and "-9" in failed[0]["error"]


def test_tables_of_one_and_two_axes():
    from hysteretic_torchrl.sweeps.report import markdown

    def record(q, a, value):
        final = {"mean": value, "ci95": [value - 1, value + 1]}
        return {
            "point": {"initial_q": q, "alpha": a},
            "replicate": 0,
            "seed": 1,
            "results": {"hysteretic": {"final": final}, "distributed": {"final": final}},
        }

    summary = {
        "experiment": "fig4",
        "replicates": 1,
        "seed": 0,
        "grid": {"initial_q": [0.0, 10.0], "alpha": [0.1, 0.2]},
        "points": [record(q, a, q + a) for q in (0.0, 10.0) for a in (0.1, 0.2)],
    }
    two = markdown(summary, "final.mean", ["initial_q", "alpha"], {"initial_q": 0.0, "alpha": 0.1})
    assert "## hysteretic" in two and "| 10 | 10.1 [9.1, 11.1] | 10.2 [9.2, 11.2] |" in two
    assert "**0.1 [-0.9, 1.1]**" in two  # the default setting
    one = markdown(summary, "final.mean", ["initial_q"], {"initial_q": 0.0})
    header = next(line for line in one.splitlines() if line.startswith("| initial_q"))
    columns = {c.strip() for c in header.strip("|").split("|")[1:]}
    assert columns == {f"{n} alpha={a}" for n in ("hysteretic", "distributed") for a in (0.1, 0.2)}
    assert "| **0** |" in one and "| 10 |" in one


def test_flatten_keeps_numbers_only():
    results = {"g": {"l": {"optimal_fraction": 0.5, "ci95": [0.1, 0.9], "paper": None}}}
    assert flatten(results) == {"g.l.optimal_fraction": 0.5}


@pytest.mark.skipif(not engines.ray_available(), reason="Ray is not installed")
def test_the_ray_engine_gives_the_local_numbers(tmp_path):
    local = _sweep(tmp_path / "local")
    ray = _sweep(tmp_path / "ray", "--engine", "ray", "--workers", "2")
    assert [p["results"] for p in ray["points"]] == [p["results"] for p in local["points"]]
