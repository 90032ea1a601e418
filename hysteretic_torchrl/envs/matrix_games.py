"""Fully cooperative repeated matrix games (paper Sec. III, Table I).

One state; every agent picks an action; all agents receive the payoff of the joint action. A
stochastic game gives each cell a discrete distribution over payoffs (Kapetanakis & Kudenko, 2002).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

from hysteretic_torchrl.envs.common import MultiAgentEnv, TensorStep
from hysteretic_torchrl.utils import positive_int

CLIMBING = ((11.0, -30.0, 0.0), (-30.0, 7.0, 6.0), (0.0, 0.0, 5.0))

# Each cell: two equally likely payoffs whose mean is the deterministic Climbing payoff.
PARTIALLY_STOCHASTIC_CLIMBING = (
    ((11.0, 11.0), (-30.0, -30.0), (0.0, 0.0)),
    ((-30.0, -30.0), (14.0, 0.0), (6.0, 6.0)),
    ((0.0, 0.0), (0.0, 0.0), (5.0, 5.0)),
)
STOCHASTIC_CLIMBING = (
    ((10.0, 12.0), (5.0, -65.0), (8.0, -8.0)),
    ((5.0, -65.0), (14.0, 0.0), (12.0, 0.0)),
    ((5.0, -5.0), (5.0, -5.0), (10.0, 0.0)),
)


def penalty_payoff(k: float = -100.0) -> torch.Tensor:
    """The Penalty game of Table I: optima (a, a) and (c, c), mis-coordination penalty ``k``."""
    return torch.tensor([[10.0, 0.0, k], [0.0, 2.0, 0.0], [k, 0.0, 10.0]])


def _as_payoff(payoff) -> torch.Tensor:
    if isinstance(payoff, torch.Tensor):
        tensor = payoff
    else:
        try:
            tensor = torch.as_tensor(payoff)
        except (TypeError, ValueError, RuntimeError) as err:
            raise TypeError(f"payoff must be a real tensor, got {type(payoff).__name__}") from err
    if tensor.dtype == torch.bool or tensor.dtype.is_complex:
        raise TypeError(f"payoff must be a real tensor, got dtype {tensor.dtype}")
    tensor = tensor.to(torch.float32)
    if not bool(torch.isfinite(tensor).all()):
        raise ValueError("payoff must be finite")
    return tensor


class MatrixGameEnv(MultiAgentEnv):
    """A batched, fully cooperative n-player matrix game as a TorchRL env.

    Each step is one play of the game: every agent chooses one of ``n_actions`` actions and every
    agent receives the payoff of the joint action in ``("agents", "reward")``. The observation is
    the single state, index 0 (``("agents", "features")`` is a constant 1 for networks). A trial
    never terminates; with ``max_plays`` it is truncated after that many plays (or wrap the env in
    TorchRL's ``StepCounter``).

    Args:
        payoff: payoff tensor. Deterministic game: shape ``(A,) * n_agents`` (rows are agent 0's
            actions). Stochastic game: shape ``(A,) * n_agents + (K,)``, the K possible payoffs of
            each cell, drawn with ``probabilities``. Defaults to the Climbing game. With
            ``n_agents`` given, leading dims ``G`` stack several games of one shape: ``G`` must
            be a prefix of ``batch_size`` (see :meth:`stack`).
        probabilities: for a stochastic game, the probability of each of the K payoffs, of shape
            ``(K,)`` or of the payoff's shape; ``None`` for a deterministic game.
        n_agents: number of players; inferred from the payoff's rank when ``None``.
        max_plays: truncate each trial after this many plays; ``None`` never truncates.
        batch_size: shape of the batch of independent trials.
        device: where tensors live.
        seed: seed of the env's generator (payoff draws).
        validate_actions: check that actions lie in range (see :class:`MultiAgentEnv`).

    Examples:
        >>> import torch
        >>> env = MatrixGameEnv.climbing(batch_size=(4,), seed=0)
        >>> td = env.reset()
        >>> td["agents", "action"] = torch.tensor([[0, 0], [0, 1], [1, 1], [2, 2]])
        >>> env.step(td)["next", "agents", "reward"].squeeze(-1)
        tensor([[ 11.,  11.],
                [-30., -30.],
                [  7.,   7.],
                [  5.,   5.]])
        >>> env.optimal_joint_actions
        tensor([[0, 0]])
        >>> env.is_optimal(torch.tensor([[0, 0], [2, 2]]))
        tensor([ True, False])
    """

    def __init__(
        self,
        payoff=None,
        probabilities=None,
        *,
        n_agents: int | None = None,
        max_plays: int | None = None,
        batch_size: Sequence[int] | torch.Size = (),
        device: torch.device | str | None = None,
        seed: int | None = None,
        validate_actions: bool = True,
    ) -> None:
        payoff = _as_payoff(CLIMBING if payoff is None else payoff)
        stochastic = probabilities is not None
        outcome_dims = int(stochastic)
        if n_agents is None:
            n_agents = payoff.ndim - outcome_dims
        n_agents = positive_int("n_agents", n_agents)
        batch_size = torch.Size(batch_size)
        n_game_dims = payoff.ndim - n_agents - outcome_dims
        game_shape = payoff.shape[: max(n_game_dims, 0)]
        if n_game_dims < 0 or game_shape != batch_size[:n_game_dims]:
            kind = (
                "stochastic (one dim per agent, then one for outcomes)"
                if stochastic
                else ("deterministic (one dim per agent)")
            )
            raise ValueError(
                f"payoff of a {kind} {n_agents}-player game must have rank "
                f"{n_agents + outcome_dims} (after game dims that prefix batch_size "
                f"{tuple(batch_size)}), got shape {tuple(payoff.shape)}"
            )
        action_dims = payoff.shape[n_game_dims : n_game_dims + n_agents]
        if len(set(action_dims)) != 1:
            raise ValueError(
                f"every player needs the same number of actions, got payoff shape "
                f"{tuple(payoff.shape)}"
            )
        if not stochastic:
            payoff = payoff.unsqueeze(-1)
            probabilities = torch.ones(1)
        probabilities = _as_payoff(probabilities)
        if probabilities.shape not in (payoff.shape[-1:], payoff.shape):
            raise ValueError(
                f"probabilities must have shape {tuple(payoff.shape[-1:])} or the payoff's shape "
                f"{tuple(payoff.shape)}, got {tuple(probabilities.shape)}"
            )
        probabilities = probabilities.expand_as(payoff)
        if bool((probabilities < 0).any()) or not torch.allclose(
            probabilities.sum(-1), torch.ones(()), atol=1e-5
        ):
            raise ValueError("probabilities must be non-negative and sum to 1 over the outcomes")
        if max_plays is not None:
            max_plays = positive_int("max_plays", max_plays)
        super().__init__(
            n_agents=n_agents,
            n_actions=action_dims[0],
            n_observations=1,
            n_features=1,
            batch_size=batch_size,
            device=device,
            seed=seed,
            validate_actions=validate_actions,
        )
        self.max_plays = max_plays
        self.stochastic = stochastic and payoff.shape[-1] > 1
        dev = self.device
        self.register_buffer("payoff", payoff.to(dev))
        self.register_buffer("probabilities", probabilities.contiguous().to(dev))
        # All games' cells in one flat list; a trial of game g plays cells g * n_cells + joint.
        n_games, n_cells = game_shape.numel(), self.n_actions**n_agents
        self.register_buffer("_outcomes", payoff.reshape(n_games * n_cells, -1).to(dev))
        self.register_buffer("_payoffs", self._outcomes[:, 0].contiguous())
        self.register_buffer(
            "_cdf", probabilities.reshape(n_games * n_cells, -1).cumsum(-1).to(dev)
        )
        offset = (torch.arange(n_games, device=dev) * n_cells).reshape(
            (*game_shape, *(1,) * (len(batch_size) - n_game_dims))
        )
        self._stacked = n_games > 1
        self.register_buffer("_game_offset", offset)
        # Whether each cell of each game is optimal in expectation.
        mean = (payoff * probabilities).sum(-1).reshape(n_games, n_cells)
        optimal = mean == mean.amax(-1, keepdim=True)
        self.register_buffer("_optimal_cells", optimal.reshape(-1).to(dev))
        self.register_buffer("_plays", torch.zeros(self.batch_size, dtype=torch.int64, device=dev))

    @classmethod
    def stack(cls, games: Sequence[MatrixGameEnv], **kwargs) -> MatrixGameEnv:
        """One env playing several games of one shape side by side: trial ``b`` plays game
        ``b[0]``, so ``batch_size`` starts with ``len(games)``.

        Examples:
            >>> import torch
            >>> env = MatrixGameEnv.stack(
            ...     [MatrixGameEnv.climbing(), MatrixGameEnv.penalty()], batch_size=(2, 5))
            >>> env.is_optimal(torch.tensor([[0, 0], [2, 2]])[:, None].expand(2, 5, 2))[:, 0]
            tensor([True, True])
        """
        if not games:
            raise ValueError("stack needs at least one game")
        payoff = torch.stack([g.payoff for g in games])
        probabilities = torch.stack([g.probabilities for g in games])
        return cls(payoff, probabilities, n_agents=games[0].n_agents, **kwargs)

    def batch_rows(self, dim: int, start: int, stop: int) -> MatrixGameEnv:
        """Batch rows ``[start, stop)`` of batch dim ``dim`` as an env of their own: the same
        games (those of the rows, where ``dim`` is a game dim), plays limit and checks, its
        own state and generator (a team stepped in parts gives each part its rows' draws and
        state: :mod:`~hysteretic_torchrl.engine.split`).

        Examples:
            >>> env = MatrixGameEnv.stack(
            ...     [MatrixGameEnv.climbing(), MatrixGameEnv.penalty()], batch_size=(2, 5))
            >>> part = env.batch_rows(0, 1, 2)
            >>> part.batch_size, torch.equal(part.payoff[0], env.payoff[1])
            (torch.Size([1, 5]), True)
        """
        size = list(self.batch_size)
        if not (0 <= dim < len(size) and 0 <= start < stop <= size[dim]):
            raise ValueError(
                f"MatrixGameEnv(batch_size={tuple(size)}): no rows {start}:{stop} of batch "
                f"dim {dim}"
            )
        size[dim] = stop - start
        payoff, probabilities = self.payoff, self.probabilities
        if dim < payoff.ndim - self.n_agents - 1:  # a game dim: the rows' games
            payoff = payoff.narrow(dim, start, stop - start)
            probabilities = probabilities.narrow(dim, start, stop - start)
        return MatrixGameEnv(
            payoff,
            probabilities,
            n_agents=self.n_agents,
            max_plays=self.max_plays,
            batch_size=size,
            device=self.device,
            validate_actions=self.validate_actions,
        )

    # -- the built-in games of the paper -------------------------------------------------------
    @classmethod
    def climbing(cls, **kwargs) -> MatrixGameEnv:
        """The Climbing game (Table I): optimum (a, a), heavy penalties around it."""
        return cls(CLIMBING, **kwargs)

    @classmethod
    def penalty(cls, k: float = -100.0, **kwargs) -> MatrixGameEnv:
        """The Penalty game (Table I) with mis-coordination penalty ``k``."""
        return cls(penalty_payoff(k), **kwargs)

    @classmethod
    def partially_stochastic_climbing(cls, **kwargs) -> MatrixGameEnv:
        """Climbing with (b, b) paying 14 or 0 with probability 1/2 each."""
        return cls(PARTIALLY_STOCHASTIC_CLIMBING, torch.tensor([0.5, 0.5]), **kwargs)

    @classmethod
    def stochastic_climbing(cls, **kwargs) -> MatrixGameEnv:
        """Fully stochastic Climbing: every cell pays one of two values with probability 1/2."""
        return cls(STOCHASTIC_CLIMBING, torch.tensor([0.5, 0.5]), **kwargs)

    @property
    def expected_payoff(self) -> torch.Tensor:
        """Mean payoff of every joint action, shape ``(*G, A, ..., A)``."""
        return (self.payoff * self.probabilities).sum(-1)

    @property
    def optimal_joint_actions(self) -> torch.Tensor:
        """The joint actions of highest expected payoff, shape ``[n_optima, n_agents]`` (for
        stacked games the leading columns index the game)."""
        mean = self.expected_payoff.flatten(-self.n_agents)
        best = mean.amax(-1, keepdim=True)
        return torch.nonzero((mean == best).view(self.expected_payoff.shape))

    def is_optimal(self, action: torch.Tensor) -> torch.Tensor:
        """Whether each joint action ``[*batch, n_agents]`` is optimal (in expectation) in its
        trial's game."""
        return self._optimal_cells.take(self._cell(action))

    def _cell(self, action: torch.Tensor) -> torch.Tensor:
        cell = self._joint_index(action)
        return cell + self._game_offset if self._stacked else cell

    def _payoff(self, cell: torch.Tensor, u: torch.Tensor | None) -> torch.Tensor:
        """The payoff of each trial's cell ``[*B]``; ``u`` ``[*B, 1]``: the uniform draws of a
        stochastic game's outcomes."""
        if not self.stochastic:
            return self._payoffs.take(cell)
        outcome = torch.searchsorted(self._cdf[cell], u, right=True)
        outcome = outcome.clamp(max=self._cdf.shape[-1] - 1)
        return self._outcomes[cell].gather(-1, outcome).squeeze(-1)

    # -- TorchRL hooks -------------------------------------------------------------------------
    def _observation(self) -> dict:
        shape = (*self.batch_size, self.n_agents)
        return {
            "observation": torch.zeros(shape, dtype=torch.int64, device=self.device),
            "features": torch.ones((*shape, 1), device=self.device),
        }

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = self._reset_mask(tensordict)
        if mask is None:
            self._plays.zero_()
        else:
            self._plays.masked_fill_(mask, 0)
        flag = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        return self._output(
            self._observation(), done=flag, terminated=flag.clone(), truncated=flag.clone()
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._checked_action(tensordict)
        u = self._rand(*self.batch_size, 1, batch_dim=0) if self.stochastic else None
        payoff = self._payoff(self._cell(action), u)
        reward = payoff[..., None, None].expand(*self.batch_size, self.n_agents, 1)
        terminated = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        if self.max_plays is None:
            truncated = terminated.clone()
        else:
            self._plays += 1
            truncated = (self._plays >= self.max_plays).unsqueeze(-1)
        return self._output(
            {**self._observation(), "reward": reward.clone()},
            done=truncated.clone(),
            terminated=terminated,
            truncated=truncated,
        )

    # -- the step on plain tensors -------------------------------------------------------------
    @property
    def _draws_per_step(self) -> int | None:
        return 1 if self.stochastic else None

    def tensor_state(self) -> tuple[torch.Tensor]:
        """``(plays,)``: the plays of each trial so far, ``[n_envs]``."""
        return (self._plays.reshape(-1),)

    def set_tensor_state(self, state: tuple[torch.Tensor]) -> None:
        self._plays.copy_(state[0].view(self.batch_size))

    def tensor_step(
        self, state: tuple[torch.Tensor], action: torch.Tensor, draws: torch.Tensor | None
    ) -> TensorStep:
        """:meth:`_step` (then the reset of the trials truncated by ``max_plays``) on plain
        tensors; ``info["optimal"]``: whether the joint action played is optimal."""
        cell = self._cell(self._unflatten(action))
        u = None if draws is None else draws.reshape(*self.batch_size, 1)
        payoff = self._payoff(cell, u).reshape(-1, 1)
        reward = payoff.expand(-1, self.n_agents)
        observation = torch.zeros_like(action)
        info = {"optimal": self._optimal_cells.take(cell).reshape(-1)}
        if self.max_plays is None:
            return TensorStep(state, observation, observation, reward, None, None, info)
        plays = state[0] + 1
        done = plays >= self.max_plays
        plays = torch.where(done, 0, plays)
        return TensorStep((plays,), observation, observation, reward, None, done, info)
