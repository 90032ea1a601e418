"""Plumbing shared by every benchmark: the "agents" group specs, seeding and action checks.

Every env of the library is batched (``batch_size=(*B,)`` independent trials stepping together)
and lays its data out as TorchRL's multi-agent envs do (VmasEnv):

- ``("agents", "observation")``: int64 state index for tabular learners, ``[*B, n_agents]``;
- ``("agents", "features")``: float features for networks, ``[*B, n_agents, F]``;
- ``("agents", "action")``: ``Categorical(n_actions)``, ``[*B, n_agents]``;
- ``("agents", "reward")``: ``[*B, n_agents, 1]``;
- ``done`` / ``terminated`` / ``truncated`` at the root, ``[*B, 1]``.

Beside TorchRL's ``step``, the stochastic games offer their step on plain tensors
(:meth:`MultiAgentEnv.tensor_step`, returning a :class:`TensorStep`): the same rules, draws and
arithmetic without TensorDicts, for training loops whose per-step cost is the framework's
(``torch.compile`` can fuse it whole).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from hysteretic_torchrl.streams import uniform
from hysteretic_torchrl.utils import positive_int

GROUP = "agents"
OBSERVATION_KEY = (GROUP, "observation")
FEATURES_KEY = (GROUP, "features")
ACTION_KEY = (GROUP, "action")
REWARD_KEY = (GROUP, "reward")


class TensorStep(NamedTuple):
    """One step of an env on plain tensors, flat over the batch (``n_envs = prod(batch_size)``);
    see :meth:`MultiAgentEnv.tensor_step`."""

    state: tuple[torch.Tensor, ...]
    """The env's state after the step, and after the reset of the envs that are ``done``."""
    observation: torch.Tensor
    """``[n_envs, n_agents]`` observation indices to act on next (after those resets)."""
    next_observation: torch.Tensor
    """``[n_envs, n_agents]`` the observations the step led to (what a TD target bootstraps
    from; differs from ``observation`` only where an env was reset)."""
    reward: torch.Tensor
    """``[n_envs, n_agents]`` float."""
    terminated: torch.Tensor | None
    """``[n_envs]`` bool, or None for a task that never terminates."""
    done: torch.Tensor | None
    """``[n_envs]`` bool: the envs whose episode ended (terminated or truncated) and that were
    reset, or None for a task without episodes."""
    info: dict[str, torch.Tensor]
    """Info-style counts ``[n_envs]`` (e.g. ``"captures"``)."""


