import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Bounded, Categorical, Composite, MultiCategorical, MultiOneHot, OneHot

from hysteretic_torchrl.modules import BoltzmannExploration, EpsilonGreedy


def values(q):
    q = torch.as_tensor(q, dtype=torch.float32)
    return TensorDict({("agents", "action_value"): q}, q.shape[:-2])


def test_boltzmann_with_a_single_action():
    td = values(torch.zeros(50, 1, 1))
    assert (BoltzmannExploration(1e-30, seed=0)(td)["agents", "action"] == 0).all()


@pytest.mark.parametrize("n_actions", [2, 3, 5, 15])
def test_boltzmann_matches_softmax(n_actions):
    torch.manual_seed(0)
    q = torch.randn(n_actions)
    explore = BoltzmannExploration(temperature=0.7, seed=0)
    td = values(q.expand(40000, 1, n_actions))
    counts = torch.bincount(explore(td)["agents", "action"].flatten(), minlength=n_actions)
    freq = counts.float() / counts.sum()
    expected = torch.softmax(q / 0.7, -1)
    assert torch.allclose(freq, expected, atol=0.01)


@pytest.mark.parametrize("temperature", [1e-30, 1e-12, 1e-6])
def test_boltzmann_is_greedy_and_finite_at_tiny_temperature(temperature):
    q = torch.tensor([[[1.0, 3.0, 2.9999]], [[-1e6, -1e6 + 1, 0.0]]])
    explore = BoltzmannExploration(temperature=temperature, seed=0)
    for _ in range(20):
        action = explore(values(q))["agents", "action"]
        assert action.tolist() == [[1], [2]]


def test_boltzmann_temperature_schedule_reaches_1e_minus_29_without_nan():
    explore = BoltzmannExploration(temperature=5000.0, decay=0.99, seed=0)
    q = values(torch.tensor([[[11.0, -30.0, 0.0]]]))
    for _ in range(7500):
        explore.step()
    assert 1e-31 < explore.temperature.item() < 1e-28
    assert explore(q)["agents", "action"].item() == 0
    explore.reset()
    assert explore.temperature.item() == 5000.0


def test_boltzmann_ties_split_evenly_and_large_temperature_is_uniform():
    explore = BoltzmannExploration(temperature=1e-30, seed=0)
    action = explore(values(torch.tensor([5.0, 5.0, 1.0]).expand(20000, 1, 3)))["agents", "action"]
    frac = (action == 0).float().mean().item()
    assert 0.47 < frac < 0.53 and not (action == 2).any()
    hot = BoltzmannExploration(temperature=1e6, seed=1)
    action = hot(values(torch.tensor([5.0, -5.0, 1.0]).expand(30000, 1, 3)))["agents", "action"]
    assert torch.allclose(
        torch.bincount(action.flatten()).float() / 30000, torch.full((3,), 1 / 3), atol=0.015
    )


def test_boltzmann_same_seed_same_draws():
    td = values(torch.zeros(100, 2, 3))
    a = BoltzmannExploration(1.0, seed=5)(td.clone())["agents", "action"]
    b = BoltzmannExploration(1.0, seed=5)(td.clone())["agents", "action"]
    c = BoltzmannExploration(1.0, seed=6)(td.clone())["agents", "action"]
    assert torch.equal(a, b) and not torch.equal(a, c)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"temperature": 0.0},
        {"temperature": -1.0},
        {"decay": 0.0},
        {"decay": 1.5},
        {"min_temperature": 0.0},
    ],
)
def test_boltzmann_refuses_bad_arguments(kwargs):
    with pytest.raises(ValueError):
        BoltzmannExploration(**kwargs)


def test_epsilon_greedy_rates_and_random_tie_break():
    q = torch.tensor([0.0, 1.0, 1.0, 0.0, -1.0])
    explore = EpsilonGreedy(epsilon=0.1, seed=0)
    action = explore(values(q.expand(50000, 1, 5)))["agents", "action"].flatten()
    freq = torch.bincount(action, minlength=5).float() / action.numel()
    expected = torch.tensor([0.02, 0.47, 0.47, 0.02, 0.02])
    assert torch.allclose(freq, expected, atol=0.01)
    first = EpsilonGreedy(epsilon=0.0, random_tie_break=False, seed=0)
    assert (first(values(q.expand(10, 1, 5)))["agents", "action"] == 1).all()


