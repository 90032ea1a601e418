import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import check_env_specs

from hysteretic_torchrl.envs import BallBalancingEnv
from hysteretic_torchrl.envs.ball_balancing import step_matrices

LEVEL, DOWN, UP = 7, 0, 14  # heights 0, -1, +1


def _start(env, state):
    """Reset ``env`` to explicit states ``[*B, 2]``."""
    state = torch.as_tensor(state, dtype=torch.float32).expand(*env.batch_size, 2)
    return env.reset(TensorDict({"state": state}, env.batch_size))


def _step(env, td, actions):
    td["agents", "action"] = torch.as_tensor(actions).expand(*env.batch_size, 2)
    out = env.step(td)
    return out["next"], env.step_mdp(out)


def _rk4(x, v, u, k, dt, substeps=1000):
    """Reference: RK4 in float64 on x'' = -k x' + u with u held."""
    h = dt / substeps
    for _ in range(substeps):

        def f(x, v):
            return v, -k * v + u

        k1 = f(x, v)
        k2 = f(x + h / 2 * k1[0], v + h / 2 * k1[1])
        k3 = f(x + h / 2 * k2[0], v + h / 2 * k2[1])
        k4 = f(x + h * k3[0], v + h * k3[1])
        x += h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v += h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return x, v


def _grid_index(x, v):
    xb = min(max(math.floor((x + 1) / 2 * 100), 0), 99)
    vb = min(max(math.floor((v + 3) / 6 * 50), 0), 49)
    return xb * 50 + vb


