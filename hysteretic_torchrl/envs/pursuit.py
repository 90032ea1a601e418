"""The two-predator pursuit domain of the paper (Sec. V-B, after Kok & Vlassis).

Two predators on a 10 x 10 torus must capture a randomly moving prey together: one steps onto the
prey while the other, beside it, stays for support. Every rule the paper leaves open is fixed and
written down in :class:`PursuitEnv`; the torus conventions are those of
:mod:`hysteretic_torchrl.envs.grid`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

from hysteretic_torchrl.envs.common import MultiAgentEnv, TensorStep
from hysteretic_torchrl.envs.grid import (
    DIRECTION_COLUMNS,
    N_ACTIONS,
    STAY,
    TorusGrid,
    check_positions,
    distinct_tuple_count,
    distinct_tuple_from_index,
    distinct_tuple_index,
    kth_free_direction,
    shared_cells,
)
from hysteretic_torchrl.envs.rules import BOTH_ONTO_PREY
from hysteretic_torchrl.utils import hyperparameter, positive_int

# What the predators' joint move led to, in order of precedence (one event per step).
NO_EVENT, CAPTURE, UNSUPPORTED, COLLISION = range(4)
EVENT_NAMES = ("none", "capture", "unsupported", "collision")
# What both predators stepping onto the prey at once is (PursuitEnv, rule 3).
POSITIONS_KEY = "positions"
CAPTURES_KEY = "captures"
# Columns of the step's uniform draws (see PursuitEnv, "Randomness").
_PREY_STAY = 3
_DRAWS = 5
# Prey tables: 12 direction columns, then one "stay" column.
_PREY_WIDTH = DIRECTION_COLUMNS + 1


def resolve_predator_moves(
    grid: TorusGrid,
    offsets: torch.Tensor,
    actions: torch.Tensor,
    pile_up_is_collision: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The predators' half of a pursuit step, for any number ``P`` of predators.

    Args:
        grid: the torus.
        offsets: ``[..., P]`` the predators' offsets from the prey (distinct, non-zero), before
            the move: the state the predators chose their actions in.
        actions: ``[..., P]`` their actions.
        pile_up_is_collision: two or more predators stepping onto the prey at once end in one
            cell: a :data:`COLLISION` (True) rather than :data:`UNSUPPORTED` (False).

    Returns:
        ``(event, targets)``: the event code ``[...]`` (:data:`CAPTURE` if exactly one predator
        steps onto the prey while at least one other, adjacent to it, stays; else
        :data:`UNSUPPORTED` if any predator steps onto the prey; else :data:`COLLISION` if two
        predators end in one cell; else :data:`NO_EVENT`) and the cells ``[..., P]`` the
        predators move to (as offsets from the prey's unmoved cell).
    """
    targets = grid.move(offsets, actions)
    onto = targets == 0
    support = (actions == STAY) & grid.adjacent(offsets)
    movers = onto.sum(-1)
    capture = (movers == 1) & support.any(-1)
    unsupported = (movers > 0) & ~capture
    if pile_up_is_collision:
        unsupported &= movers < 2
    collision = shared_cells(targets).any(-1)
    event = torch.where(collision, COLLISION, NO_EVENT)
    event = torch.where(unsupported, UNSUPPORTED, event)
    return torch.where(capture, CAPTURE, event), targets


