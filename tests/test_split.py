"""A team stepped in parts, side by side, gives the whole team's loop's results bit for bit."""

from concurrent.futures import ThreadPoolExecutor
from functools import partial

import pytest
import torch

from hysteretic_torchrl.engine.fused import FusedTeamLoop
from hysteretic_torchrl.engine.split import SplitTeamLoop, part_bounds
from hysteretic_torchrl.engine.teams import make_team
from hysteretic_torchrl.envs import PartiallyObservablePursuitEnv, PursuitEnv
from hysteretic_torchrl.modules import BoltzmannExploration, EpsilonGreedy, QTable

CASES = {
    # Fig. 4's independent learners: one part per learner row (the distributed one keeps a
    # policy table), the explorer's temperature carried from block to block.
    "learner_rows": (PursuitEnv, ["decentralized", "distributed", "hysteretic"], 5, "boltzmann"),
    # A sweep's points: parts along the point dim, a learner with state beside its table
    # (lenient temperatures) and its own explorer.
    "points": (PartiallyObservablePursuitEnv, ["lenient"], [5, 6, 7], "eps"),
}
EXPLORERS = {
    "eps": partial(EpsilonGreedy, 0.1),
    "boltzmann": partial(BoltzmannExploration, 50.0, 0.99),
}


def _team(env, learners, seed, explorer):
    return make_team(
        env,
        learners,
        runs=2,
        alpha=0.3,
        beta=0.03,
        gamma=0.9,
        explorer=EXPLORERS[explorer],
        seed=seed,
        device=torch.device("cpu"),
    )


def _tally(out):
    return out.info["captures"].long(), out.reward.sum(-1).double()


def _run(loop, team, blocks=3, steps=400):
    totals = tuple(
        torch.zeros(team.q_table.batch_size, dtype=d) for d in (torch.long, torch.double)
    )
    observation = team.env.reset()["agents", "observation"]
    for _ in range(blocks):
        observation = loop.run(observation, steps, totals=totals)
    return totals, observation


def test_part_bounds_cover_the_rows_evenly():
    assert part_bounds(3, 2) == [(0, 2), (2, 3)]
    assert part_bounds(3, 8) == [(0, 1), (1, 2), (2, 3)]
    assert part_bounds(5, 1) == [(0, 5)]


def test_rows_of_a_table_share_its_memory():
    q = QTable(4, 3, n_agents=2, batch_size=(1, 3, 2))
    rows = q.batch_rows(1, 1, 3)
    assert rows.table.shape == (1, 2, 2, 2, 4, 3)
    rows.table.data[0, 1, 0, 1, 2, 0] = 7.0
    assert float(q.table.detach()[0, 2, 0, 1, 2, 0]) == 7.0
    with pytest.raises(ValueError, match="no contiguous rows 0:1 of batch dim 2"):
        QTable(4, 3, batch_size=(3, 2, 2)).batch_rows(2, 0, 1)  # the dims before are not 1


# Parts of learner rows (or points), or of the flat batch's envs cut inside a row: 3 x 2 envs
# as 3, 2 and 1 (the last two parts run on a one-thread executor, one after the other).
SPLITS = {"rows": {}, "envs": {"by_envs": True, "bounds": [(0, 3), (3, 5), (5, 6)]}}


# Each case and each split once; the other two pairs are slow (`make test-slow`).
@pytest.mark.parametrize(
    ("case", "split_by"),
    [
        ("learner_rows", "envs"),
        ("points", "rows"),
        pytest.param("learner_rows", "rows", marks=pytest.mark.slow),
        pytest.param("points", "envs", marks=pytest.mark.slow),
    ],
)
def test_parts_side_by_side_give_the_whole_loops_bits(case, split_by):
    whole, split = _team(*CASES[case]), _team(*CASES[case])
    with torch.inference_mode(), ThreadPoolExecutor(1) as executor:
        expected = _run(FusedTeamLoop(whole, compile=True, tally=_tally), whole)
        options = dict(SPLITS[split_by], executor=executor if split_by == "envs" else None)
        loop = SplitTeamLoop(split, 3, compile=True, tally=_tally, **options)
        got = _run(loop, split)
        assert len(loop.loops) == 3 and loop.native  # the later blocks ran in threads
        loop.close()
    for x, y in zip(expected[0], got[0], strict=True):
        assert torch.equal(x, y)
    assert int(expected[0][0].sum()) > 0 or float(expected[0][1].abs().sum()) > 0
    assert torch.equal(expected[1], got[1])
    a, b = whole.loss.learner_tensors(), split.loss.learner_tensors()
    for name in a:
        assert torch.equal(a[name], b[name]), name
    for x, y in zip(whole.env.tensor_state(), split.env.tensor_state(), strict=True):
        assert torch.equal(x, y)
    for x, y in zip(whole.explorer.explore_state(), split.explorer.explore_state(), strict=True):
        assert torch.equal(x, y)
    for module in ("explorer", "env"):
        generator = "generator" if module == "explorer" else "_generator"
        states = [getattr(getattr(t, module), generator).get_state() for t in (whole, split)]
        assert torch.equal(*states)


