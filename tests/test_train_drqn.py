"""``train drqn`` (issue 28 item 5): Dec-HDRQN vs Dec-DRQN end to end, at tiny sizes."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from hysteretic_torchrl import cli
from hysteretic_torchrl.experiments import TRAINERS, train_drqn
from hysteretic_torchrl.experiments.train_configs import TrainDRQNConfig

TINY = dict(
    grid=3,
    seeds=2,
    frames=300,
    eval_every=100,
    eval_episodes=4,
    batch_size=2,
    buffer_size=500,
    hidden=8,
    target_update_every=50,
    checkpoint_every=100,
    progress=False,
)


def tiny(out, **changes) -> TrainDRQNConfig:
    return TrainDRQNConfig(out=out, **{**TINY, **changes})


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("train_drqn")
    return train_drqn.main(tiny(out)), out


def test_tiny_run_writes_results_figure_summary_and_logs(report):
    rep, out = report
    data = json.loads((out / "train_drqn.json").read_text())
    assert data == json.loads(json.dumps(rep))
    assert set(data["results"]) == {"hysteretic", "decentralized"}
    assert data["recurrent"] is True and data["env"] == "capture_target"
    assert data["frames_per_s"] > 0
    points = 300 // 100 + 1  # an evaluation at step 0 too
    for res in data["results"].values():
        final = res["final_success"]
        assert set(final) >= {"mean", "ci95"}
        assert 0 <= final["ci95"][0] <= final["mean"] <= final["ci95"][1] <= 1
        assert len(res["final_successes"]) == 2 and len(res["final_steps_per_seed"]) == 2
        assert res["curve_frames"] == [0, 100, 200, 300]
        assert torch.tensor(res["success_curves"]).shape == (2, points)
        steps = torch.tensor(res["steps_curves"])
        assert ((steps >= 1) & (steps <= 40)).all()
        assert len(res["success_curve"]["mean"]) == points
    hysteretic, decentralized = data["results"]["hysteretic"], data["results"]["decentralized"]
    assert hysteretic["hysteresis"]["h_start"] == 0.2 and decentralized["hysteresis"] is None
    assert decentralized["beta"] == decentralized["alpha"] == 1.0
    # beta = h**2 with h on its ramp from 0.2: 0.04 at step 0, rising.
    beta = hysteretic["beta_curve"]
    assert beta[0] == pytest.approx(0.04) and beta == sorted(beta) and beta[-1] < 0.16
    assert decentralized["epsilon_curve"][-1] < 1.0  # updates ran: epsilon decayed
    assert (out / "train_drqn.png").stat().st_size > 1000
    md = (out / "train_drqn.md").read_text()
    assert "| hysteretic |" in md and "| decentralized |" in md
    csv = out / "train_drqn_csv" / "scalars" / "hysteretic" / "seed1" / "success.csv"
    assert len(csv.read_text().splitlines()) == points
    assert not (out / ".train_drqn.ckpt").exists()  # removed once the results are written


ENGINES = ("batched", "torchrl")


def test_auto_engine_is_the_batched_one_on_capture_target_only(report):
    assert report[0]["engine"] == "batched"
    assert train_drqn.engine(TrainDRQNConfig(env="po_pursuit")) == "torchrl"
    with pytest.raises(ValueError, match="engine batched runs capture_target only"):
        TrainDRQNConfig(env="po_pursuit", engine="batched")


@pytest.mark.parametrize("engine", ENGINES)
def test_same_seed_same_result_and_caller_rng_untouched(tmp_path, engine):
    config = tiny(
        tmp_path, seeds=1, frames=200, learners="hysteretic", checkpoint_every=0, engine=engine
    )
    state = torch.random.get_rng_state()
    a, b = train_drqn.run(config), train_drqn.run(config)
    assert torch.equal(torch.random.get_rng_state(), state)
    assert a["results"] == b["results"]
    other = train_drqn.run(dataclasses.replace(config, seed=1))
    assert other["results"] != a["results"]


@pytest.mark.parametrize(
    "env, changes",
    [
        ("capture_target", {"recurrent": False}),
        ("capture_target", {"recurrent": False, "engine": "torchrl"}),
        ("capture_target", {"cell": "gru"}),
        ("capture_target", {"cell": "gru", "engine": "torchrl"}),
        ("po_pursuit", {"grid": 5, "max_steps": 20}),
    ],
)
def test_feed_forward_and_po_pursuit_run(tmp_path, env, changes):
    config = tiny(tmp_path, env=env, seeds=1, frames=200, checkpoint_every=0, **changes)
    rep = train_drqn.run(config)
    assert rep["env"] == env and rep["recurrent"] == changes.get("recurrent", True)
    for res in rep["results"].values():
        assert 0 <= res["final_success"]["mean"] <= 1
        assert 1 <= res["final_steps"]["mean"] <= config.max_steps


@pytest.mark.parametrize(
    "flags",
    [
        ["--env", "chess"],
        ["--learners", "fmq"],
        ["--learners", "hysteretic,nope"],
        ["--learners", "hysteretic(lr=3)"],
        ["--frames", "1234"],
        ["--grid", "1"],
        ["--seeds", "0"],
        ["--logger", "nope"],
        ["--cell", "rnn"],
        ["--engine", "numba"],
        ["--buffer-size", "39"],
        ["--flicker", "1.5"],
        ["--env", "po_pursuit", "--slip", "0.1"],
        ["--target-moves", "north"],
        ["--env", "po_pursuit", "--engine", "batched"],
        ["--checkpoint-every", "7500"],
        ["--eps-decay", "0"],
        ["--gamma", "1"],
        ["--device", "nope"],
        ["--frames", "abc"],
    ],
)
def test_bad_flags_exit_2_with_one_line(tmp_path, capsys, flags):
    try:
        status = cli.main(["train", "drqn", "--out", str(tmp_path), "--no-progress", *flags])
    except SystemExit as stop:  # argparse refuses a value of the wrong type itself
        status = stop.code
    err = capsys.readouterr().err
    assert status == 2
    assert len(err.strip().splitlines()) == 1 and "error" in err


def test_registry_and_cli_flags():
    assert TRAINERS["drqn"].config is TrainDRQNConfig
    assert TRAINERS["drqn"].result_name(TrainDRQNConfig()) == "train_drqn"
    for f in dataclasses.fields(TrainDRQNConfig):
        assert f.metadata.get("help"), f.name
    args = cli.build_parser().parse_args(["train", "drqn", "--no-recurrent", "--grid", "4"])
    assert args.recurrent is False and args.grid == 4


class Interrupted(Exception):
    pass


# torchrl: mid-way through the first run, the second; batched: mid-way through all of them.
@pytest.mark.parametrize(
    "engine, stop_after",
    [("torchrl", 1), pytest.param("torchrl", 3, marks=pytest.mark.slow), ("batched", 1),
     ("batched", 2)],
)  # fmt: skip
def test_resume_gives_the_uninterrupted_result(tmp_path, monkeypatch, engine, stop_after):
    whole = train_drqn.run(tiny(tmp_path / "whole", engine=engine))
    save = train_drqn.save_checkpoint
    calls = []

    def save_then_stop(config, state):
        save(config, state)
        calls.append(state["current"] is None)
        if len(calls) == stop_after:
            raise Interrupted

    monkeypatch.setattr(train_drqn, "save_checkpoint", save_then_stop)
    config = tiny(tmp_path / "cut", engine=engine)
    with pytest.raises(Interrupted):
        train_drqn.main(config)
    monkeypatch.setattr(train_drqn, "save_checkpoint", save)
    resumed = train_drqn.main(config)
    assert resumed["results"] == whole["results"]
    # The logger got the curves of before the cut too.
    csv = tmp_path / "cut" / "train_drqn_csv" / "scalars" / "hysteretic" / "seed0" / "steps.csv"
    assert len(csv.read_text().splitlines()) == 4


def test_checkpoint_of_another_config_is_refused(tmp_path, monkeypatch):
    def stop(config, state):
        train_drqn.atomic_write(
            train_drqn.checkpoint_path(config.out), lambda tmp: torch.save(state, tmp)
        )
        raise Interrupted

    monkeypatch.setattr(train_drqn, "save_checkpoint", stop)
    with pytest.raises(Interrupted):
        train_drqn.run(tiny(tmp_path))
    with pytest.raises(ValueError, match=r"another config \(lr="):
        train_drqn.run(tiny(tmp_path, lr=0.01))
    train_drqn.run(tiny(tmp_path, lr=0.01, resume=False, checkpoint_every=0))  # --no-resume


# The torchrl engine's kill -9 is slow (`make test-slow`); its resume is tested above.
@pytest.mark.parametrize(
    "engine", [pytest.param(e, marks=pytest.mark.slow) if e == "torchrl" else e for e in ENGINES]
)
def test_kill_9_then_rerun_gives_the_same_result(tmp_path, engine):
    flags = [f"--{k.replace('_', '-')}={v}" for k, v in TINY.items() if k != "progress"]
    flags += ["--seeds=1", "--frames=800", "--no-progress", f"--engine={engine}"]
    command = [sys.executable, "-m", "hysteretic_torchrl", "train", "drqn", *flags]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cut = tmp_path / "cut"
    ckpt = cut / ".train_drqn.ckpt"
    proc = subprocess.Popen([*command, f"--out={cut}"], env=env, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while not ckpt.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL and ckpt.exists()  # killed mid-way
    subprocess.run([*command, f"--out={cut}"], env=env, check=True, capture_output=True)
    whole = tmp_path / "whole"
    subprocess.run([*command, f"--out={whole}"], env=env, check=True, capture_output=True)
    a, b = (json.loads((d / "train_drqn.json").read_text()) for d in (cut, whole))
    assert a["results"] == b["results"]


def test_flicker_slip_and_target_moves_reach_both_engines_envs(tmp_path):
    from hysteretic_torchrl.experiments.drqn_batched import BatchedRuns

    config = tiny(tmp_path, flicker=0.0, slip=0.2, target_moves="random")
    assert config.env_options() == {"flicker": 0.0, "slip": 0.2, "target_moves": "random"}
    env = train_drqn.make_env(config, 2, torch.device("cpu"), 0, None).base_env
    runs = BatchedRuns(config, [1.0], [1.0], [False], [0, 1, 2, 3], torch.device("cpu"))
    for base in (env, runs.env, runs.eval_env):
        assert (base.flicker, base.slip, base.target_moves) == (0.0, 0.2, "random")
    assert TrainDRQNConfig().env_options() == {}  # the env's own defaults
