"""Lenient learners (LMRL2, Wei & Luke 2016; lenient Q-learning, Panait et al. 2006): the rule on
hand-computed transitions, a plain-Python LMRL2 from the paper's pseudo-code, the fused loop
against Team.step bit for bit with the learners' own exploration, and the stochastic climbing
game."""

import math
import struct
import warnings
from functools import partial

import pytest
import torch
from tensordict import TensorDict

from hysteretic_torchrl.engine.fused import FusedTeamLoop
from hysteretic_torchrl.engine.teams import make_team
from hysteretic_torchrl.envs import MatrixGameEnv, PursuitEnv
from hysteretic_torchrl.modules import BoltzmannExploration, QTable, TabularActor
from hysteretic_torchrl.objectives import LenientQLoss, LMRL2Loss
from hysteretic_torchrl.objectives.asymmetric_td import Transition, apply_update_
from hysteretic_torchrl.objectives.learners import LEARNERS

P50 = 1.0 - math.exp(-1.0 / 50.0)  # LMRL2's update probability of a negative error at MaxTemp


def _step(loss, state, action, reward, draws, next_state=None, continues=None):
    """One td_step on plain tensors, applied; returns the TD errors."""
    tensors = loss.learner_tensors()
    transition = Transition(
        torch.as_tensor(state),
        torch.as_tensor(action),
        torch.as_tensor(reward, dtype=torch.float32),
        None if next_state is None else torch.as_tensor(next_state),
        None if continues is None else torch.as_tensor(continues),
        None,
        torch.as_tensor(draws, dtype=torch.float32).unsqueeze(-1),
    )
    error, update = loss.td_step(tensors, transition)
    apply_update_(tensors, update)
    return error.delta


# -- the rule on hand-computed transitions ---------------------------------------------------------
def test_temperature_decays_once_per_update_of_its_entry():
    loss = LMRL2Loss(QTable(n_states=1, n_actions=3, n_agents=2), gamma=0.0)
    _step(loss, [0, 0], [2, 0], [5.0, 5.0], [0.5, 0.5])
    _step(loss, [0, 0], [2, 1], [5.0, 5.0], [0.5, 0.5])
    expected = torch.tensor([[50.0, 50.0, 50.0 * 0.995**2], [50.0 * 0.995, 50.0 * 0.995, 50.0]])
    torch.testing.assert_close(loss.temperature[:, 0], expected)


def test_the_draw_decides_a_negative_update_and_positive_ones_always_apply():
    # Five agents, one transition each: Q = 0, T = MaxTemp = 50, p = 1 - exp(-1/50) = 0.0198.
    loss = LMRL2Loss(QTable(n_states=1, n_actions=2, n_agents=5), gamma=0.0, alpha=0.1)
    reward = [-30.0, -30.0, 11.0, 11.0, -30.0]
    draws = [P50 * 0.5, 0.5, 0.999, 0.0, 0.999]
    delta = _step(loss, [0] * 5, [0] * 5, reward, draws)
    # Applied (draw < p), forgiven (draw >= p), positive errors applied whatever the draw.
    torch.testing.assert_close(delta, torch.tensor([-30.0, 0.0, 11.0, 11.0, 0.0]))
    torch.testing.assert_close(loss.q_table.table[:, 0, 0], torch.tensor([-3.0, 0, 1.1, 1.1, 0]))
    # The temperature decays whether the error was applied or forgiven.
    torch.testing.assert_close(loss.temperature[:, 0, 0], torch.full((5,), 49.75))


def test_leniency_reads_the_temperature_before_its_decay():
    loss = LMRL2Loss(QTable(n_states=1, n_actions=2, n_agents=2), gamma=0.0, theta=1.0)
    loss.temperature.fill_(1.0)
    before, after = 1.0 - math.exp(-1.0), 1.0 - math.exp(-1.0 / 0.995)  # 0.63212, 0.63396
    between = (before + after) / 2
    delta = _step(loss, [0, 0], [0, 0], [-1.0, -1.0], [between, before - 1e-4])
    # ``between`` forgives at T = 1 (it would apply at T = 0.995), ``before - 1e-4`` applies.
    torch.testing.assert_close(delta, torch.tensor([0.0, -1.0]))


