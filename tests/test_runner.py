"""The one runner of the long experiments: resuming after an interruption (an exception, or a
real `kill -9`) ends bit for bit where an uninterrupted run ends; checkpoints of another config,
version or experiment, corrupt or truncated ones, are refused with one line."""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
import torch

from hysteretic_torchrl.engine.runner import CHECKPOINT_VERSION, CheckpointError
from hysteretic_torchrl.experiments import fig2, fig4, fig6
from hysteretic_torchrl.experiments.batching import batch_identity


def _fig2(out, **kwargs):
    defaults = dict(runs=2, trials=12, points=3, checkpoint_every=500)
    return fig2, fig2.Fig2Config(
        **{**defaults, **kwargs, "out": out, "progress": False, "compile": False}
    )


def _fig4(out, **kwargs):
    defaults = dict(runs=2, steps=5000, points=5, checkpoint_every=2000)
    return fig4, fig4.Fig4Config(
        **{**defaults, **kwargs, "out": out, "progress": False, "compile": False}
    )


def _fig6(out, **kwargs):
    defaults = dict(runs=2, steps=5000, points=5, checkpoint_every=2000)
    return fig6, fig6.Fig6Config(
        **{**defaults, **kwargs, "out": out, "progress": False, "compile": False}
    )


EXPERIMENTS = {"fig2": _fig2, "fig4": _fig4, "fig6": _fig6}
# The block after which each interrupted run stops: one block past a checkpoint, so that work
# is lost and redone.
CUT = {"fig2": 2, "fig4": 3, "fig6": 3}


def _result(report):
    """What must not depend on interruptions: everything but timings and bookkeeping."""
    drop = {
        "wall_time_s",
        "steps_per_s",
        "resumed_at_step",
        "resumed_at_batch_step",
        "peak_memory_mb",
        "config",
        "environment",
    }
    return {k: v for k, v in report.items() if k not in drop}


def _checkpoint(out, name):
    return out / f"{name}_checkpoint.pt"


class _Interrupt(Exception):
    pass


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_an_interrupted_run_resumes_to_the_uninterrupted_result(tmp_path, name):
    module, config = EXPERIMENTS[name](tmp_path / "whole")
    whole = module.main(config)

    def interrupt(blocks):
        if blocks == CUT[name]:
            raise _Interrupt

    module, config = EXPERIMENTS[name](tmp_path / "cut")
    with pytest.raises(_Interrupt):
        module.main(config, interrupt)
    assert not (tmp_path / "cut" / f"{name}.json").exists()
    resumed = module.main(config)
    assert _result(resumed) == _result(whole)
    assert (resumed.get("resumed_at_step") or resumed.get("resumed_at_batch_step")) > 0
    final = torch.load(_checkpoint(tmp_path / "cut", name), weights_only=True)
    expected = torch.load(_checkpoint(tmp_path / "whole", name), weights_only=True)
    assert final["blocks"] == expected["blocks"]
    for a, b in zip(final["teams"], expected["teams"], strict=True):
        for key in ("explore_generator", "env_generator", "observation"):
            assert torch.equal(a[key], b[key]), key
        for tensor in a["tensors"]:
            assert torch.equal(a["tensors"][tensor], b["tensors"][tensor]), tensor
    for key in final["results"]:
        assert torch.equal(final["results"][key], expected["results"][key]), key


def test_a_run_killed_with_sigkill_resumes_to_the_uninterrupted_result(tmp_path):
    flags = [
        "--runs",
        "2",
        "--steps",
        "12000",
        "--points",
        "4",
        "--checkpoint-every",
        "2000",
        "--no-compile",
        "--no-progress",
    ]
    command = [sys.executable, "-m", "hysteretic_torchrl", "reproduce", "fig4", *flags]
    cut = tmp_path / "cut"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen([*command, "--out", str(cut)], env=env)
    deadline = time.monotonic() + 120
    while not _checkpoint(cut, "fig4").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert _checkpoint(cut, "fig4").exists() and not (cut / "fig4.json").exists()
    resumed = subprocess.run([*command, "--out", str(cut)], env=env, capture_output=True)
    assert resumed.returncode == 0, resumed.stderr
    b = fig4.main(_fig4(tmp_path / "whole", steps=12000, points=4)[1])
    a = json.loads((cut / "fig4.json").read_text())
    assert 0 < a["resumed_at_step"] < 12000
    assert _result(a) == _result(b)