class MultiAgentEnv(EnvBase):
    """Base class of the library's envs: specs of the "agents" group, a seeded generator, and
    action validation (TorchRL's ``env.step`` does not check actions against the spec).

    Subclasses call :meth:`_make_specs` in ``__init__`` and :meth:`_checked_action` at the top of
    ``_step``, before they change any state, so that a refused action leaves the env as it was.

    Args:
        n_agents: number of agents in the group.
        n_actions: number of discrete actions of each agent.
        n_observations: number of distinct values of ``("agents", "observation")``.
        n_features: size of the float feature observation ``("agents", "features")``.
        batch_size: shape of the batch of independent envs.
        device: where tensors live.
        seed: seed of the env's generator; ``None`` draws it from torch's global generator.
        validate_actions: check the range of every action (one host sync per step; turn it off
            under ``torch.compile`` or on CUDA when actions come from a trusted policy).
    """

    batch_locked = True
    # Rows of uniform draws per step of tensor_step (None: the task is deterministic).
    _draws_per_step: int | None = None

    def __init__(
        self,
        *,
        n_agents: int,
        n_actions: int,
        n_observations: int,
        n_features: int,
        batch_size: Sequence[int] | torch.Size = (),
        device: torch.device | str | None = None,
        seed: int | None = None,
        validate_actions: bool = True,
    ) -> None:
        batch_size = torch.Size(batch_size)
        if any(b < 0 for b in batch_size):
            raise ValueError(f"batch_size must be non-negative, got {tuple(batch_size)}")
        super().__init__(device=device, batch_size=batch_size)
        self.n_agents = positive_int("n_agents", n_agents)
        self.n_actions = positive_int("n_actions", n_actions)
        self.n_observations = positive_int("n_observations", n_observations)
        self.validate_actions = validate_actions
        self._make_specs(n_features)
        if seed is None:
            seed = int(torch.randint(0, 2**62, (), dtype=torch.int64))
        self.set_seed(seed)

    # -- specs -------------------------------------------------------------------------------
    def _make_specs(self, n_features: int) -> None:
        B, n, dev = self.batch_size, self.n_agents, self.device
        self.observation_spec = Composite(
            {
                GROUP: Composite(
                    observation=Categorical(
                        self.n_observations, shape=(*B, n), dtype=torch.int64, device=dev
                    ),
                    features=Unbounded(shape=(*B, n, n_features), device=dev),
                    shape=(*B, n),
                    device=dev,
                )
            },
            shape=B,
            device=dev,
        )
        self.action_spec = Composite(
            {
                GROUP: Composite(
                    action=Categorical(
                        self.n_actions, shape=(*B, n), dtype=torch.int64, device=dev
                    ),
                    shape=(*B, n),
                    device=dev,
                )
            },
            shape=B,
            device=dev,
        )
        self.reward_spec = Composite(
            {
                GROUP: Composite(
                    reward=Unbounded(shape=(*B, n, 1), device=dev), shape=(*B, n), device=dev
                )
            },
            shape=B,
            device=dev,
        )
        flag = Categorical(2, shape=(*B, 1), dtype=torch.bool, device=dev)
        self.done_spec = Composite(
            done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=B, device=dev
        )

    # -- seeding -----------------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.randint(0, 2**62, (), dtype=torch.int64))
        self._generator = torch.Generator(device=self.device)
        self._generator.manual_seed(int(seed))

    def _rand(self, *shape: int, batch_dim: int, out: torch.Tensor | None = None) -> torch.Tensor:
        """Uniform samples in [0, 1) from the env's own generator (or its
        :class:`~hysteretic_torchrl.streams.Streams`: ``shape[batch_dim]`` runs over the envs),
        into ``out`` if given."""
        return uniform(self._generator, shape, batch_dim=batch_dim, device=self.device, out=out)

    # -- actions -----------------------------------------------------------------------------
    def _checked_action(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The agents' actions, refused with a ValueError that names the key if they are not
        integers of shape ``[*B, n_agents]`` in ``[0, n_actions)``."""
        action = tensordict.get(ACTION_KEY, None)
        if action is None:
            raise KeyError(f"missing action key {ACTION_KEY}")
        expected = (*self.batch_size, self.n_agents)
        if action.dtype.is_floating_point or action.dtype.is_complex or action.dtype == torch.bool:
            raise ValueError(
                f"{ACTION_KEY} must hold integer action indices in [0, {self.n_actions}), "
                f"got dtype {action.dtype}"
            )
        if tuple(action.shape) != expected:
            raise ValueError(
                f"{ACTION_KEY} must have shape {expected} (batch, agents), "
                f"got {tuple(action.shape)}"
            )
        # a // n is 0 exactly for a in [0, n): one op and one host sync per step.
        if self.validate_actions and bool(torch.floor_divide(action, self.n_actions).any()):
            low, high = torch.aminmax(action)
            raise ValueError(
                f"{ACTION_KEY} out of range: actions must lie in [0, {self.n_actions}), "
                f"got values in [{int(low)}, {int(high)}]"
            )
        return action

    # -- the step on plain tensors (see TensorStep) ----------------------------------------------
    def tensor_state(self) -> tuple[torch.Tensor, ...]:
        """The env's current state as :meth:`tensor_step` reads it (flat over the batch)."""
        raise NotImplementedError(f"{type(self).__name__} has no step on plain tensors")

    def set_tensor_state(self, state: tuple[torch.Tensor, ...]) -> None:
        """Make ``state`` (a :attr:`TensorStep.state`) the env's current state."""
        raise NotImplementedError(f"{type(self).__name__} has no step on plain tensors")

    def tensor_draws(self, steps: int, out: torch.Tensor | None = None) -> torch.Tensor | None:
        """The random draws of ``steps`` successive steps, ``[steps, ...]``, from the env's
        generator (None for a deterministic task), into ``out`` if given. On CPU they are
        bit for bit the draws that ``steps`` calls of ``env.step`` make one after the other."""
        if self._draws_per_step is None:
            return None
        return self._rand(steps, self._draws_per_step, self._n_envs, batch_dim=-1, out=out)

    def tensor_step(
        self,
        state: tuple[torch.Tensor, ...],
        action: torch.Tensor,
        draws: torch.Tensor | None,
    ) -> TensorStep:
        """One step from ``state`` with actions ``[n_envs, n_agents]`` (trusted: not
        range-checked) and one step's ``draws`` (a row of :meth:`tensor_draws`): the rules of
        ``env.step`` followed by TorchRL's ``maybe_reset`` of the envs that are done, as a pure
        function (no state changed, no generator used, no host sync)."""
        raise NotImplementedError(f"{type(self).__name__} has no step on plain tensors")

    def _joint_index(self, action: torch.Tensor) -> torch.Tensor:
        """Joint action ``[*B, n_agents]`` as one index, agent 0's action most significant."""
        joint = action[..., 0]
        for i in range(1, self.n_agents):
            joint = torch.add(action[..., i], joint, alpha=self.n_actions)
        return joint

    def _output(self, agents: dict, **root) -> TensorDict:
        """A TensorDict of the env's layout: ``agents`` entries under the "agents" group (batch
        ``[*B, n_agents]``), ``root`` entries (done flags) at the root."""
        group = TensorDict(agents, batch_size=(*self.batch_size, self.n_agents), device=self.device)
        return TensorDict({GROUP: group, **root}, batch_size=self.batch_size, device=self.device)

    def _reset_mask(self, tensordict: TensorDictBase | None) -> torch.Tensor | None:
        """The ``[*B]`` mask of envs to reset, or None for all of them."""
        if tensordict is None:
            return None
        mask = tensordict.get("_reset", None)
        if mask is None:
            return None
        return mask.reshape(self.batch_size)

    # -- flat-batch helpers (envs that keep their state as [n_envs, ...]) ----------------------
    @property
    def _n_envs(self) -> int:
        """Number of independent envs, ``prod(batch_size)`` (1 for ``batch_size=()``)."""
        return self.batch_size.numel()

    def _unflatten(self, tensor: torch.Tensor) -> torch.Tensor:
        """``[n_envs, ...]`` -> ``[*batch_size, ...]`` (a no-op for a 1-d batch)."""
        if len(self.batch_size) == 1:
            return tensor
        return tensor.reshape(*self.batch_size, *tensor.shape[1:])

    def _flat_output(self, agents: dict, **root) -> TensorDict:
        """:meth:`_output` from tensors laid out flat over the batch, ``[n_envs, ...]``."""
        if len(self.batch_size) != 1:
            agents = {k: self._unflatten(v) for k, v in agents.items()}
            root = {k: self._unflatten(v) for k, v in root.items()}
        return self._output(agents, **root)

    def _reset_output(self, agents: dict, *counts: str) -> TensorDict:
        """:meth:`_flat_output` of a reset: every done flag False, and each info-style count
        named in ``counts`` (see :meth:`_add_root_observation`) at zero."""
        flag = torch.zeros((self._n_envs, 1), dtype=torch.bool, device=self.device)
        zeros = {
            key: torch.zeros((self._n_envs, 1), dtype=torch.long, device=self.device)
            for key in counts
        }
        return self._flat_output(
            agents, done=flag, terminated=flag.clone(), truncated=flag.clone(), **zeros
        )

    def _add_root_observation(
        self, key: str, dtype: torch.dtype = torch.int64, shape: Sequence[int] = (1,)
    ) -> None:
        """Declare an info-style output at the root, ``[*batch_size, *shape]`` (e.g. a count of
        events this step), so that ``check_env_specs`` and collectors know it."""
        self.observation_spec[key] = Unbounded(
            shape=(*self.batch_size, *shape), dtype=dtype, device=self.device
        )