def test_theta_moderates_the_leniency():
    loss = LMRL2Loss(QTable(n_states=1, n_actions=2, n_agents=1), gamma=0.0, theta=2.0)
    t = torch.tensor([0.5, 10.0])
    expected = 1.0 - torch.exp(-1.0 / (2.0 * t))
    torch.testing.assert_close(loss.update_probability(t), expected)


def test_temperature_diffuses_from_the_next_state_unless_terminal():
    q = QTable(n_states=3, n_actions=3, n_agents=2)
    loss = LMRL2Loss(q, gamma=0.9, diffusion=0.1, temperature_decay=0.995)
    loss.temperature[:, 1] = torch.tensor([10.0, 20.0, 30.0])  # mean 20
    _step(loss, [0, 0], [1, 1], [0.0, 0.0], [0.5, 0.5], next_state=[1, 1], continues=[True, False])
    # 0.995 * (0.9 * 50 + 0.1 * 20) = 46.765, and 0.995 * 50 at the terminal next state.
    torch.testing.assert_close(loss.temperature[:, 0, 1], torch.tensor([46.765, 49.75]))


def test_the_loss_path_is_the_fast_path():
    def team_td(step):
        g = torch.Generator().manual_seed(step)
        return TensorDict(
            {
                ("agents", "observation"): torch.randint(0, 3, (4, 2), generator=g),
                ("agents", "action"): torch.randint(0, 2, (4, 2), generator=g),
                ("next", "agents", "observation"): torch.randint(0, 3, (4, 2), generator=g),
                ("next", "agents", "reward"): torch.randn(4, 2, 1, generator=g) * 10,
                ("next", "terminated"): torch.rand(4, 1, generator=g) < 0.2,
            },
            [4],
        )

    fast = LMRL2Loss(QTable(3, 2, 2, batch_size=(4,)), gamma=0.9)
    slow = LMRL2Loss(QTable(3, 2, 2, batch_size=(4,)), gamma=0.9)
    fast.set_seed(3)
    slow.set_seed(3)
    optimizer = torch.optim.SGD(slow.q_table.parameters(), lr=1.0)
    for step in range(30):
        fast.update_(team_td(step))
        optimizer.zero_grad()
        slow(team_td(step))["loss"].backward()
        optimizer.step()
    torch.testing.assert_close(slow.q_table.table, fast.q_table.table)
    torch.testing.assert_close(slow.temperature, fast.temperature)
    assert not torch.equal(fast.q_table.table, torch.zeros_like(fast.q_table.table))


def test_a_transition_without_draws_is_refused():
    loss = LMRL2Loss(QTable(1, 2, 1), gamma=0.0)
    transition = Transition(torch.zeros(1, dtype=torch.long), torch.zeros(1, dtype=torch.long),
                            torch.ones(1), None, None)  # fmt: skip
    with pytest.raises(ValueError, match="draws"):
        loss.td_step(loss.learner_tensors(), transition)


# -- the acting side ----------------------------------------------------------------------------
def test_lmrl2_logits_are_its_boltzmann_distribution_and_greedy_below_min_temperature():
    q = QTable(n_states=1, n_actions=3, n_agents=2)
    loss = LMRL2Loss(q, gamma=0.0, omega=0.5, min_temperature=2.0)
    with torch.no_grad():
        q.table[:, 0] = torch.tensor([[3.0, 1.0, 3.0], [3.0, 1.0, 3.0]])
    loss.temperature[0, 0] = torch.tensor([4.0, 5.0, 6.0])  # mean 5 >= 2: Boltzmann
    loss.temperature[1, 0] = torch.tensor([1.0, 2.0, 2.5])  # mean 1.83 < 2: greedy
    values = loss.action_values(loss.learner_tensors(), torch.zeros(2, dtype=torch.long))
    expected = torch.softmax(torch.tensor([3.0, 1.0, 3.0]) / (0.5 * 5.0), -1)
    torch.testing.assert_close(torch.softmax(values[0], -1), expected)
    assert values[1].tolist() == [0.0, -math.inf, 0.0]
    # The explorer the learner asks for draws that: the tied greedy actions, never the other.
    explorer = LMRL2Loss.explorer(seed=0, device=torch.device("cpu"))
    u = explorer.uniforms(torch.Size((20_000, 2, 3)))
    action = explorer.select(values.expand(20_000, 2, 3), u, explorer.explore_state())
    assert set(action[:, 1].tolist()) == {0, 2}
    frequency = torch.bincount(action[:, 0], minlength=3) / 20_000
    torch.testing.assert_close(frequency, expected, atol=0.015, rtol=0)
    explorer.step()
    assert float(explorer.temperature) == 1.0  # no decay: the learner's temperatures rule