def test_a_longer_rerun_extends_a_finished_run_and_a_shorter_one_reads_it(tmp_path):
    whole = fig6.main(_fig6(tmp_path / "whole", steps=4000, checkpoint_every=1000)[1])
    out = tmp_path / "extended"
    fig6.main(_fig6(out, steps=2000, checkpoint_every=1000)[1])
    extended = fig6.main(_fig6(out, steps=4000, checkpoint_every=1000)[1])
    assert extended["resumed_at_step"] == 2000
    assert _result(extended) == _result(whole)
    # Asking for fewer steps than the checkpoint holds: the first windows, nothing run.
    short = fig6.main(_fig6(tmp_path / "whole", steps=2000, points=2)[1])
    direct = fig6.main(_fig6(tmp_path / "direct", steps=2000, points=2, checkpoint_every=0)[1])
    assert short["resumed_at_step"] == 2000
    assert _result(short) == _result(direct)
    assert not _checkpoint(tmp_path / "direct", "fig6").exists()


def test_a_checkpoint_of_another_config_is_refused_unless_told(tmp_path):
    fig4.main(_fig4(tmp_path, steps=2000)[1])
    with pytest.raises(CheckpointError, match="another config.*beta=0.01 there, 0.05 now"):
        fig4.run(_fig4(tmp_path, steps=4000, beta=0.05)[1])
    with pytest.raises(CheckpointError, match="learners="):
        fig4.run(_fig4(tmp_path, steps=4000, learners="hysteretic")[1])
    report = fig4.run(_fig4(tmp_path, steps=4000, beta=0.05, resume=False)[1])
    assert report["resumed_at_step"] == 0


@pytest.mark.parametrize("damage", ["truncated", "garbage", "old_version", "other_experiment"])
def test_a_bad_checkpoint_is_refused_with_one_line_naming_it(tmp_path, damage):
    fig4.main(_fig4(tmp_path, steps=2000)[1])
    path = _checkpoint(tmp_path, "fig4")
    before = (tmp_path / "fig4.json").read_bytes()
    if damage == "truncated":
        path.write_bytes(path.read_bytes()[:1000])
    elif damage == "garbage":
        path.write_bytes(b"not a checkpoint")
    else:
        state = torch.load(path, weights_only=True)
        if damage == "old_version":
            state["version"] = CHECKPOINT_VERSION - 1
        else:
            state["experiment"] = "fig6"
        torch.save(state, path)
    with pytest.raises(CheckpointError) as error:
        fig4.main(_fig4(tmp_path, steps=4000)[1])
    message = str(error.value)
    assert "\n" not in message and str(path) in message and "--no-resume" in message
    assert (tmp_path / "fig4.json").read_bytes() == before  # the earlier results stay
    assert path.exists()


def test_a_bad_checkpoint_exits_2_from_the_command_line(tmp_path, capsys):
    from hysteretic_torchrl.cli import main

    path = _checkpoint(tmp_path, "fig4")
    path.write_bytes(b"not a checkpoint")
    status = main(
        [
            "reproduce",
            "fig4",
            "--runs",
            "1",
            "--steps",
            "1000",
            "--no-compile",
            "--no-progress",
            "--out",
            str(tmp_path),
        ]
    )
    err = capsys.readouterr().err
    assert status == 2 and len(err.strip().splitlines()) == 1 and "--no-resume" in err