# -- specs, construction, seeding -------------------------------------------------------------
@pytest.mark.parametrize("batch_size", [(), (1,), (7,), (1000,), (2, 3)])
def test_check_env_specs(batch_size):
    env = BallBalancingEnv(batch_size=batch_size, seed=0)
    check_env_specs(env, seed=0)
    assert env.observation_spec["agents", "observation"].n == 5000
    assert env.action_spec["agents", "action"].n == 15


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"mass": 0.0}, "mass"),
        ({"dt": -0.03}, "dt"),
        ({"length": float("nan")}, "length"),
        ({"friction": -1.0}, "friction"),
        ({"n_levels": 1}, "at least 2"),
        ({"n_position_bins": 0}, "positive integer"),
        ({"integrator": "rk4"}, "integrator"),
        ({"initial_state": (1.5, 0.0)}, "on the table"),
        ({"initial_state": (0.0, 0.0, 0.0)}, "dim of 2"),
        ({"initial_state": ((0.0, 0.0), (0.1, 0.0))}, "one"),
        ({"batch_size": (-1,)}, "non-negative"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        BallBalancingEnv(**kwargs)


def test_same_seed_same_trajectory_bit_for_bit():
    def run(seed):
        env = BallBalancingEnv(batch_size=(20,), seed=seed)
        torch.manual_seed(5)  # rollout's random policy draws from the global generator
        td = env.rollout(800, break_when_any_done=False)
        return td["next", "agents", "features"], td["next", "done"]

    a, b = run(1), run(1)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert a[1].any()  # random play drops the ball: resets happened along the way


# -- dynamics, reward, observation ------------------------------------------------------------
@pytest.mark.parametrize("integrator", ["exact", "semi_implicit_euler"])
def test_dynamics_match_the_ode(integrator):
    env = BallBalancingEnv(batch_size=(4,), integrator=integrator)
    states = torch.tensor([[0.5, 0.1], [0.0, 0.0], [-0.3, 1.2], [0.9, -2.0]])
    actions = torch.tensor([[LEVEL, LEVEL], [UP, DOWN], [3, 11], [14, 13]])
    td = _start(env, states)
    out, _ = _step(env, td, actions)
    k, dt = 0.01 / 0.5, 0.03
    for b in range(4):
        h1, h2 = (-1 + 2 * a / 14 for a in actions[b].tolist())
        u = 9.8 * (h1 - h2) / 2
        x, v = states[b].double().tolist()
        if integrator == "exact":
            x1, v1 = _rk4(x, v, u, k, dt)
        else:
            v1 = v + dt * (-k * v + u)
            x1 = x + dt * v1
        assert out["agents", "features"][b, 0].tolist() == pytest.approx([x1, v1], abs=2e-6)
        assert torch.equal(out["agents", "features"][b, 0], out["agents", "features"][b, 1])


def test_the_written_out_products_are_the_matmuls_bit_for_bit():
    # The step writes its 2 x 2 matmuls as products (so that the compiled step has no extern
    # call); in the order CPU BLAS adds, they give its bits: the recorded runs stay valid.
    env = BallBalancingEnv(batch_size=(20,))
    generator = torch.Generator().manual_seed(0)
    n = 100_000
    state = torch.randn(n, 2, generator=generator) * torch.tensor([0.5, 1.5])
    action = torch.randint(0, 15, (n, 2), generator=generator)
    next_state, _, reward, _, _ = env._dynamics(state, torch.zeros(n, 1, dtype=torch.long), action)
    push = (action[:, 0] - action[:, 1]).float().unsqueeze(-1) * env._control
    expected = torch.addmm(push, state, env._transition)
    assert torch.equal(next_state, expected)
    shaped = torch.addcmul(env._bin_min, expected, expected, value=-16.0).exp_()
    assert torch.equal(reward, shaped @ env._reward_weights)
    bins = torch.randint(0, 100, (n, 2), generator=generator)
    bins[:, 1] %= 50
    index = env._observation_index(
        (bins.float() + 0.5) / env._bin_scale - env._bin_offset / env._bin_scale
    )
    assert torch.equal(index, bins @ env._bin_radix)


def test_step_matrices_without_friction_is_constant_acceleration():
    (a_xv, a_vv), (b_x, b_v) = step_matrices(0.0, 0.1, "exact")
    assert (a_xv, a_vv, b_v) == (0.1, 1.0, 0.1) and b_x == pytest.approx(0.005)


def test_level_table_only_friction_and_symmetry():
    env = BallBalancingEnv(batch_size=(3,))
    td = _start(env, [[0.2, 0.5], [0.2, 0.5], [0.2, 0.5]])
    out, _ = _step(env, td, [[LEVEL, LEVEL], [3, 3], [UP, DOWN]])
    f = out["agents", "features"][:, 0]
    # Equal heights: the table is level whatever the level; only friction slows the ball.
    assert torch.equal(f[0], f[1]) and f[0, 1].item() == pytest.approx(0.5 * math.exp(-0.02 * 0.03))
    assert f[2, 1] > f[0, 1]  # agent 0's end up: the ball rolls towards +x


@pytest.mark.parametrize("x, v", [(0.0, 0.0), (0.25, 0.0), (0.5, 0.1), (-0.9, 2.5), (-0.95, -3.0)])
def test_reward_is_paper_eq_8(x, v):
    env = BallBalancingEnv(batch_size=(1,), friction=0.0)
    # One step at x' = v with a level table, from x - v * dt, lands exactly on (x, v).
    td = _start(env, [[x - v * 0.03, v]])
    out, _ = _step(env, td, [LEVEL, LEVEL])
    state = out["agents", "features"][0, 0].double()
    expected = 0.8 * math.exp(-(state[0] ** 2) / 0.0625) + 0.2 * math.exp(-(state[1] ** 2) / 0.0625)
    assert out["agents", "reward"].shape == (1, 2, 1)
    assert out["agents", "reward"][0, :, 0].tolist() == pytest.approx([expected] * 2, rel=1e-5)


@pytest.mark.parametrize(
    "x, v",
    [
        (-1.0, -3.0),
        (1.0, 3.0),
        (0.0, 0.0),
        (0.999, 2.999),
        (-0.5, -10.0),
        (0.5, 10.0),
        (0.021, -0.13),
    ],
)
def test_observation_is_the_100_by_50_grid_cell(x, v):
    env = BallBalancingEnv(batch_size=(1,))
    td = _start(env, [[x, v]])
    x32, v32 = torch.tensor([x, v], dtype=torch.float32).tolist()
    assert td["agents", "observation"][0].tolist() == [_grid_index(x32, v32)] * 2
    assert td["agents", "features"][0].tolist() == [[x32, v32]] * 2


def test_integer_states_and_initial_state_are_accepted():
    env = BallBalancingEnv(initial_state=(0, 0), batch_size=(1,))
    assert env.reset()["agents", "features"][0, 0].tolist() == [0.0, 0.0]
    _start(env, torch.tensor([[1, -2]]))
    assert env.state.tolist() == [[1.0, -2.0]]


def test_grid_corners():
    env = BallBalancingEnv(batch_size=(2,))
    td = _start(env, [[-1.0, -3.0], [1.0, 3.0]])
    assert td["agents", "observation"][:, 0].tolist() == [0, 4999]


# -- trial ends and resets --------------------------------------------------------------------
def test_ball_falls_off_the_table():
    env = BallBalancingEnv(batch_size=(2,))
    td = _start(env, [[0.99, 1.0], [-0.99, -1.0]])
    out, _ = _step(env, td, [LEVEL, LEVEL])
    assert out["terminated"].all() and out["done"].all() and not out["truncated"].any()


def test_truncated_after_20_seconds_667_steps():
    env = BallBalancingEnv(batch_size=(1,))
    td = _start(env, [[0.0, 0.0]])  # balanced: the ball never moves
    total = 0.0
    for step in range(1, 668):
        out, td = _step(env, td, [LEVEL, LEVEL])
        total += out["agents", "reward"][0, 0, 0].item()
        assert out["truncated"].item() == (step == 667) and out["done"].item() == (step == 667)
        assert not out["terminated"].item()
    assert total == 667.0 and env.max_steps == 667


def _policy(td):
    # Agent 0 up, agent 1 down: the ball accelerates towards +x and falls.
    td["agents", "action"] = torch.tensor([UP, DOWN]).expand(*td.batch_size, 2)
    return td


def _single_trial_features(start, steps):
    env = BallBalancingEnv(batch_size=(1,))
    td = _start(env, [start])
    states = []
    for _ in range(steps):
        out, td = _step(env, td, [UP, DOWN])
        states.append(out["agents", "features"][0, 0])
        if out["done"].item():
            td = env.reset()
    return torch.stack(states)


def test_partial_resets_in_rollout():
    starts = [[0.9, 0.0], [0.0, 0.0], [-0.9, 0.0]]
    env = BallBalancingEnv(batch_size=(3,))
    td = _start(env, starts)
    rollout = env.rollout(
        60, policy=_policy, tensordict=td, auto_reset=False, break_when_any_done=False
    )
    done = rollout["next", "done"][..., 0]
    first_end = done.float().argmax(-1)
    assert len(set(first_end.tolist())) == 3  # the trials end at three different steps
    for b in range(3):
        t = first_end[b].item()
        # The next step starts from the initial state (0.5, 0.1), while the others go on.
        assert rollout["agents", "features"][b, t + 1, 0].tolist() == pytest.approx([0.5, 0.1])
        # Trial b alone follows the same path, resets included (float rounding of a batch of
        # 1 may differ from a batch of 3 in the last bit, hence the tolerance).
        torch.testing.assert_close(
            rollout["next", "agents", "features"][b, :, 0],
            _single_trial_features(starts[b], 60),
            rtol=0,
            atol=1e-5,
        )


def test_partial_resets_with_step_and_maybe_reset():
    env = BallBalancingEnv(batch_size=(2,))
    td = _start(env, [[0.95, 0.0], [0.0, 0.0]])
    ends = 0
    for _ in range(40):
        # Trial 0 tilts the table and drops the ball again and again; trial 1 keeps it level.
        td["agents", "action"] = torch.tensor([[UP, DOWN], [LEVEL, LEVEL]])
        out, td = env.step_and_maybe_reset(td)
        if out["next", "done"][0].item():
            ends += 1
            assert td["agents", "observation"][0, 0].item() == _grid_index(0.5, 0.1)
            assert env.steps[0].item() == 0
    assert ends >= 1 and env.steps[1].item() == 40  # trial 1 still running from its start


def test_partial_reset_with_an_explicit_state():
    env = BallBalancingEnv(batch_size=(3,))
    _start(env, [[0.1, 0.0], [0.2, 0.0], [0.3, 0.0]])
    state = torch.tensor([[5.0, 0.0], [-0.4, 1.0], [5.0, 0.0]])  # rows 0 and 2 not selected
    env.reset(TensorDict({"state": state, "_reset": torch.tensor([[False], [True], [False]])}, [3]))
    assert torch.equal(env.state, torch.tensor([[0.1, 0.0], [-0.4, 1.0], [0.3, 0.0]]))


# -- bad input --------------------------------------------------------------------------------
def _snapshot(env):
    return env._state.clone(), env._steps.clone()


@pytest.mark.parametrize(
    "state, match",
    [
        ([[1.5, 0.0]], "on the table"),
        ([[float("nan"), 0.0]], "finite"),
        ([[0.0, float("inf")]], "finite"),
        ([[0.0, 0.0, 0.0]], "shape"),
        ([[True, False]], "real"),
    ],
)
def test_invalid_state_is_refused_and_changes_nothing(state, match):
    env = BallBalancingEnv(batch_size=(1,))
    td = _start(env, [[0.3, 0.2]])
    _step(env, td, [UP, DOWN])
    before = _snapshot(env)
    with pytest.raises(ValueError, match=match):
        env.reset(TensorDict({"state": torch.tensor(state)}, [1]))
    after = _snapshot(env)
    assert torch.equal(before[0], after[0]) and torch.equal(before[1], after[1])


@pytest.mark.parametrize(
    "action, match",
    [
        (torch.tensor([[0, 15]]), r"out of range.*\[0, 15\)"),
        (torch.tensor([[-1, 0]]), "out of range"),
        (torch.tensor([[0.0, 1.0]]), "integer action"),
        (torch.tensor([[1]]), "shape"),
    ],
)
def test_invalid_actions_are_refused_and_change_nothing(action, match):
    env = BallBalancingEnv(batch_size=(1,))
    env.reset()
    before = _snapshot(env)
    with pytest.raises(ValueError, match=match):
        env.step(TensorDict({"agents": TensorDict({"action": action}, [1])}, [1]))
    after = _snapshot(env)
    assert torch.equal(before[0], after[0]) and torch.equal(before[1], after[1])