def test_lenient_acts_by_boltzmann_at_the_state_mean_temperature():
    q = QTable(n_states=2, n_actions=3, n_agents=1)
    loss = LenientQLoss(q, gamma=0.9)
    with torch.no_grad():
        q.table[0, 1] = torch.tensor([2.0, -1.0, 0.5])
    loss.temperature[0, 1] = torch.tensor([1.0, 2.0, 3.0])
    values = loss.action_values(loss.learner_tensors(), torch.ones(1, dtype=torch.long))
    expected = torch.softmax(torch.tensor([2.0, -1.0, 0.5]) / 2.0, -1)
    torch.testing.assert_close(torch.softmax(values[0], -1), expected)
    # Cold: greedy, no overflow, no NaN.
    loss.temperature.fill_(0.0)
    values = loss.action_values(loss.learner_tensors(), torch.ones(1, dtype=torch.long))
    assert values[0, 0] == 0.0 and bool((values[0, 1:] < -1e29).all())


def test_lenient_leniency_is_one_minus_exp_of_minus_k_t():
    loss = LenientQLoss(QTable(n_states=1, n_actions=2, n_agents=3), gamma=0.0, k=2.0)
    loss.temperature.fill_(0.5)  # leniency 1 - exp(-1) = 0.632: update probability 0.368
    p = math.exp(-1.0)
    delta = _step(loss, [0, 0, 0], [0, 0, 0], [-4.0, -4.0, 4.0], [p - 1e-3, p + 1e-3, 0.99])
    torch.testing.assert_close(delta, torch.tensor([-4.0, 0.0, 4.0]))
    torch.testing.assert_close(loss.temperature[:, 0, 0], torch.full((3,), 0.5 * 0.995))


# -- bad hyperparameters --------------------------------------------------------------------------
BAD = [
    (LMRL2Loss, {"alpha": 0.0}, "alpha"),
    (LMRL2Loss, {"temperature_decay": 0.0}, "temperature_decay"),
    (LMRL2Loss, {"temperature_decay": 1.5}, "temperature_decay"),
    (LMRL2Loss, {"max_temperature": 0.0}, "max_temperature"),
    (LMRL2Loss, {"max_temperature": math.inf}, "max_temperature"),
    (LMRL2Loss, {"min_temperature": -1.0}, "min_temperature"),
    (LMRL2Loss, {"min_temperature": 60.0}, "min_temperature must not exceed max_temperature"),
    (LMRL2Loss, {"omega": 0.0}, "omega"),
    (LMRL2Loss, {"theta": -1.0}, "theta"),
    (LMRL2Loss, {"diffusion": 1.5}, "diffusion"),
    (LMRL2Loss, {"gamma": 1.0}, "gamma"),
    (LMRL2Loss, {"theta": torch.ones(3)}, "does not broadcast"),
    (LenientQLoss, {"k": 0.0}, "k must"),
    (LenientQLoss, {"temperature_decay": -0.1}, "temperature_decay"),
    (LenientQLoss, {"max_temperature": math.nan}, "max_temperature"),
]


@pytest.mark.parametrize(("cls", "kwargs", "match"), BAD)
def test_bad_hyperparameters_are_refused_in_one_line(cls, kwargs, match):
    with pytest.raises(ValueError, match=match) as error:
        cls(QTable(n_states=1, n_actions=2, n_agents=2, batch_size=(4,)), **kwargs)
    assert "\n" not in str(error.value)


# -- a plain-Python LMRL2 from the paper's pseudo-code ------------------------------------------------
def _f32(x: float) -> float:
    """``x`` rounded to float32, as the tables store it."""
    return struct.unpack("f", struct.pack("f", x))[0]