@pytest.mark.parametrize("name", ["fig2", "fig4"])
def test_an_interrupted_batch_of_points_resumes_to_the_uninterrupted_result(tmp_path, name):
    def batch(out):
        points = [EXPERIMENTS[name](out, seed=s, beta=b)[1] for s, b in ((1, 0.01), (5, 0.2))]
        return EXPERIMENTS[name](out)[0], points

    module, configs = batch(tmp_path / "whole")
    whole = module.run_batch(configs)

    def interrupt(blocks):
        if blocks == CUT[name]:
            raise _Interrupt

    module, configs = batch(tmp_path / "cut")
    with pytest.raises(_Interrupt):
        module.run_batch(configs, interrupt)
    resumed = module.run_batch(configs)
    assert [_result(r) for r in resumed] == [_result(r) for r in whole]
    assert (resumed[0].get("resumed_at_step") or resumed[0].get("resumed_at_batch_step")) > 0
    # A single point, or another batch, does not resume from the batch's checkpoint.
    with pytest.raises(CheckpointError, match="another batch of points"):
        module.run_batch(configs[:1])
    with pytest.raises(CheckpointError, match="another batch of points"):
        module.run_batch(configs[::-1])


@pytest.fixture
def in_threads(monkeypatch):
    """Eager loops stepped in threads as compiled native ones are (slower, the same bits)."""
    from hysteretic_torchrl.engine.fused import FusedTeamLoop

    monkeypatch.setattr(FusedTeamLoop, "native", property(lambda self: True))


@pytest.mark.parametrize("name", ["fig2", "fig4"])
def test_teams_side_by_side_give_the_results_of_one_after_the_other(tmp_path, name, in_threads):
    module, one = EXPERIMENTS[name](tmp_path / "one", parallel_teams=1)
    _, two = EXPERIMENTS[name](tmp_path / "two", parallel_teams=2)
    assert _result(module.main(one)) == _result(module.main(two))


def test_a_team_that_fails_in_its_thread_fails_the_run(tmp_path, in_threads):
    from hysteretic_torchrl.engine.runner import Runner

    _, config = _fig4(tmp_path)
    teams = fig4.make_teams(config, torch.device("cpu"))
    runner = Runner(
        "fig4", batch_identity([config]), teams, {}, block_steps=10, out=tmp_path, parallel=2
    )
    done = []

    def step(i):
        if i == 1:
            raise _Interrupt
        done.append(i)

    with pytest.raises(_Interrupt):
        runner.run(lambda b: runner.each_team(step), lambda b: b >= 1, progress=lambda b: b, total=1,
                   desc="x", show=False)  # fmt: skip
    assert done == [0] and runner._pool is None  # the other team ran; the threads stopped


def test_eager_teams_step_one_after_the_other(tmp_path):
    from hysteretic_torchrl.engine.runner import Runner

    _, config = _fig4(tmp_path)
    teams = fig4.make_teams(config, torch.device("cpu"))
    runner = Runner(
        "fig4", batch_identity([config]), teams, {}, block_steps=10, out=tmp_path, parallel=2
    )
    threads = set()
    runner.each_team(lambda i: threads.add(threading.current_thread()))
    assert threads == {threading.main_thread()} and runner._pool is None


@pytest.mark.parametrize(
    ("threads", "side_by_side", "ahead"), [(1, 1, False), (2, 2, False), (3, 2, True)]
)
def test_the_threads_of_a_run_go_to_its_teams_then_to_draws_made_ahead(
    tmp_path, threads, side_by_side, ahead
):
    # fig4's two teams: one thread steps them in turn, two side by side; a third thread makes
    # their draws a chunk ahead (with fig6's one team, two threads already do).
    from hysteretic_torchrl.engine.runner import Runner

    _, config = _fig4(tmp_path)
    teams = fig4.make_teams(config, torch.device("cpu"))
    runner = Runner(
        "fig4", batch_identity([config]), teams, {}, block_steps=10, out=tmp_path, parallel=threads
    )
    assert runner.parallel == side_by_side
    assert [loop.prefetch for loop in runner.loops] == [ahead, ahead]


