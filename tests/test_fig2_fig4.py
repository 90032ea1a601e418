"""Short real runs of the stochastic-game experiments (the full ones: `pytest -m slow`)."""

import json

import pytest
import torch

from hysteretic_torchrl.envs import TensorStep
from hysteretic_torchrl.experiments import fig2, fig4

LEARNERS = {"centralized", "decentralized", "distributed", "hysteretic"}


def check_report(report, out, name, n_points):
    data = json.loads((out / f"{name}.json").read_text())
    assert data == json.loads(json.dumps(report))
    assert set(data["results"]) == LEARNERS
    for learner, r in data["results"].items():
        curve = r["curve"]
        assert len(curve["mean"]) == len(curve["low"]) == len(curve["high"]) == n_points
        assert all(
            lo <= m <= hi
            for lo, m, hi in zip(curve["low"], curve["mean"], curve["high"], strict=True)
        )
        assert r["final"]["ci95"][0] <= r["final"]["mean"] <= r["final"]["ci95"][1]
        assert r["paper_final"] == (fig2 if name == "fig2" else fig4).PAPER[learner]
    assert (out / f"{name}.png").stat().st_size > 1000
    csvs = list((out / f"{name}_curves").rglob("*.csv"))
    assert any("hysteretic_mean" in p.name for p in csvs)
    return data


def test_fig2_short_run(tmp_path):
    config = fig2.Fig2Config(
        runs=3, trials=6, points=3, out=tmp_path, progress=False, compile=False
    )
    data = check_report(fig2.main(config), tmp_path, "fig2", 3)
    # Each step pays at most 1 per agent and a trial lasts at most 667 steps.
    for r in data["results"].values():
        assert all(0 < m <= 667 for m in r["curve"]["mean"])


def test_trial_returns_are_the_sums_of_each_trial():
    shape, trials = (2, 3), 4
    g = torch.Generator().manual_seed(0)
    returns = torch.zeros(*shape, trials)
    played = torch.zeros(shape, dtype=torch.long)
    record = fig2._TrialReturns(returns, played, torch.zeros(shape, dtype=torch.float64), 20)
    expected = [[[] for _ in range(shape[1])] for _ in range(shape[0])]
    running = torch.zeros(shape, dtype=torch.float64)
    for block in (7, 13, 1, 20, 9):  # trials end inside blocks, across them, or not at all
        for t in range(block):
            reward = torch.rand(6, 2, generator=g)
            done = torch.rand(6, generator=g) < 0.15
            kept = record.keep(TensorStep((), None, None, reward, done, done, {}))
            for buffer, value in zip(record.kept, kept, strict=True):
                buffer[t] = value  # what the fused loop writes
            running += reward[:, 0].view(shape)
            for i, j in done.view(shape).nonzero().tolist():
                expected[i][j].append(float(running[i, j]))
                running[i, j] = 0.0
        record.flush(block)
    for i in range(shape[0]):
        for j in range(shape[1]):
            sums = expected[i][j]
            assert played[i, j] == len(sums)
            kept = sums[:trials]
            assert returns[i, j, : len(kept)].tolist() == pytest.approx(kept, rel=1e-6)
            assert (returns[i, j, len(kept) :] == 0).all()
    assert played.sum() > 2 * trials  # some runs played past the last trial kept


def test_trial_sums_in_c_are_the_torch_ops_bit_for_bit():
    # The one-pass C loop adds and subtracts the same float64 numbers in the same order as
    # the cumulative sums of the torch ops: the same returns, counts and carries, bit for bit.
    if fig2._trial_sums_library() is None:
        pytest.skip("no C compiler here: flush runs the torch ops")
    shape, trials = (3, 5), 6
    g = torch.Generator().manual_seed(1)
    records = [
        fig2._TrialReturns(
            torch.zeros(*shape, trials),
            torch.zeros(shape, dtype=torch.long),
            torch.zeros(shape, dtype=torch.float64),
            50,
        )
        for _ in range(2)
    ]
    for block in (50, 3, 17, 50, 1, 50):
        # magnitudes far apart, so that the float64 sums round
        reward = torch.rand(block, 15, generator=g) * 1e3 + torch.rand(block, 15, generator=g)
        done = torch.rand(block, 15, generator=g) < 0.1
        for record in records:
            record.kept[0][:block], record.kept[1][:block] = reward, done
        records[0].flush(block)
        records[1]._flush_torch(records[1].kept[0][:block], records[1].kept[1][:block])
    c, ops = records
    assert int(c.played.sum()) > trials * 15  # past the last trial kept, in some runs
    for x, y in ((c.returns, ops.returns), (c.played, ops.played), (c.carry, ops.carry)):
        assert torch.equal(x, y)


