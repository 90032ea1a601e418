"""The collaborative ball balancing task of the paper (Sec. V-A, after Taniguchi et al.).

Two robots hold a flat table at its two ends; each sets the height of its end, and together they
must keep a rolling ball at the centre. The ball obeys ``m x'' = -c x' + m g (h1 - h2) / l``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

from hysteretic_torchrl.envs.common import MultiAgentEnv, TensorStep
from hysteretic_torchrl.utils import hyperparameter, positive_int

STATE_KEY = "state"
INTEGRATORS = ("exact", "semi_implicit_euler")
# Paper eq. (8): r = 0.8 exp(-x^2 / 0.25^2) + 0.2 exp(-x'^2 / 0.25^2).
REWARD_WEIGHTS = (0.8, 0.2)
REWARD_WIDTH = 0.25


def _positive(name: str, value: float) -> float:
    return float(hyperparameter(name, value, 0.0, float("inf"), open_low=True, open_high=True))


def step_matrices(
    friction_rate: float, dt: float, integrator: str
) -> tuple[tuple[float, float], tuple[float, float]]:
    """One step of ``x'' = -k x' + u`` with ``u`` held for ``dt``: ``x1 = x + a_xv v + b_x u``,
    ``v1 = a_vv v + b_v u``; returns ``((a_xv, a_vv), (b_x, b_v))``.

    ``"exact"`` is the exact solution of the linear ODE under a zero-order hold (the robots'
    command is constant over the sampling period): no integration error at any ``dt``.
    ``"semi_implicit_euler"`` is ``v1 = v + dt (-k v + u)``, ``x1 = x + dt v1``.
    """
    k = friction_rate
    if integrator == "semi_implicit_euler":
        return (dt * (1 - k * dt), 1 - k * dt), (dt * dt, dt)
    if integrator != "exact":
        raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
    if k == 0.0:
        return (dt, 1.0), (dt * dt / 2, dt)
    decay = math.exp(-k * dt)
    gain = -math.expm1(-k * dt) / k  # (1 - e^{-k dt}) / k, accurate for small k dt
    return (gain, decay), ((dt - gain) / k, gain)


class BallBalancingEnv(MultiAgentEnv):
    """The paper's collaborative ball balancing task (Sec. V-A) as a batched TorchRL env.

    Agent ``i`` sets the height ``h_i`` of its end of the table to one of ``n_levels`` (15)
    values equally spaced on ``[-max_height, max_height]`` (action 0 is ``-max_height``, the
    middle action 7 is 0). Agent 0 holds the end at ``x = -l / 2`` (``h1``), agent 1 the end at
    ``x = +l / 2`` (``h2``): the ball at ``x`` with velocity ``x'`` follows paper eq. (7),
    ``m x'' = -c x' + m g (h1 - h2) / l`` (raising agent 0's end rolls it towards ``+x``),
    integrated over ``dt`` = 0.03 s with the heights held
    (``integrator="exact"``: the exact zero-order-hold solution of this linear ODE, see
    :func:`step_matrices`; ``"semi_implicit_euler"`` is the simpler alternative).

    A trial starts at ``initial_state`` ``(x, x') = (0.5, 0.1)``. It is *terminated* when the ball
    falls off the table, ``|x| > length / 2`` (interpretation: the table spans ``[-1, 1]``), and
    *truncated* after ``max_time`` (20 s), i.e. ``ceil(20 / 0.03) = 667`` steps (both flags can be
    set on the same step). Each step both agents receive paper eq. (8),
    ``0.8 exp(-x^2 / 0.25^2) + 0.2 exp(-x'^2 / 0.25^2)``, on the state reached.

    Observation: ``("agents", "observation")`` is the cell of the ``100 x 50`` state grid, the
    same for both agents: ``x`` on ``[-length / 2, length / 2]`` in ``n_position_bins`` (100) bins
    and ``x'`` on ``[-max_speed, max_speed]`` (interpretation: +-3, the paper gives no range) in
    ``n_velocity_bins`` (50) bins, both clipped at the ends; index ``x_bin * 50 + v_bin`` in
    ``[0, 5000)``. ``("agents", "features")`` is the continuous ``(x, x')`` for networks.

    Resets: ``"_reset"`` restarts the selected trials only, while the others go on (TorchRL's
    ``rollout`` and ``step_and_maybe_reset`` do this when trials end at different steps).
    ``reset`` also reads ``"state"`` ``[*B, 2]`` = ``(x, x')`` from its input tensordict when
    present, to start from a chosen state (the ball must be on the table, ``|x| <= length / 2``;
    else a ValueError and the env is left as it was). The current state is :attr:`state`.

    Args:
        mass: ``m`` (kg).
        gravity: ``g`` (m/s^2).
        length: ``l``, the table's length (m); the ball falls at ``|x| > l / 2``.
        friction: ``c``, the viscous friction coefficient.
        dt: sampling period (s).
        n_levels: number of height levels of each robot (actions).
        max_height: the heights span ``[-max_height, max_height]``.
        initial_state: ``(x, x')`` at the start of a trial.
        max_time: a trial is truncated after ``ceil(max_time / dt)`` steps.
        n_position_bins: bins of ``x`` in the state grid.
        n_velocity_bins: bins of ``x'`` in the state grid.
        max_speed: the velocity bins span ``[-max_speed, max_speed]``.
        integrator: ``"exact"`` or ``"semi_implicit_euler"``.
        batch_size: shape of the batch of independent trials.
        device: where tensors live.
        seed: seed of the env's generator (the task itself is deterministic).
        validate_actions: check that actions lie in range (see :class:`MultiAgentEnv`).

    Examples:
        >>> import torch
        >>> env = BallBalancingEnv(batch_size=(2,))
        >>> td = env.reset()
        >>> td["agents", "observation"]  # (0.5, 0.1): x bin 75, x' bin 25
        tensor([[3775, 3775],
                [3775, 3775]])
        >>> # Trial 0 keeps the table level; in trial 1 agent 0 lowers its end, agent 1 raises its.
        >>> td["agents", "action"] = torch.tensor([[7, 7], [0, 14]])
        >>> out = env.step(td)["next"]
        >>> out["agents", "features"][:, 0]  # (x, x') after 0.03 s
        tensor([[ 0.5030,  0.0999],
                [ 0.4986, -0.1940]])
        >>> out["agents", "reward"][:, :, 0]  # the same for both agents
        tensor([[0.1844, 0.1844],
                [0.1245, 0.1245]])
        >>> env.max_steps
        667
    """

    def __init__(
        self,
        mass: float = 0.5,
        gravity: float = 9.8,
        length: float = 2.0,
        friction: float = 0.01,
        dt: float = 0.03,
        n_levels: int = 15,
        max_height: float = 1.0,
        initial_state: Sequence[float] = (0.5, 0.1),
        max_time: float = 20.0,
        n_position_bins: int = 100,
        n_velocity_bins: int = 50,
        max_speed: float = 3.0,
        integrator: str = "exact",
        *,
        batch_size: Sequence[int] | torch.Size = (),
        device: torch.device | str | None = None,
        seed: int | None = None,
        validate_actions: bool = True,
    ) -> None:
        mass, length, dt = _positive("mass", mass), _positive("length", length), _positive("dt", dt)
        max_height, max_time = _positive("max_height", max_height), _positive("max_time", max_time)
        max_speed = _positive("max_speed", max_speed)
        gravity = float(
            hyperparameter(
                "gravity", gravity, float("-inf"), float("inf"), open_low=True, open_high=True
            )
        )
        friction = float(hyperparameter("friction", friction, 0.0, float("inf"), open_high=True))
        n_levels = positive_int("n_levels", n_levels)
        if n_levels < 2:
            raise ValueError(f"n_levels must be at least 2, got {n_levels}")
        nx = positive_int("n_position_bins", n_position_bins)
        nv = positive_int("n_velocity_bins", n_velocity_bins)
        (a_xv, a_vv), (b_x, b_v) = step_matrices(friction / mass, dt, integrator)
        super().__init__(
            n_agents=2,
            n_actions=n_levels,
            n_observations=nx * nv,
            n_features=2,
            batch_size=batch_size,
            device=device,
            seed=seed,
            validate_actions=validate_actions,
        )
        self.mass, self.gravity, self.length, self.friction, self.dt = (
            mass,
            gravity,
            length,
            friction,
            dt,
        )
        self.max_height, self.max_speed, self.integrator = max_height, max_speed, integrator
        self.half_length = length / 2
        self.n_position_bins, self.n_velocity_bins = nx, nv
        self.max_time = max_time
        self.max_steps = math.ceil(max_time / dt - 1e-9)  # 20 / 0.03 = 666.67 -> 667
        initial_state = self._checked_state(initial_state, "initial_state")
        if initial_state.shape != (2,):
            raise ValueError(
                f"initial_state must be one (x, x') pair, got {initial_state.tolist()}"
            )
        self.register_buffer("initial_state", initial_state)
        dev = self.device
        # u = g (h1 - h2) / l = kappa (a1 - a2): heights are -H + a 2H / (n_levels - 1).
        kappa = gravity / length * 2 * max_height / (n_levels - 1)
        # new [x, v] = [x, v] @ transition + (a1 - a2) * control (row vectors, one per trial).
        self.register_buffer("_transition", torch.tensor([[1.0, 0.0], [a_xv, a_vv]], device=dev))
        self.register_buffer("_control", torch.tensor([kappa * b_x, kappa * b_v], device=dev))
        w_x, w_v = REWARD_WEIGHTS
        self.register_buffer("_reward_weights", torch.tensor([[w_x, w_x], [w_v, w_v]], device=dev))
        # Grid cell: bins = clamp((state + (L/2, V)) * (nx / L, nv / 2V), 0, (nx - 1, nv - 1)).
        self.register_buffer(
            "_bin_scale", torch.tensor([nx / length, nv / (2 * max_speed)], device=dev)
        )
        self.register_buffer("_bin_offset", torch.tensor([nx / 2, nv / 2], device=dev))
        self.register_buffer("_bin_min", torch.zeros(2, device=dev))
        self.register_buffer("_bin_max", torch.tensor([nx - 1.0, nv - 1.0], device=dev))
        self.register_buffer("_bin_radix", torch.tensor([[nv, nv], [1, 1]], device=dev))
        n = self._n_envs
        self.register_buffer("_initial_observation", self._observation_index(initial_state[None]))
        self.register_buffer("_state", self.initial_state.expand(n, 2).clone())
        self.register_buffer("_steps", torch.zeros((n, 1), dtype=torch.long, device=dev))

    @property
    def state(self) -> torch.Tensor:
        """``[*B, 2]``: the current ``(x, x')`` of every trial."""
        return self._unflatten(self._state)

    @property
    def steps(self) -> torch.Tensor:
        """``[*B]``: steps taken in every trial since its reset."""
        return self._unflatten(self._steps[:, 0])

    def _checked_state(self, state, name: str = STATE_KEY) -> torch.Tensor:
        """``state`` ``[..., 2]`` as float32, refused unless it is real, finite and on the table."""
        state = torch.as_tensor(state, device=self.device)
        if state.dtype == torch.bool or state.dtype.is_complex:
            raise ValueError(f"{name!r} must hold real (x, x') values, got dtype {state.dtype}")
        state = state.to(torch.float32)
        if state.shape[-1:] != (2,):
            raise ValueError(
                f"{name!r} must end with a dim of 2, (x, x'), got shape {tuple(state.shape)}"
            )
        if not bool(torch.isfinite(state).all()):
            raise ValueError(f"{name!r} must be finite, got {state.tolist()}")
        if bool((state[..., 0].abs() > self.half_length).any()):
            raise ValueError(
                f"{name!r}: the ball must start on the table, |x| <= {self.half_length}, "
                f"got x in [{float(state[..., 0].min())}, {float(state[..., 0].max())}]"
            )
        return state

    def _observation_index(self, state: torch.Tensor) -> torch.Tensor:
        bins = torch.addcmul(self._bin_offset, state, self._bin_scale)
        bins = bins.clamp_(min=self._bin_min, max=self._bin_max).long()
        # bins @ [[nv, nv], [1, 1]] as the products it is (exact in integers): a matmul
        # would leave the compiled step to an extern call that Python has to make.
        index = bins[:, :1] * self._bin_radix[0] + bins[:, 1:] * self._bin_radix[1]
        return index  # [n, 2]: one index, once per agent

    def _observation(self, state: torch.Tensor) -> dict:
        return {
            "observation": self._observation_index(state),
            "features": torch.stack((state, state), 1),  # a copy: no aliasing of the state
        }

    def _set_state(self, state: torch.Tensor, steps: torch.Tensor) -> None:
        # Straight into the buffer dict: nn.Module.__setattr__ costs ~3 us per call per step.
        self._buffers["_state"] = state
        self._buffers["_steps"] = steps

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = self._reset_mask(tensordict)
        given = None if tensordict is None else tensordict.get(STATE_KEY, None)
        n = self._n_envs
        if given is None:
            start = self.initial_state.expand(n, 2)
        else:
            given = torch.as_tensor(given, device=self.device)
            if tuple(given.shape) != (*self.batch_size, 2):
                raise ValueError(
                    f"{STATE_KEY!r} must have shape {(*self.batch_size, 2)} (batch, (x, x')), "
                    f"got {tuple(given.shape)}"
                )
            given = given.reshape(n, 2)
            self._checked_state(given if mask is None else given[mask.reshape(-1)])
            start = given.to(torch.float32)  # checked above
        if mask is None:
            state = start.clone()
            steps = torch.zeros_like(self._steps)
        else:
            flat = mask.reshape(n, 1)
            state = torch.where(flat, start, self._state)
            steps = self._steps.masked_fill(flat, 0)
        self._set_state(state, steps)
        return self._reset_output(self._observation(state))

    def _dynamics(
        self, state: torch.Tensor, steps: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, ...]:
        """One step of the rules on plain tensors: the next ``(state, steps)``, the reward
        ``[n, 2]`` and the ``terminated`` / ``truncated`` flags ``[n, 1]``."""
        a0, a1 = action.unbind(1)
        # The level difference in integers: equal heights give exactly no force (a float
        # matmul over both actions leaves an FMA rounding residue).
        push = (a0 - a1).to(torch.float32).unsqueeze(-1) * self._control
        # addmm(push, state, transition) written out in the order CPU BLAS adds (the same
        # bits, tested): no extern matmul in the compiled step.
        state = (push + state[:, :1] * self._transition[0]) + state[:, 1:] * self._transition[1]
        steps = steps + 1
        terminated = state[:, :1].abs() > self.half_length
        truncated = steps >= self.max_steps
        # exp(-(s / 0.25)^2) per component, weighted 0.8 / 0.2: [n, 2], one column per agent.
        shaped = torch.addcmul(self._bin_min, state, state, value=-1.0 / REWARD_WIDTH**2).exp_()
        weights = self._reward_weights  # shaped @ weights, written out as above
        reward = shaped[:, :1] * weights[0] + shaped[:, 1:] * weights[1]
        return state, steps, reward, terminated, truncated

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._checked_action(tensordict).reshape(-1, 2)
        state, steps, reward, terminated, truncated = self._dynamics(
            self._state, self._steps, action
        )
        self._set_state(state, steps)
        return self._flat_output(
            {**self._observation(state), "reward": reward.unsqueeze(-1)},
            done=terminated | truncated,
            terminated=terminated,
            truncated=truncated,
        )

    # -- the step on plain tensors (see TensorStep) ----------------------------------------------
    def tensor_state(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(state, steps)``: ``(x, x')`` ``[n_envs, 2]`` and the steps of the trial so far
        ``[n_envs, 1]``."""
        return self._state, self._steps

    def set_tensor_state(self, state: tuple[torch.Tensor, torch.Tensor]) -> None:
        self._set_state(*state)

    def tensor_step(
        self,
        state: tuple[torch.Tensor, torch.Tensor],
        action: torch.Tensor,
        draws: torch.Tensor | None = None,
    ) -> TensorStep:
        """:meth:`_step` then the reset of the trials that ended to :attr:`initial_state`, on
        plain tensors (no features)."""
        state, steps, reward, terminated, truncated = self._dynamics(*state, action)
        next_observation = self._observation_index(state)
        done = terminated | truncated
        state = torch.where(done, self.initial_state, state)
        steps = steps.masked_fill(done, 0)
        observation = torch.where(done, self._initial_observation, next_observation)
        return TensorStep(
            (state, steps),
            observation,
            next_observation,
            reward,
            terminated.squeeze(-1),
            done.squeeze(-1),
            {},
        )