@pytest.mark.slow  # three threads, more than a 2-core machine's default (`make test-slow`)
def test_a_compiled_teams_rows_in_parts_give_the_results_of_the_whole_team(tmp_path):
    # fig2 compiled with three threads: one per team, and the one left over steps the
    # independent learners' rows in two parts side by side (their kept rewards and trial ends
    # sliced by env), the centralized team beside them.
    from hysteretic_torchrl.engine.runner import Runner
    from hysteretic_torchrl.engine.split import SplitTeamLoop

    config = fig2.Fig2Config(runs=2, trials=12, points=3, out=tmp_path, compile=True)
    teams = fig2.stochastic_game_teams(fig2.BallBalancingEnv, config, torch.device("cpu"))
    whole = ["FusedTeamLoop"] * 2
    for threads, kinds in ((1, whole), (2, whole), (3, ["SplitTeamLoop", "FusedTeamLoop"])):
        runner = Runner("fig2", batch_identity([config]), teams, {}, block_steps=10, out=tmp_path, parallel=threads,
                        compile=True)  # fmt: skip
        assert [type(loop).__name__ for loop in runner.loops] == kinds
    assert [len(loop.loops) for loop in runner.loops if isinstance(loop, SplitTeamLoop)] == [2]
    reports = []
    for threads in (1, 3):
        kwargs = dict(runs=2, trials=12, points=3, progress=False, compile=True)
        point = fig2.Fig2Config(**kwargs, out=tmp_path / str(threads), parallel_teams=threads)
        reports.append(_result(fig2.main(point)))
    assert reports[0] == reports[1]


def test_the_heavier_of_two_teams_steps_in_two_parts_of_its_envs(tmp_path, monkeypatch):
    # fig2 compiled on two threads: once its blocks are timed, the runner splits the heavier
    # team's envs in two (here forced: the independent learners' 6 envs as 3 + 3), the second
    # part after the other team on its thread, and keeps the split for the next run of the
    # same blocks; the results stay those of one thread.
    from hysteretic_torchrl.engine.runner import Runner
    from hysteretic_torchrl.engine.split import SplitTeamLoop
    from hysteretic_torchrl.experiments import balance

    monkeypatch.setattr(balance, "SKIP", 0)
    monkeypatch.setattr(balance, "BLOCKS", 2)
    timed = []
    monkeypatch.setattr(
        balance.Balance, "choice", lambda self, n_envs: timed.append(self.times) or (0, 3)
    )
    splits = []
    rebalance = Runner._rebalance

    def spy(self, seconds):
        rebalance(self, seconds)
        if isinstance(self.loops[0], SplitTeamLoop):
            splits.append(self.loops[0])

    monkeypatch.setattr(Runner, "_rebalance", spy)
    switch = Runner._switch
    switched = []

    def spy_switch(self):  # a split chosen by timing: its parts built while the teams step
        switch(self)
        switched.append(self.blocks)
        if isinstance(self.loops[0], SplitTeamLoop):
            splits.append(self.loops[0])

    monkeypatch.setattr(Runner, "_switch", spy_switch)
    reports = []
    for run, threads in enumerate((1, 2, 2)):
        kwargs = dict(runs=2, trials=30, points=3, progress=False, compile=True)
        config = fig2.Fig2Config(**kwargs, out=tmp_path / str(run), parallel_teams=threads)
        reports.append(_result(fig2.main(config)))
    assert reports[0] == reports[1] == reports[2]
    assert len(timed) == 1  # the second run on two threads found the split kept
    assert all(len(t) == 2 and min(t) > 0 for t in timed[0])
    for loop in splits:
        assert loop.by_envs and loop.bounds == [(0, 3), (3, 6)] and loop.native
    assert len(splits) == 2
    assert len(switched) == 1  # the first run on two threads built its parts in the background