def test_epsilon_per_batch_element():
    explore = EpsilonGreedy(epsilon=torch.tensor([0.0, 1.0]).view(2, 1, 1), seed=0)
    q = torch.tensor([0.0, 0.0, 9.0]).expand(2, 5000, 1, 3)
    action = explore(TensorDict({("agents", "action_value"): q}, [2, 5000]))["agents", "action"]
    assert (action[0] == 2).all()
    assert 0.30 < (action[1] == 0).float().mean().item() < 0.37


@pytest.mark.parametrize("eps", [-0.1, 1.1, float("nan")])
def test_epsilon_refuses_bad_values(eps):
    with pytest.raises(ValueError, match="epsilon"):
        EpsilonGreedy(eps)


EXPLORERS = {
    "boltzmann": lambda **kw: BoltzmannExploration(1.0, seed=3, **kw),
    "epsilon": lambda **kw: EpsilonGreedy(0.3, seed=3, **kw),
}


@pytest.mark.parametrize("make", EXPLORERS.values(), ids=EXPLORERS.keys())
@pytest.mark.parametrize(
    "action_space, dtype",
    [
        ("one_hot", torch.int64),
        ("one-hot", torch.int64),
        (OneHot(4, shape=(6, 2, 4)), torch.bool),
        (OneHot(4, shape=(6, 2, 4), dtype=torch.float32), torch.float32),
        (Composite({("agents", "action"): OneHot(4, shape=(6, 2, 4))}, shape=(6,)), torch.bool),
    ],
    ids=["name", "dash", "spec", "float-spec", "composite"],
)
def test_one_hot_actions_are_the_categorical_ones_encoded(make, action_space, dtype):
    """Same seed, same draws: the one-hot action is one_hot(the categorical one) in the spec's
    dtype, and the pure functions the fused loops call do not change."""
    td = values(torch.randn(6, 2, 4))
    categorical = make()(td.clone())["agents", "action"]
    explore = make(action_space=action_space)
    one_hot = explore(td.clone())["agents", "action"]
    assert one_hot.dtype == dtype and one_hot.shape == (6, 2, 4)
    assert torch.equal(one_hot, nn.functional.one_hot(categorical, 4).to(dtype))
    u = explore.uniforms(td["agents", "action_value"].shape)
    assert torch.equal(
        explore.select(td["agents", "action_value"], u, explore.explore_state()),
        make().select(td["agents", "action_value"], u, make().explore_state()),
    )


def test_a_categorical_spec_keeps_indices_in_its_dtype():
    td = values(torch.randn(6, 2, 4))
    action = EpsilonGreedy(0.3, seed=3, action_space=Categorical(4, shape=(6, 2)))(td)
    assert torch.equal(
        action["agents", "action"], EpsilonGreedy(0.3, seed=3)(td)["agents", "action"]
    )
    small = EpsilonGreedy(0.3, seed=3, action_space=Categorical(4, dtype=torch.int32))(td)
    assert small["agents", "action"].dtype == torch.int32


@pytest.mark.parametrize(
    "action_space, match",
    [
        ("multi_one_hot", "action_space must be"),
        (MultiOneHot([2, 3]), "MultiOneHot"),
        (MultiCategorical([2, 3]), "MultiCategorical"),
        (Bounded(-1.0, 1.0, shape=(2,)), "Bounded"),
        (Composite({"other": OneHot(3)}), "has no"),
    ],
    ids=["name", "multi-one-hot", "multi-categorical", "continuous", "composite-without-the-key"],
)
def test_other_action_spaces_are_refused_at_construction(action_space, match):
    for make in (EpsilonGreedy, BoltzmannExploration):
        with pytest.raises(ValueError, match=match):
            make(action_space=action_space)


def test_the_spec_and_the_action_values_must_agree_on_n_actions():
    explore = EpsilonGreedy(0.1, seed=0, action_space=OneHot(5, shape=(2, 5)))
    with pytest.raises(ValueError, match="4 actions.*has 5"):
        explore(values(torch.zeros(3, 2, 4)))


def test_first_argmax_is_argmax_ties_included():
    from hysteretic_torchrl.modules.exploration import _first_argmax

    g = torch.Generator().manual_seed(0)
    for n in (1, 3, 15, 225):
        x = torch.randint(0, 4, (500, n), generator=g).float()  # many ties
        assert torch.equal(_first_argmax(x), x.argmax(-1))
        x = torch.where(
            torch.rand(500, n, generator=g) < 0.5, torch.rand(500, n, generator=g), -1.0
        )
        assert torch.equal(_first_argmax(x), x.argmax(-1))