class PursuitEnv(MultiAgentEnv):
    """The paper's pursuit domain (Sec. V-B) as a batched TorchRL env.

    Two predators (the agents) and one prey on a ``grid_size x grid_size`` torus; each step both
    predators choose at once among north, south, east, west and stay (0..4, see
    :mod:`~hysteretic_torchrl.envs.grid`). The task never ends (no termination, no truncation): the
    paper counts captures over millions of steps; wrap the env in TorchRL's ``StepCounter`` for
    episodes.

    Rules, in the order a step applies them (the paper leaves the order and the edge cases open;
    these are our choices):

    1. Both predators move at once. "Adjacent" means the 4-neighbourhood (side by side, as in
       Fig. 3b). Moving into the prey's cell is the only way to capture, and it is judged on the
       state the predators observed: the prey has not moved yet.
    2. Capture: both predators are adjacent to the prey, one steps onto it and the other stays.
       Every predator gets ``capture_reward`` (37.5); predators and prey are re-placed at random
       distinct cells and the prey does not move this step.
    3. Unsupported move: a predator steps onto the prey without that support (the other moved,
       or was not adjacent, or both stepped onto the prey at once: then there is no supporter,
       and this rule wins over the collision). Every predator gets ``unsupported_reward`` (-25);
       both predators are moved to random distinct cells other than the prey's.
    4. Collision: the two predators end their moves in one cell. Every predator gets
       ``collision_reward`` (-10) and both are moved to random distinct cells other than the
       prey's. Two predators swapping cells pass through each other: no collision.
    5. Unless it was captured, the prey then moves: it stays with probability
       ``prey_stay_probability`` (0.2), else it steps to one of its free neighbours, uniformly, on
       the predators' cells after steps 1-4. It never steps onto a predator, and it stays when
       all four neighbours are taken.

    One event per step, with precedence capture > unsupported > collision; the reward is the
    same for both agents (the task is fully cooperative). After every step the three entities
    occupy three distinct cells.

    Observation (per agent, agent-centric): ``("agents", "observation")`` is the index of the
    ordered pair ``(d_self, d_other)`` of the predators' offsets from the prey (self first). An
    offset is one of the ``N - 1 = 99`` non-zero cells of the torus seen with the prey at
    ``(0, 0)`` (``((row - row_prey) % size) * size + (col - col_prey) % size``), and the other's
    one of the remaining 98: index ``(d_self - 1) * (N - 2) + (d_other - 1 - (d_other > d_self))``
    in ``[0, 9702)`` (:func:`~hysteretic_torchrl.envs.grid.distinct_tuple_index`).
    ``("agents", "features")`` is, for networks, ``(row_self, col_self, row_other, col_other)``
    of those offsets taken the shortest way round, divided by ``grid_size / 2`` (so in [-1, 1)).
    ``"captures"`` ``[*B, 1]`` (int64, at the root of the output; ``("next", "captures")`` after a
    step) is 1 where a capture happened this step: its sum over 1000 steps is the paper's
    captures per 1000 steps.

    Explicit placement: ``reset`` reads ``"positions"`` ``[*B, 3, 2]`` (int, ``(row, col)``:
    predator 0, predator 1, then the prey) from its input tensordict when present (only the
    envs selected by ``"_reset"``, if given). Two entities on one cell or a position off the grid
    raise a ValueError and leave the env as it was. The current placement is :attr:`positions`.

    Implementation: the torus is translation invariant, so the state is the agent-0 index above
    plus the prey's cell. Each of the ``9702 x 25`` (state, joint action) pairs has one outcome
    of steps 1-4, and each of the ``9702 x 13`` (state, prey draw or "stay") pairs one outcome of
    step 5: both are tabulated at construction by running the vectorised rules
    (:func:`resolve_predator_moves`, :func:`~hysteretic_torchrl.envs.grid.kth_free_direction`)
    over all of them, so a step is a handful of table lookups with no Python branch on values
    and no host sync. The tables take ~470 bytes per state: 4.5 MB for the 10 x 10 grid, 74 MB
    for 20 x 20 (they grow as ``grid_size**4``).

    Randomness: each step draws ``u = rand(5, n_envs)`` from the env's generator: ``u[0], u[1]``
    place the two predators after an event (the ``floor(u0 * (N - 1))``-th and
    ``floor(u1 * (N - 2))``-th free cells in increasing offset order from the prey, i.e. a
    uniform state index ``r0 * (N - 2) + r1``), ``u[2]`` picks the prey's free neighbour
    (column ``floor(12 * u2)``, see :func:`~hysteretic_torchrl.envs.grid.kth_free_direction`),
    ``u[3] < prey_stay_probability`` makes it stay, and ``u[4]`` places the prey after a
    capture (cell ``floor(N * u4)``). A random reset draws ``rand(n_envs, 3)`` the same way.

    Args:
        grid_size: side of the torus (at least 3).
        n_predators: number of predators; only 2 is supported (the 99 x 98 state index and the
            capture rule of the paper are the two-predator ones; see
            :func:`resolve_predator_moves` for the rules with more).
        capture_reward: reward of every predator on a capture.
        collision_reward: reward of every predator when two end in one cell.
        unsupported_reward: reward of every predator when one steps onto the prey unsupported.
        prey_stay_probability: probability that the prey stays put when it moves.
        both_onto_prey: ``"unsupported"`` (rule 3 as above) or ``"collision"``: both predators
            stepping onto the prey end in one cell, a collision (rule 4, -10) instead.
        batch_size: shape of the batch of independent envs.
        device: where tensors live.
        seed: seed of the env's generator.
        validate_actions: check that actions lie in range (see :class:`MultiAgentEnv`).

    Examples:
        >>> import torch
        >>> env = PursuitEnv(batch_size=(1,), seed=0)
        >>> # Fig. 3b: predator 0 north of the prey, predator 1 east of it.
        >>> td = env.reset(env.reset().set("positions", torch.tensor([[[3, 4], [4, 5], [4, 4]]])))
        >>> td["agents", "action"] = torch.tensor([[1, 4]])  # 0 steps south onto it, 1 stays
        >>> out = env.step(td)["next"]
        >>> out["agents", "reward"].squeeze(-1), out["captures"]
        (tensor([[37.5000, 37.5000]]), tensor([[1]]))
        >>> env.observation_spec["agents", "observation"].n
        9702
    """

    _draws_per_step = _DRAWS

    def __init__(
        self,
        grid_size: int = 10,
        n_predators: int = 2,
        capture_reward: float = 37.5,
        collision_reward: float = -10.0,
        unsupported_reward: float = -25.0,
        prey_stay_probability: float = 0.2,
        both_onto_prey: str = "unsupported",
        *,
        batch_size: Sequence[int] | torch.Size = (),
        device: torch.device | str | None = None,
        seed: int | None = None,
        validate_actions: bool = True,
    ) -> None:
        if both_onto_prey not in BOTH_ONTO_PREY:
            raise ValueError(
                f"both_onto_prey must be one of {BOTH_ONTO_PREY}, got {both_onto_prey!r}"
            )
        grid_size = positive_int("grid_size", grid_size)
        if positive_int("n_predators", n_predators) != 2:
            raise ValueError(
                f"PursuitEnv supports n_predators=2 only (the paper's 99 x 98 relative-position "
                f"state index is a two-predator one), got {n_predators}"
            )
        rewards = {
            "capture_reward": capture_reward,
            "collision_reward": collision_reward,
            "unsupported_reward": unsupported_reward,
        }
        for name, value in rewards.items():
            hyperparameter(name, value, float("-inf"), float("inf"), open_low=True, open_high=True)
        stay = hyperparameter("prey_stay_probability", prey_stay_probability, 0.0, 1.0)
        grid = TorusGrid(grid_size)  # validates grid_size >= 3
        n_cells = grid.n_cells
        n_states = distinct_tuple_count(n_cells - 1, 2)
        super().__init__(
            n_agents=2,
            n_actions=N_ACTIONS,
            n_observations=n_states,
            n_features=4,
            batch_size=batch_size,
            device=device,
            seed=seed,
            validate_actions=validate_actions,
        )
        self._add_root_observation(CAPTURES_KEY, torch.int64)
        dev = self.device
        self.grid = grid.to(dev)
        self.grid_size, self.n_cells, self.n_predators = grid_size, n_cells, 2
        self.capture_reward = float(capture_reward)
        self.collision_reward = float(collision_reward)
        self.unsupported_reward = float(unsupported_reward)
        self.prey_stay_probability = float(stay)
        self.both_onto_prey = both_onto_prey
        self._build_tables(n_states)
        n_envs = self._n_envs
        self.register_buffer("_pair", torch.zeros(n_envs, dtype=torch.long, device=dev))
        self.register_buffer("_prey", torch.zeros(n_envs, dtype=torch.long, device=dev))

    # -- tables ------------------------------------------------------------------------------
    def _build_tables(self, n_states: int) -> None:
        """Tabulate the rules over every state (see the class docstring, "Implementation")."""
        grid, dev, n = self.grid, self.device, self.n_cells
        pairs = torch.arange(n_states, device=dev)
        offsets = self._offsets_of(pairs)  # [S, 2]
        # Joint action j = 5 * a0 + a1 (agent 0 most significant, as _joint_index).
        joint = torch.arange(N_ACTIONS**2, device=dev)
        actions = torch.stack((joint // N_ACTIONS, joint % N_ACTIONS), -1)
        event, targets = resolve_predator_moves(
            grid, offsets[:, None, :], actions[None], self.both_onto_prey == "collision"
        )
        quiet = event == NO_EVENT  # targets are then distinct and non-zero: a valid pair
        moved = self._pair_of(torch.where(quiet[..., None], targets, offsets[:, None, :]))
        columns = torch.arange(DIRECTION_COLUMNS, device=dev)
        free = ~grid.blocked_directions(offsets)  # [S, 4]
        direction = kth_free_direction(free[:, None, :], columns[None, :])  # [S, 12]
        direction = torch.cat((direction, torch.full_like(direction[:, :1], STAY)), -1)
        # The prey stepping one way is both predators' offsets stepping the other way.
        opposite = grid.opposite_table[direction]
        prey_next = self._pair_of(grid.move(offsets[:, None, :], opposite[..., None]))
        swapped = self._pair_of(offsets.flip(-1))
        signed = grid.signed_offset(offsets).to(torch.float32) / (self.grid_size / 2)  # [S,2,2]
        features = torch.stack((signed.flatten(-2), signed.flip(-2).flatten(-2)), -2)
        reward = torch.tensor(
            [0.0, self.capture_reward, self.unsupported_reward, self.collision_reward], device=dev
        )
        # Narrow dtypes where the value is not itself an index (smaller tables, fewer cache misses).
        self.register_buffer("_event_table", event.reshape(-1).to(torch.int32))
        self.register_buffer("_moved_table", moved.reshape(-1))
        self.register_buffer("_prey_direction_table", direction.reshape(-1).to(torch.int8))
        self.register_buffer("_prey_next_table", prey_next.reshape(-1))
        self.register_buffer("_observation_table", torch.stack((pairs, swapped), -1))
        self.register_buffer("_features_table", features)  # [S, 2 agents, 4]
        self.register_buffer("_reward_table", reward[:, None].expand(4, 2).contiguous())
        self.register_buffer("_placement_bounds", torch.tensor([n - 1.0, n - 2.0], device=dev))
        # Scale of the step's uniforms (see the class docstring, "Randomness").
        self.register_buffer(
            "_draw_scale",
            torch.tensor([[n - 1.0], [n - 2.0], [DIRECTION_COLUMNS], [1.0], [n]], device=dev),
        )

    def _offsets_of(self, pair: torch.Tensor) -> torch.Tensor:
        """Agent-0 state index -> the predators' offsets ``[..., 2]`` from the prey."""
        return distinct_tuple_from_index(pair, self.n_cells - 1, 2) + 1

    def _pair_of(self, offsets: torch.Tensor) -> torch.Tensor:
        """The predators' offsets ``[..., 2]`` (distinct, non-zero) -> agent-0 state index."""
        return distinct_tuple_index(offsets - 1, self.n_cells - 1)

    # -- state -------------------------------------------------------------------------------
    @property
    def positions(self) -> torch.Tensor:
        """``[*B, 3, 2]`` ``(row, col)`` of predator 0, predator 1 and the prey."""
        offsets = self._offsets_of(self._pair)
        cells = torch.cat(
            (self.grid.translate(self._prey[:, None], offsets), self._prey[:, None]), -1
        )
        return self._unflatten(self.grid.position(cells))

    def _set_state(self, pair: torch.Tensor, prey: torch.Tensor) -> None:
        # Straight into the buffer dict: nn.Module.__setattr__ costs ~3 us per call per step.
        self._buffers["_pair"] = pair
        self._buffers["_prey"] = prey

    def _placement(self, positions, mask: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Checked explicit placement -> (pair, prey cell), flat over the batch."""
        cells = check_positions(
            torch.as_tensor(positions, device=self.device),
            batch_size=self.batch_size,
            size=self.grid_size,
            entities=("predator 0", "predator 1", "prey"),
            mask=mask,
            key=POSITIONS_KEY,
        )
        prey = cells[:, -1]
        return self._pair_of(self.grid.offset(prey[:, None], cells[:, :-1])), prey

    def _random_pair(self, u: torch.Tensor) -> torch.Tensor:
        """A uniform state index from two uniforms ``[..., 2]``: the predators at uniformly drawn
        distinct cells off the prey's (the pair index is ``r0 * (N - 2) + r1``)."""
        ranks = (u * self._placement_bounds).long()
        return torch.add(ranks[..., 1], ranks[..., 0], alpha=self.n_cells - 2)

    # -- the step on plain tensors (see TensorStep) ----------------------------------------------
    def tensor_state(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(pair, prey)``: agent 0's state index and the prey's flat cell, ``[n_envs]``."""
        return self._pair, self._prey

    def set_tensor_state(self, state: tuple[torch.Tensor, torch.Tensor]) -> None:
        self._set_state(*state)

    def tensor_step(
        self, state: tuple[torch.Tensor, torch.Tensor], action: torch.Tensor, draws: torch.Tensor
    ) -> TensorStep:
        """:meth:`_step` on plain tensors (no features); ``info["captures"]`` is bool."""
        pair, prey, event, capture = self._transition(*state, action, draws)
        observation = self._observation_table.index_select(0, pair)
        reward = self._reward_table.index_select(0, event)
        return TensorStep(
            (pair, prey), observation, observation, reward, None, None, {CAPTURES_KEY: capture}
        )

    # -- TorchRL hooks -------------------------------------------------------------------------
    def _observation(self, pair: torch.Tensor) -> dict:
        return {
            "observation": self._observation_table.index_select(0, pair),
            "features": self._features_table.index_select(0, pair),
        }

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = self._reset_mask(tensordict)
        positions = None if tensordict is None else tensordict.get(POSITIONS_KEY, None)
        if positions is not None:
            pair, prey = self._placement(positions, mask)
        else:
            u = self._rand(self._n_envs, 3, batch_dim=0)
            pair = self._random_pair(u[:, :2])
            prey = (u[:, 2] * self.n_cells).long()
        if mask is not None:
            flat = mask.reshape(-1)
            pair = torch.where(flat, pair, self._pair)
            prey = torch.where(flat, prey, self._prey)
        self._set_state(pair, prey)
        return self._reset_output(self._observation(pair), CAPTURES_KEY)

    def _transition(
        self, pair: torch.Tensor, prey: torch.Tensor, action: torch.Tensor, draws: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """One step of the rules on plain tensors (no TensorDict, no generator, no sync: the part
        of :meth:`_step` that ``torch.compile`` can fuse whole): the new ``(pair, prey)``, the
        ``event`` code and whether it is a capture."""
        a0, a1 = action.unbind(1)
        # The 5 uniforms scaled once: 4 integer draws and the prey's stay coin.
        draws = draws * self._draw_scale
        place_0, place_1, column, _, prey_cell = draws.long().unbind(0)
        # Steps 1-4: the predators' joint move, looked up per (state, joint action).
        key = torch.add(torch.add(a1, a0, alpha=N_ACTIONS), pair, alpha=N_ACTIONS**2)
        event = self._event_table.take(key)
        placed = torch.add(place_1, place_0, alpha=self.n_cells - 2)  # a uniform state index
        moved = torch.where(event > NO_EVENT, placed, self._moved_table.take(key))
        capture = event == CAPTURE
        # Step 5: the prey, looked up per (state, column); the last column of the tables is
        # "stay", taken on the stay coin and after a capture.
        stay = (draws[_PREY_STAY] < self.prey_stay_probability) | capture
        prey_key = torch.add(column.masked_fill(stay, DIRECTION_COLUMNS), moved, alpha=_PREY_WIDTH)
        prey_step = self.grid.move(prey, self._prey_direction_table.take(prey_key))
        prey = torch.where(capture, prey_cell, prey_step)
        return self._prey_next_table.take(prey_key), prey, event, capture

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._checked_action(tensordict).reshape(-1, 2)
        # [5, n_envs]: each row is contiguous, which the ops of _transition prefer at large batch.
        draws = self._rand(_DRAWS, self._n_envs, batch_dim=-1)
        pair, prey, event, capture = self._transition(self._pair, self._prey, action, draws)
        self._set_state(pair, prey)
        done, terminated, truncated = torch.zeros(
            (3, self._n_envs, 1), dtype=torch.bool, device=self.device
        ).unbind(0)
        return self._flat_output(
            {
                **self._observation(pair),
                "reward": self._reward_table.index_select(0, event).unsqueeze(-1),
            },
            done=done,
            terminated=terminated,
            truncated=truncated,
            **{CAPTURES_KEY: capture.long().unsqueeze(-1)},
        )
