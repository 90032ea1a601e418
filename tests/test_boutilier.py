"""Boutilier's coordination game: its rules against a plain-Python reading of Wei and Luke's
appendix, the env contract, and its step on plain tensors against env.step."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import check_env_specs

from hysteretic_torchrl.envs import BoutilierEnv


def paper_rule(state: int, a0: int, a1: int) -> tuple[int, float]:
    """Wei and Luke's table, states 1-6 as 0-5, actions a = 0, b = 1: (next state, reward)."""
    if state == 0:
        return (1 if a0 == 0 else 2), 0.0
    if state == 1:
        return (3 if a0 == a1 else 4), 0.0
    if state == 2:
        return 5, 0.0
    return 0, {3: 10.0, 4: -10.0, 5: 5.0}[state]


@pytest.mark.parametrize("batch_size", [(), (1,), (7,), (3, 2)])
def test_check_env_specs(batch_size):
    check_env_specs(BoutilierEnv(batch_size=batch_size, max_steps=5, seed=0), seed=0)


def test_every_state_and_joint_action_follows_the_papers_table():
    cases = [(s, a0, a1) for s in range(6) for a0 in range(2) for a1 in range(2)]
    env = BoutilierEnv(batch_size=(len(cases),), seed=0)
    env.reset()
    states = torch.tensor([s for s, _, _ in cases])
    env.set_tensor_state((states, torch.zeros_like(states)))
    td = env.reset(
        TensorDict({"_reset": torch.zeros(len(cases), 1, dtype=torch.bool)}, [len(cases)])
    )
    td["agents", "action"] = torch.tensor([[a0, a1] for _, a0, a1 in cases])
    out = env.step(td)["next"]
    for i, case in enumerate(cases):
        state, reward = paper_rule(*case)
        assert out["agents", "observation"][i].tolist() == [state, state], case
        assert out["agents", "reward"][i].squeeze(-1).tolist() == [reward, reward], case
        assert out["agents", "features"][i, 0].argmax().item() == state
    correct = env.is_correct(states, td["agents", "action"])
    assert correct.tolist() == [
        (s == 0 and a0 == 0) or (s == 1 and a0 == a1) or s >= 2 for s, a0, a1 in cases
    ]


def test_the_correct_policy_earns_ten_every_three_steps_and_the_safe_one_five():
    env = BoutilierEnv(batch_size=(2,), seed=0)
    td = env.reset()
    total = torch.zeros(2)
    for _ in range(30):
        state = td["agents", "observation"][:, 0]
        coordinated = torch.zeros(2, 2, dtype=torch.long)  # both play a everywhere
        safe = torch.ones(2, 2, dtype=torch.long)  # agent 0 takes b in state 1
        td["agents", "action"] = torch.where((torch.arange(2) == 0)[:, None], coordinated, safe)
        td = env.step(td)
        total += td["next", "agents", "reward"][:, 0, 0]
        td = env.step_mdp(td)
        assert state.shape == (2,)
    assert total.tolist() == [100.0, 50.0]


def test_invalid_actions_are_refused_and_change_nothing():
    env = BoutilierEnv(batch_size=(1,), max_steps=4, seed=0)
    td = env.reset()
    td["agents", "action"] = torch.tensor([[0, 0]])
    td = env.step_mdp(env.step(td))
    before = [x.clone() for x in env.tensor_state()]
    td["agents", "action"] = torch.tensor([[0, 2]])
    with pytest.raises(ValueError, match="out of range"):
        env.step(td)
    assert all(torch.equal(a, b) for a, b in zip(before, env.tensor_state(), strict=True))


@pytest.mark.parametrize("bad", [{"max_steps": 0}, {"max_steps": -1}, {"batch_size": (-1,)}])
def test_bad_arguments_are_refused(bad):
    with pytest.raises(ValueError):
        BoutilierEnv(**bad)


@pytest.mark.parametrize("max_steps", [None, 5])
def test_the_step_on_plain_tensors_is_env_step(max_steps):
    generator = torch.Generator().manual_seed(0)
    env = BoutilierEnv(batch_size=(16,), max_steps=max_steps, seed=0)
    twin = BoutilierEnv(batch_size=(16,), max_steps=max_steps, seed=0)
    td = env.reset()
    twin.reset()
    state = tuple(x.clone() for x in twin.tensor_state())
    for _ in range(40):
        action = torch.randint(0, 2, (16, 2), generator=generator)
        td["agents", "action"] = action
        td = env.step(td)
        out = twin.tensor_step(state, action, None)
        nxt = td["next"]
        assert torch.equal(out.next_observation, nxt["agents", "observation"])
        assert torch.equal(out.reward, nxt["agents", "reward"].squeeze(-1))
        assert (out.done is None) == (max_steps is None)
        if out.done is not None:
            assert torch.equal(out.done, nxt["done"].squeeze(-1))
        td = env.maybe_reset(env.step_mdp(td))
        state = out.state
        assert torch.equal(out.observation, td["agents", "observation"])


@pytest.mark.parametrize("compile", [False, True])
def test_a_hysteretic_team_steps_through_the_fused_loop_as_through_team_step(compile):
    from functools import partial

    from hysteretic_torchrl.engine.teams import make_team
    from hysteretic_torchrl.modules import EpsilonGreedy
    from tests.test_fused import _assert_same, _fused, _fused_tallied, _reference

    def team():
        return make_team(
            partial(BoutilierEnv, max_steps=30), ["hysteretic", "decentralized"], runs=4,
            alpha=0.1, beta=0.01, gamma=0.9, explorer=partial(EpsilonGreedy, 0.1), seed=3,
            device=torch.device("cpu"),
        )  # fmt: skip

    reference, fused = team(), team()
    with torch.inference_mode():
        expected = _reference(reference, 120)
        got = _fused_tallied(fused, 120, compile=compile) if compile else _fused(fused, 120)
    _assert_same(reference, fused, expected, got)