def _reference_lmrl2(payoff, steps, runs, explore_seed, learner_seed, decay, max_t, min_t, omega):
    """LMRL2 on a repeated 2-player game, per run and agent in plain Python (Q and T rounded to
    float32 as stored), from the draws of the explorer's and the learner's generators."""
    alpha, theta = _f32(0.1), 1.0
    n = len(payoff)
    q = [[[0.0] * n for _ in range(2)] for _ in range(runs)]
    t = [[[max_t] * n for _ in range(2)] for _ in range(runs)]
    explore = torch.Generator().manual_seed(explore_seed)
    learn = torch.Generator().manual_seed(learner_seed)
    actions, greedy_steps = [], 0
    for _ in range(steps):
        u = torch.rand(runs, 2, generator=explore).tolist()
        d = torch.rand(runs, 2, 1, generator=learn).tolist()
        step_actions = []
        for run in range(runs):
            joint = []
            for i in range(2):
                qs, mean = q[run][i], sum(t[run][i]) / n
                best = max(qs)
                if mean < min_t:  # greedy, ties broken by the draw
                    weights = [1.0 if v == best else 0.0 for v in qs]
                    greedy_steps += 1
                else:  # Boltzmann over Q / (omega * mean temperature)
                    weights = [math.exp((v - best) / (omega * mean)) for v in qs]
                cdf = [sum(weights[: k + 1]) for k in range(n)]
                x = u[run][i] * cdf[-1]
                joint.append(sum(c <= x for c in cdf[:-1]))
            reward = payoff[joint[0]][joint[1]]
            for i, a in enumerate(joint):
                delta = _f32(reward - q[run][i][a])
                if delta >= 0 or d[run][i][0] < 1.0 - math.exp(-1.0 / (theta * t[run][i][a])):
                    q[run][i][a] = _f32(q[run][i][a] + _f32(alpha * delta))
                t[run][i][a] = _f32(_f32(decay) * t[run][i][a])
            step_actions.append(joint)
        actions.append(step_actions)
    return q, t, actions, greedy_steps


