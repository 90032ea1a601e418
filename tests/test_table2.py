import json

import pytest

from hysteretic_torchrl.experiments import common, table2


def short(tmp_path, **kw):
    # 100 trials of the paper's full 7500 plays: seconds, and already far from chance.
    args = dict(trials=100, plays=7500, seed=0, out=tmp_path, progress=False)
    args.update(kw)
    return table2.Table2Config(**args)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("table2")
    return table2.main(short(out)), out


def test_short_run_writes_results_beside_the_papers(report):
    rep, out = report
    data = json.loads((out / "table2.json").read_text())
    assert data == json.loads(json.dumps(rep))
    for game in ("climbing", "penalty"):
        for learner in ("decentralized", "distributed", "fmq", "hysteretic"):
            cell = data["results"][game][learner]
            lo, hi = cell["ci95"]
            assert 0 <= lo <= cell["optimal_fraction"] <= hi <= 1
            assert cell["paper"] == table2.PAPER[game][learner]
    assert {"seed", "trials", "plays", "wall_time_s"} <= data.keys()
    assert (out / "table2.png").stat().st_size > 1000
    assert "| hysteretic |" in (out / "table2.md").read_text()


def test_short_run_shows_the_papers_ordering(report):
    res = report[0]["results"]
    # 100 trials: these margins are many standard errors wide.
    for game in ("climbing", "penalty"):
        assert res[game]["hysteretic"]["optimal_fraction"] >= 0.9
        assert res[game]["fmq"]["optimal_fraction"] >= 0.9
    assert res["climbing"]["decentralized"]["optimal_fraction"] <= 0.4
    assert res["climbing"]["distributed"]["optimal_fraction"] >= 0.85
    assert 0.3 <= res["penalty"]["distributed"]["optimal_fraction"] <= 0.7


def test_same_seed_same_result_different_seed_different(tmp_path):
    a = table2.run(short(tmp_path, trials=50, plays=300))
    b = table2.run(short(tmp_path, trials=50, plays=300))
    c = table2.run(short(tmp_path, trials=50, plays=300, seed=1))
    assert a["results"] == b["results"]
    assert a["results"] != c["results"]


def test_compiled_games_side_by_side_give_the_eager_results(tmp_path, monkeypatch):
    # Compiled, the games step in parts (one a thread) or whole: the eager run's results.
    from hysteretic_torchrl.engine.threads import usable_cpus
    from hysteretic_torchrl.experiments import split

    parts, run = [], split.SplitTeamLoop.run
    monkeypatch.setattr(
        split.SplitTeamLoop, "run", lambda self, *a, **k: parts.append(1) or run(self, *a, **k)
    )
    config = short(tmp_path, trials=3, plays=300)
    eager = table2.run(config)
    whole = table2.run(short(tmp_path, trials=3, plays=300, compile=True, parallel_teams=1))
    assert not parts
    side_by_side = table2.run(short(tmp_path, trials=3, plays=300, compile=True))
    assert bool(parts) == (usable_cpus() > 1)  # two games: two parts where two CPUs are
    assert eager["results"] == whole["results"] == side_by_side["results"]


@pytest.mark.parametrize(
    "bad", [{"trials": -1}, {"trials": 0}, {"plays": 0}, {"parallel_teams": 0}]
)
def test_bad_config_is_refused(tmp_path, bad):
    with pytest.raises(ValueError):
        short(tmp_path, **bad)


def test_results_are_written_atomically(tmp_path):
    path = tmp_path / "r.json"
    common.write_json(path, {"ok": 1})

    def broken(tmp):
        tmp.write_text('{"trunc')
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        common.atomic_write(path, broken)
    assert json.loads(path.read_text()) == {"ok": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]


def test_wilson_interval():
    lo, hi = common.wilson_interval(50, 100)
    assert lo == pytest.approx(0.404, abs=1e-3) and hi == pytest.approx(0.596, abs=1e-3)
    assert common.wilson_interval(100, 100)[1] == pytest.approx(1.0)


@pytest.mark.slow
def test_full_table2_within_noise_of_the_paper(tmp_path):
    """The full protocol (3000 trials x 7500 plays); run with `pytest -m slow`."""
    res = table2.main(table2.Table2Config(out=tmp_path, progress=False))["results"]
    for game in ("climbing", "penalty"):
        assert res[game]["hysteretic"]["optimal_fraction"] >= 0.98
        assert res[game]["fmq"]["optimal_fraction"] >= 0.99
    assert res["climbing"]["decentralized"]["optimal_fraction"] < 0.2
    assert res["climbing"]["distributed"]["optimal_fraction"] > 0.9
    assert abs(res["penalty"]["distributed"]["optimal_fraction"] - 0.5) < 0.04
