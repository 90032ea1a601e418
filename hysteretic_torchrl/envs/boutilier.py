"""Boutilier's coordination game (Boutilier 1999), the six-state Markov game of Wei and Luke
(2016), as a batched TorchRL env.

Two agents with actions a (0) and b (1) move through six states (the paper's states 1-6 are
indices 0-5 here), every transition deterministic; the game never ends. In state 1 agent 0's
action picks the branch: a leads to state 2, where the agents must then play the same action
(to state 4, +10) or miscoordinate (to state 5, -10); b leads to the safe state 3 and then to
state 6 (+5). States 4, 5 and 6 pay their reward on the way back to state 1, whatever the
agents play. The correct policy takes the a branch and coordinates in state 2 (+10 every
three steps against +5). Rules as read from Wei and Luke's appendix: docs/wei-luke-2016.md.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

from hysteretic_torchrl.envs.common import MultiAgentEnv, TensorStep
from hysteretic_torchrl.utils import positive_int

N_STATES = 6
# NEXT[state][joint action] (agent 0's action most significant: aa, ab, ba, bb).
NEXT = (
    (1, 1, 2, 2),  # state 1: agent 0's a -> state 2, b -> state 3
    (3, 4, 4, 3),  # state 2: the same action -> state 4, different ones -> state 5
    (5, 5, 5, 5),  # state 3 -> state 6
    (0, 0, 0, 0),  # states 4, 5, 6 -> state 1
    (0, 0, 0, 0),
    (0, 0, 0, 0),
)
# The reward of leaving each state (the same for every joint action).
REWARD = (0.0, 0.0, 0.0, 10.0, -10.0, 5.0)
# CORRECT[state][joint action]: the joint actions of the correct policy in each state.
CORRECT = (
    (True, True, False, False),  # agent 0 plays a
    (True, False, False, True),  # the agents play the same action
    (True, True, True, True),
    (True, True, True, True),
    (True, True, True, True),
    (True, True, True, True),
)


class BoutilierEnv(MultiAgentEnv):
    """Boutilier's six-state coordination game for two agents, batched.

    Both agents observe the state index in ``("agents", "observation")`` (``"features"`` is its
    one-hot) and receive the same reward. The game is recurrent: it never terminates, and with
    ``max_steps`` an episode is truncated after that many steps (or wrap the env in TorchRL's
    ``StepCounter``); a reset starts in state 1 (index 0).

    Args:
        max_steps: truncate each episode after this many steps; ``None`` never truncates.
        batch_size: shape of the batch of independent games.
        device: where tensors live.
        seed: seed of the env's generator (the game draws nothing; kept for the interface).
        validate_actions: check that actions lie in range (see :class:`MultiAgentEnv`).

    Examples:
        >>> import torch
        >>> env = BoutilierEnv(batch_size=(2,), seed=0)
        >>> td = env.reset()
        >>> rewards = []
        >>> for joint in ([[0, 1], [1, 1]], [[0, 0], [0, 0]], [[1, 0], [1, 0]]):
        ...     td["agents", "action"] = torch.tensor(joint)
        ...     td = env.step(td)
        ...     rewards.append(td["next", "agents", "reward"][:, 0, 0].tolist())
        ...     td = env.step_mdp(td)
        >>> rewards  # the a branch coordinated (+10), the safe b branch (+5)
        [[0.0, 0.0], [0.0, 0.0], [10.0, 5.0]]
        >>> td["agents", "observation"][:, 0].tolist()  # both back in state 1
        [0, 0]
    """

    def __init__(
        self,
        *,
        max_steps: int | None = None,
        batch_size: Sequence[int] | torch.Size = (),
        device: torch.device | str | None = None,
        seed: int | None = None,
        validate_actions: bool = True,
    ) -> None:
        if max_steps is not None:
            max_steps = positive_int("max_steps", max_steps)
        super().__init__(
            n_agents=2,
            n_actions=2,
            n_observations=N_STATES,
            n_features=N_STATES,
            batch_size=batch_size,
            device=device,
            seed=seed,
            validate_actions=validate_actions,
        )
        self.max_steps = max_steps
        dev = self.device
        self.register_buffer("_next", torch.tensor(NEXT, dtype=torch.int64, device=dev).view(-1))
        self.register_buffer("_reward", torch.tensor(REWARD, device=dev))
        self.register_buffer("_correct", torch.tensor(CORRECT, device=dev).view(-1))
        self.register_buffer("_state", torch.zeros(self._n_envs, dtype=torch.int64, device=dev))
        self.register_buffer("_steps", torch.zeros(self._n_envs, dtype=torch.int64, device=dev))

    def is_correct(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Whether each joint action ``[..., 2]`` is the correct policy's in its ``state``
        ``[...]``."""
        return self._correct.take(state * 4 + self._joint_index(action))

    # -- the rules ------------------------------------------------------------------------------
    def _rules(
        self, state: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(next state, reward, correct)`` of each game's state ``[n]`` and joint action
        ``[n, 2]``."""
        cell = state * 4 + self._joint_index(action)
        return self._next.take(cell), self._reward.take(state), self._correct.take(cell)

    def _agents(self, state: torch.Tensor) -> dict:
        """The ``"agents"`` entries of flat states ``[n]``: both agents see the state."""
        observation = state.unsqueeze(-1).expand(-1, 2)
        features = torch.nn.functional.one_hot(observation, N_STATES).to(torch.float32)
        return {"observation": observation.clone(), "features": features}

    # -- TorchRL hooks -------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = self._reset_mask(tensordict)
        if mask is None:
            self._state.zero_()
            self._steps.zero_()
        else:
            flat = mask.reshape(-1)
            self._state.masked_fill_(flat, 0)
            self._steps.masked_fill_(flat, 0)
        return self._reset_output(self._agents(self._state))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._checked_action(tensordict).reshape(-1, 2)
        state, reward, _ = self._rules(self._state, action)
        self._state.copy_(state)
        terminated = torch.zeros((self._n_envs, 1), dtype=torch.bool, device=self.device)
        if self.max_steps is None:
            truncated = terminated.clone()
        else:
            self._steps += 1
            truncated = (self._steps >= self.max_steps).unsqueeze(-1)
        reward = reward[:, None, None].expand(-1, 2, 1).clone()
        return self._flat_output(
            {**self._agents(state), "reward": reward},
            done=truncated.clone(),
            terminated=terminated,
            truncated=truncated,
        )

    # -- the step on plain tensors -------------------------------------------------------------
    def tensor_state(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(state, steps)``, each ``[n_envs]``: each game's state index and its steps since
        its reset."""
        return self._state, self._steps

    def set_tensor_state(self, state: tuple[torch.Tensor, ...]) -> None:
        self._state.copy_(state[0])
        self._steps.copy_(state[1])

    def tensor_step(
        self, state: tuple[torch.Tensor, ...], action: torch.Tensor, draws: torch.Tensor | None
    ) -> TensorStep:
        """:meth:`_step` (then the reset of the games truncated by ``max_steps``) on plain
        tensors; ``info["correct"]``: whether the joint action played is the correct policy's
        in its state."""
        where, steps = state
        following, reward, correct = self._rules(where, action)
        reward = reward.unsqueeze(-1).expand(-1, 2)
        info = {"correct": correct}
        next_observation = following.unsqueeze(-1).expand(-1, 2)
        if self.max_steps is None:
            return TensorStep(
                (following, steps), next_observation, next_observation, reward, None, None, info
            )
        steps = steps + 1
        done = steps >= self.max_steps
        after = torch.where(done, 0, following)
        observation = after.unsqueeze(-1).expand(-1, 2)
        state = (after, torch.where(done, 0, steps))
        return TensorStep(state, observation, next_observation, reward, None, done, info)