@pytest.mark.parametrize("game", ["climbing", "penalty"])
def test_lmrl2_is_the_papers_pseudo_code_on_a_repeated_game(game):
    runs, steps, decay, max_t, min_t, omega = 6, 400, 0.98, 5.0, 2.0, 0.5
    env = getattr(MatrixGameEnv, game)(batch_size=(runs,), seed=0)
    loss = LMRL2Loss(
        QTable(1, 3, 2, batch_size=(runs,)),
        gamma=0.0,
        temperature_decay=decay,
        max_temperature=max_t,
        min_temperature=min_t,
        omega=omega,
    )
    loss.set_seed(12)
    explorer = LMRL2Loss.explorer(seed=11, device=torch.device("cpu"))
    actor = TabularActor(loss, explorer)
    got = []
    td = env.reset()
    for _ in range(steps):
        td = env.step(actor(td))
        got.append(td["agents", "action"].tolist())
        loss.update_(td)
        explorer.step()
        td = env.step_mdp(td)
    payoff = env.payoff[..., 0].tolist()
    q, t, actions, greedy_steps = _reference_lmrl2(
        payoff, steps, runs, 11, 12, decay, max_t, min_t, omega
    )
    assert 0 < greedy_steps < steps * runs * 2  # both of its action selections were exercised
    assert got == actions
    torch.testing.assert_close(loss.q_table.table[:, :, 0], torch.tensor(q), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(loss.temperature[:, :, 0], torch.tensor(t), rtol=1e-6, atol=0)


# -- the fused loop is Team.step, bit for bit, with the learners' own exploration --------------------
ENVS = {
    "stochastic_climbing": (partial(MatrixGameEnv.stochastic_climbing, max_plays=50), 0.0),
    "pursuit": (PursuitEnv, 0.9),
}


def _team(env, learner, runs=4):
    make_env, gamma = ENVS[env]
    return make_team(
        make_env,
        [learner],
        runs=runs,
        alpha=0.3,
        beta=0.03,
        gamma=gamma,
        explorer=LEARNERS[learner].loss_class.explorer,
        seed=5,
        device=torch.device("cpu"),
    )


def _team_step(team, steps):
    rewards, ended = 0.0, 0
    td = team.env.reset()
    for _ in range(steps):
        td = team.step(td)
        rewards += float(td["next", "agents", "reward"].sum())
        ended += int(td["next", "done"].sum())
        td = team.env.maybe_reset(team.env.step_mdp(td))
    return rewards, ended, td["agents", "observation"]


def _fused(team, steps, compile=False, blocks=1):
    totals = {"rewards": 0.0, "ended": 0}

    def record(out):
        totals["rewards"] += float(out.reward.sum())
        totals["ended"] += 0 if out.done is None else int(out.done.sum())

    observation = team.env.reset()["agents", "observation"]
    loop = FusedTeamLoop(team, compile=compile)
    for _ in range(blocks):
        observation = loop.run(observation, steps // blocks, record)
    return totals["rewards"], totals["ended"], observation


def _assert_same(a, b, results_a, results_b):
    assert results_a[:2] == results_b[:2]
    assert torch.equal(results_a[2], results_b[2])
    tensors_a, tensors_b = a.loss.learner_tensors(), b.loss.learner_tensors()
    assert tensors_a.keys() == tensors_b.keys() == {"table", "temperature"}
    for name in tensors_a:
        assert torch.equal(tensors_a[name], tensors_b[name]), name
    for x, y in zip(a.env.tensor_state(), b.env.tensor_state(), strict=True):
        assert torch.equal(x, y)
    for x, y in zip(a.explorer.explore_state(), b.explorer.explore_state(), strict=True):
        assert torch.equal(x, y)
    assert torch.equal(a.explorer.generator.get_state(), b.explorer.generator.get_state())
    assert torch.equal(a.loss.generator.get_state(), b.loss.generator.get_state())


CASES = [(env, learner) for env in ENVS for learner in ("lmrl2", "lenient")]


@pytest.mark.parametrize(("env", "learner"), CASES)
def test_fused_loop_is_team_step_bit_for_bit(env, learner):
    reference, fused = _team(env, learner), _team(env, learner)
    with torch.inference_mode():
        expected = _team_step(reference, 300)
        got = _fused(fused, 300, blocks=3)
    assert expected[0] != 0.0
    if env == "stochastic_climbing":
        assert expected[1] > 0  # trials ended and were reset inside the run
    before = _team(env, learner).loss.temperature
    assert not torch.equal(fused.loss.temperature, before)
    _assert_same(reference, fused, expected, got)


@pytest.mark.parametrize(("env", "learner"), [("stochastic_climbing", "lmrl2"), ("pursuit", "lmrl2"),
                                              ("pursuit", "lenient")])  # fmt: skip
def test_compiled_loop_is_the_eager_loop_bit_for_bit(env, learner):
    eager, compiled = _team(env, learner, 2), _team(env, learner, 2)
    with torch.inference_mode():
        expected = _fused(eager, 200)
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)  # a compile failure must not pass
            got = _fused(compiled, 200, compile=True)
    _assert_same(eager, compiled, expected, got)


# -- the registry ---------------------------------------------------------------------------------
def test_registry_builds_the_papers_lmrl2_with_its_own_explorer():
    team = _team("stochastic_climbing", "lmrl2")
    loss = team.loss
    assert isinstance(loss, LMRL2Loss) and loss.own_exploration
    assert LEARNERS["lmrl2"].rates(0.1, 0.01) == {"alpha": 0.1}  # beta has no part in LMRL2
    for name, value in [("temperature_decay", 0.995), ("max_temperature", 50.0),
                        ("min_temperature", 2.0), ("omega", 1.0), ("theta", 1.0),
                        ("diffusion", 0.1)]:  # fmt: skip
        assert torch.allclose(getattr(loss, name), torch.tensor(value)), name
    assert isinstance(team.explorer, BoltzmannExploration)
    assert team.explorer.initial_temperature == 1.0 and team.explorer.decay == 1.0
    assert LenientQLoss.own_exploration and LEARNERS["lenient"].loss_class is LenientQLoss


# -- the result that matters: the fully stochastic climbing game ------------------------------------
def test_lmrl2_on_the_fully_stochastic_climbing_game_beats_the_public_peer():
    # LMRL2's own protocol (its defaults, its own action selection) for the paper's 7500 plays.
    # Measured: 46.9% [45.1, 48.7] of 3000 trials (docs/lenient.md); a public LMRL2 with
    # epsilon-greedy exploration reaches 25%. 400 trials: a standard error of 2.5 points.
    trials = 400
    team = make_team(
        MatrixGameEnv.stochastic_climbing,
        ["lmrl2"],
        runs=trials,
        alpha=0.1,
        beta=0.0,
        gamma=0.0,
        explorer=LMRL2Loss.explorer,
        seed=1,
        device=torch.device("cpu"),
    )
    optimal = {}
    with torch.inference_mode():
        loop = FusedTeamLoop(team)
        observation = loop.run(team.env.reset()["agents", "observation"], 7499)
        loop.run(
            observation, 1, lambda out: optimal.setdefault("n", int(out.info["optimal"].sum()))
        )
    assert optimal["n"] / trials > 0.25