def test_a_learner_whose_state_holds_table_indices_does_not_split():
    team = _team(PursuitEnv, ["hysteretic_lambda"], [1, 2], "eps")
    assert team.rows is None and team.envs is None
    with pytest.raises(ValueError, match="cannot step in parts of rows"):
        SplitTeamLoop(team, 2)
    with pytest.raises(ValueError, match="cannot step in parts of envs"):
        SplitTeamLoop(team, 2, by_envs=True)


def test_parts_that_do_not_cover_the_batch_are_refused():
    team = _team(PursuitEnv, ["decentralized", "hysteretic"], 5, "eps")  # 2 x 2 envs
    for bounds in ([(0, 2)], [(0, 2), (3, 4)], [(0, 3), (2, 4)], [(0, 0), (0, 4)]):
        with pytest.raises(ValueError, match="do not cover 0:4 in order"):
            SplitTeamLoop(team, 2, by_envs=True, bounds=bounds)


def test_envs_of_a_table_share_its_memory():
    q = QTable(4, 3, n_agents=2, batch_size=(3, 2))
    envs = q.batch_envs(1, 4)  # row 0's second run and both of row 1
    assert envs.table.shape == (3, 2, 4, 3)
    envs.table.data[2, 1, 3, 2] = 7.0
    assert float(q.table.detach()[1, 1, 1, 3, 2]) == 7.0
    with pytest.raises(ValueError, match="no envs 4:7 of 6"):
        q.batch_envs(4, 7)


def test_the_games_of_a_matrix_team_step_side_by_side(monkeypatch, tmp_path):
    # Table II's team, batch (game, learner, trial): a part per game with its game's tables
    # (MatrixGameEnv.batch_rows) and every learner's rates (they broadcast over the games).
    # The tables are the kernel's arguments, not its constants: the parts compile once.
    import torch._inductor

    from hysteretic_torchrl.experiments import matrix, table2
    from hysteretic_torchrl.experiments.configs import Table2Config

    config = Table2Config(trials=3, plays=300)
    whole, split = (table2.make_teams(config, torch.device("cpu"))[0] for _ in range(2))
    assert split.rows_dim == 0 and split.rows(1, 2).env.batch_size == (1, 4, 3)

    def run(loop, team):
        observation, kept = team.env.reset()["agents", "observation"], []
        for _ in range(3):
            optimal = torch.zeros(100, team.env.batch_size.numel(), dtype=torch.bool)
            observation = loop.run(observation, 100, kept=(optimal,))
            kept.append(optimal)
        return torch.cat(kept), observation

    with torch.inference_mode():
        expected = run(FusedTeamLoop(whole, compile=True, keep=matrix._optimal), whole)
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))  # an empty store
        compiled, compile = [], torch._inductor.compile
        monkeypatch.setattr(
            torch._inductor, "compile", lambda *a, **k: compiled.append(1) or compile(*a, **k)
        )
        loop = SplitTeamLoop(split, 2, compile=True, keep=matrix._optimal)
        got = run(loop, split)
        assert loop.native
        assert len(compiled) == 1  # the second part's block: the first's, from the store
        loop.close()
    assert expected[0].any() and not expected[0].all()
    assert torch.equal(expected[0], got[0]) and torch.equal(expected[1], got[1])
    a, b = whole.loss.learner_tensors(), split.loss.learner_tensors()
    for name in a:
        assert torch.equal(a[name], b[name]), name
    assert torch.equal(whole.explorer.explore_state()[0], split.explorer.explore_state()[0])


def test_a_matrix_env_refuses_rows_it_lacks():
    from hysteretic_torchrl.envs import MatrixGameEnv

    with pytest.raises(ValueError, match="no rows 1:3 of batch dim 0"):
        MatrixGameEnv.climbing(batch_size=(2, 5)).batch_rows(0, 1, 3)


def test_a_kept_split_reads_back_and_a_damaged_one_reads_as_none_kept(monkeypatch, tmp_path):
    from hysteretic_torchrl.engine import store as block_store

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    names = ["a" * 40, "b" * 40]
    assert block_store.load_split(names) is False  # none kept: timed
    block_store.save_split(names, (1, 35))
    assert block_store.load_split(names) == (1, 35)
    assert block_store.load_split(names[::-1]) is False  # the teams in the other order
    block_store.save_split(names, None)
    assert block_store.load_split(names) is None  # timed before: no split pays
    [kept] = block_store.directory().glob("split_*.json")
    for damage in ("{", '"x"', "[1]", "[0, 1.5]"):
        kept.write_text(damage)
        assert block_store.load_split(names) is False
