"""The policy of a tabular learner: its action values (or policy table) through an explorer."""

from __future__ import annotations

from typing import Any

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from hysteretic_torchrl.modules.exploration import _Exploration


class TabularActor(TensorDictModuleBase):
    """Acts for a tabular learner: reads the agents' observations, asks the learner for its
    action values (and its own greedy action, where it keeps a policy table), lets the explorer
    pick, and writes the agents' actions (decoded from the joint action for the centralized
    learner). The same pure functions run in the fused loops
    (:class:`~hysteretic_torchrl.engine.fused.FusedTeamLoop`).

    Args:
        learner: a tabular loss (:class:`~hysteretic_torchrl.objectives.AsymmetricTDLoss` or a
            subclass).
        explorer: :class:`~hysteretic_torchrl.modules.EpsilonGreedy` or
            :class:`~hysteretic_torchrl.modules.BoltzmannExploration`.
        observation_key: the agents' observations.
        action_key: where the agents' actions are written.

    Raises:
        TypeError: the explorer writes one-hot actions, or the learner keeps a policy table
            and the explorer cannot follow it.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from hysteretic_torchrl.modules import EpsilonGreedy, QTable
        >>> from hysteretic_torchrl.objectives import CentralizedQLoss
        >>> q = QTable(n_states=3, n_actions=9, n_agents=1)
        >>> with torch.no_grad():
        ...     q.table[0, 1, 7] = 1.0  # joint action 7 = (2, 1)
        >>> actor = TabularActor(CentralizedQLoss(q, n_agents=2), EpsilonGreedy(0.0, seed=0))
        >>> actor(TensorDict({("agents", "observation"): torch.tensor([1, 1])}, []))["agents", "action"]
        tensor([2, 1])
    """

    def __init__(
        self,
        learner: Any,
        explorer: _Exploration,
        *,
        observation_key: NestedKey = ("agents", "observation"),
        action_key: NestedKey = ("agents", "action"),
    ) -> None:
        super().__init__()
        if not isinstance(explorer, _Exploration):
            raise TypeError(
                f"the explorer must be EpsilonGreedy or BoltzmannExploration, got "
                f"{type(explorer).__name__}"
            )
        if explorer.action_space != "categorical":
            raise TypeError(
                f"a tabular learner's actions are indices: build {type(explorer).__name__} "
                f"with action_space='categorical', not {explorer.action_space!r}"
            )
        if learner.policy_rule and not explorer.follows_policy:
            raise TypeError(
                f"{type(learner).__name__} keeps a policy table, which "
                f"{type(explorer).__name__} cannot follow: act with EpsilonGreedy"
            )
        self.learner = learner
        self.explorer = explorer
        self.in_keys = [observation_key]
        self.out_keys = [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        learner, explorer = self.learner, self.explorer
        observation = tensordict.get(self.in_keys[0])
        tensors = learner.learner_tensors()
        values = learner.action_values(tensors, observation)
        greedy = learner.policy_action(tensors, observation)
        u = explorer.uniforms(values.shape)
        action = explorer.select(values, u, explorer.explore_state(), greedy)
        tensordict.set(self.out_keys[0], learner.env_action(action))
        return tensordict