def test_fig4_short_run(tmp_path):
    config = fig4.Fig4Config(
        runs=2, steps=3000, points=3, out=tmp_path, progress=False, compile=False
    )
    data = check_report(fig4.main(config), tmp_path, "fig4", 3)
    assert data["x_steps"] == [1000, 2000, 3000]
    for r in data["results"].values():
        assert all(0 <= m <= 1000 for m in r["curve"]["mean"])


@pytest.mark.parametrize("stay", [0.2, 1.0])
def test_fig4_prey_stay_probability_reaches_both_teams(stay):
    config = fig4.Fig4Config(runs=2, prey_stay_probability=stay, progress=False)
    teams = fig4.make_teams(config, torch.device("cpu"))
    assert [t.learners for t in teams] == [
        ["decentralized", "distributed", "hysteretic"],
        ["centralized"],
    ]
    assert [t.env.prey_stay_probability for t in teams] == pytest.approx([stay, stay])


def test_same_seed_same_curves(tmp_path):
    config = fig4.Fig4Config(
        runs=2, steps=2000, points=2, out=tmp_path, progress=False, compile=False
    )
    a, b = fig4.run(config), fig4.run(config)
    assert a["results"] == b["results"]


@pytest.mark.parametrize(
    "bad", [{"runs": 0}, {"steps": 10}, {"points": 0}, {"prey_stay_probability": 1.5}]
)
def test_fig4_bad_config(bad):
    with pytest.raises(ValueError):
        fig4.Fig4Config(**bad)


@pytest.mark.parametrize("bad", [{"runs": -1}, {"trials": 0}])
def test_fig2_bad_config(bad):
    with pytest.raises(ValueError):
        fig2.Fig2Config(**bad)


@pytest.mark.slow
@pytest.mark.xfail(
    reason="measured gap: our optimistic learners trail in Fig. 4 (docs/reproductions.md)"
)
def test_full_fig4_ordering(tmp_path):
    res = fig4.main(fig4.Fig4Config(out=tmp_path, progress=False))["results"]
    final = {k: v["final"]["mean"] for k, v in res.items()}
    assert final["hysteretic"] > final["distributed"] > final["decentralized"]


@pytest.mark.slow
def test_full_fig2_ordering(tmp_path):
    res = fig2.main(fig2.Fig2Config(out=tmp_path, progress=False))["results"]
    final = {k: v["final"]["mean"] for k, v in res.items()}
    assert final["hysteretic"] > final["distributed"]


@pytest.mark.parametrize("initial_q", [0.0, 2.5])
def test_fig4_initial_q_fills_both_teams(initial_q):
    config = fig4.Fig4Config(runs=2, initial_q=initial_q, progress=False)
    for team in fig4.make_teams(config, torch.device("cpu")):
        assert bool((team.q_table.table == initial_q).all())


@pytest.mark.parametrize("experiment", ["fig2", "fig4"])
def test_the_new_learners_run_in_the_figures(tmp_path, experiment):
    # Traces and the lenient learners (with their own exploration) on the fast path.
    learners = "hysteretic,hysteretic_lambda,lmrl2,lenient"
    if experiment == "fig2":
        config = fig2.Fig2Config(
            runs=2, trials=3, points=3, learners=learners, out=tmp_path, progress=False
        )
        report = fig2.main(config)
    else:
        config = fig4.Fig4Config(
            runs=2, steps=2000, points=2, learners=learners, out=tmp_path, progress=False
        )
        report = fig4.main(config)
    assert list(report["results"]) == learners.split(",")
    for r in report["results"].values():
        assert r["paper_final"] is None or r["paper_final"] > 0
        lo, hi = r["final"]["ci95"]
        assert lo <= r["final"]["mean"] <= hi
