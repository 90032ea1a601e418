"""The partially observable pursuit domain of the paper (Sec. VI, Fig. 5): four predators must
surround a randomly moving prey on a 7 x 7 torus, each seeing the others only as one of 16 coarse
perceptions.

Every rule the paper leaves open is fixed and written down in
:class:`PartiallyObservablePursuitEnv`; the torus conventions, the actions and the prey's policy
are those of :mod:`hysteretic_torchrl.envs.grid`, shared with the two-predator pursuit.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

from hysteretic_torchrl.envs.common import MultiAgentEnv, TensorStep
from hysteretic_torchrl.envs.grid import (
    DIRECTION_COLUMNS,
    EAST,
    N_ACTIONS,
    NORTH,
    PREY_CHOICES,
    SIDE_BITS,
    SOUTH,
    WEST,
    TorusGrid,
    _skip,
    check_positions,
    prey_choice_table,
    sample_distinct_cells,
)
from hysteretic_torchrl.envs.rules import AFTER_CAPTURE, COLLISIONS, REWARD_TIMINGS, TEAMMATE_ORDERS
from hysteretic_torchrl.utils import hyperparameter, positive_int

POSITIONS_KEY = "positions"
CAPTURES_KEY = "captures"
# The 8 directions of a perception (Fig. 5b), clockwise from north; code d is "near", d + 8 "far".
DIRECTIONS = ("N", "NE", "E", "SE", "S", "SW", "W", "NW")
N_DIRECTIONS = len(DIRECTIONS)
N_PERCEPTIONS = 2 * N_DIRECTIONS
# (sign of d_row, sign of d_col) of each direction; north is d_row < 0, east d_col > 0.
DIRECTION_SIGNS = ((-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1))
# The two side cells of the prey that flank a predator on each of its sides (the reward rule):
# a predator north or south of it needs east and west held, one east or west needs north and
# south.
_FLANKS = {
    NORTH: (EAST, WEST),
    SOUTH: (EAST, WEST),
    EAST: (NORTH, SOUTH),
    WEST: (NORTH, SOUTH),
}
_ALL_SIDES = 15  # all four bits of a side mask
# Rows of the step's uniform draws (see the class docstring, "Randomness").
_COLUMN, _STAY, _PLACE = range(3)
_DRAWS = 3


def perception(d_row: int, d_col: int) -> int:
    """The perception code (Fig. 5b) of an entity at the shortest displacement ``(d_row,
    d_col) != (0, 0)``: its direction ``DIRECTIONS.index(...)`` from the signs, plus 8 when it is
    far (outside the 3 x 3 neighbourhood, ``max(|d_row|, |d_col|) > 1``). Entities in the
    predator's row or column (the cross-shaped bands of Fig. 5b) are N, S, E or W; every other
    one is in a diagonal direction, near or far.

    Examples:
        >>> perception(0, 1), perception(-1, 1), perception(-3, 0), perception(2, -1)
        (2, 1, 8, 13)
    """
    if (d_row, d_col) == (0, 0):
        raise ValueError("an entity has no direction from its own cell")
    sign = ((d_row > 0) - (d_row < 0), (d_col > 0) - (d_col < 0))
    far = max(abs(d_row), abs(d_col)) > 1
    return DIRECTION_SIGNS.index(sign) + N_DIRECTIONS * far


def decode_observation(index: int, n_predators: int = 4) -> list[int]:
    """The perceptions ``[p_0, ..., p_{n-1}]`` of an observation index ``sum_k p_k 16**k``
    (teammates in increasing index, then the prey, last and most significant)."""
    return [(index >> (4 * k)) & 15 for k in range(n_predators)]


class PartiallyObservablePursuitEnv(MultiAgentEnv):
    """The paper's partially observable pursuit (Sec. VI, Fig. 5) as a batched TorchRL env.

    ``n_predators`` predators (the agents, 4) and one prey on a ``grid_size x grid_size`` torus
    (7); each step every predator chooses at once among north, south, east, west and stay (0..4,
    see :mod:`~hysteretic_torchrl.envs.grid`). The task never ends (no termination, no
    truncation): the paper counts captures over 3e7 steps; wrap the env in TorchRL's
    ``StepCounter`` for episodes.

    Rules, in the order a step applies them (the paper gives the capture, the perceptions and the
    reward; "predators and prey are the same as in the other pursuit domain"; the rest are our
    choices):

    1. The predators move at once. A move is *blocked* (the predator stays) when its target cell
       is occupied at the start of the step, by the prey or by a teammate (even one that moves
       away in this step), or when another predator targets the same cell (then all of them
       stay). So predators never enter the prey's cell, never share a cell, swap cells or follow
       one another into a cell being vacated, and always end in distinct cells. Blocked moves cost
       nothing: the paper names a single reward for this domain, so there are no collision or
       "moving onto the prey" penalties (those of Sec. V-B belong to its capture-by-stepping
       rule, which this domain replaces by surrounding). ``collisions="penalized"`` reads
       "predators are the same as in the other pursuit domain" as Sec. V-B's moves instead:
       every predator moves to its target (into a cell being vacated, or through a teammate
       it swaps with) except onto the prey's cell, where it stays; predators that end in one
       cell each get ``collision_reward`` (-10), added to rule 4's reward, and then every
       predator is re-placed uniformly at distinct cells other than the prey's (with two
       predators, as in Sec. V-B, these are the two that collided).
    2. The prey then moves as in the two-predator pursuit: it stays with probability
       ``prey_stay_probability`` (0.2), else it steps to one of its free side neighbours
       (uniformly, on the predators' new cells); it stays when all four are taken.
    3. Capture (Fig. 5a): the prey's four side cells all hold predators (a prey so boxed in could
       not move in step 2, so it does not matter whether this is judged before or after it).
       ``"captures"`` counts it.
    4. Reward (Fig. 5c), judged on the cells after steps 1-2 (``reward_timing=
       "before_prey_moves"``: on the predators' new cells and the prey's cell before step 2,
       so that the predators' joint move alone decides it): a predator gets ``reward`` (25), on
       its own, when the prey is on one of its side cells and predators hold the two cells
       flanking the prey across that side. In its own perceptions: prey near E with teammates
       near NE and near SE, or a 90-degree rotation of that (prey near S, teammates near SE and
       SW; prey near W, NW and SW; prey near N, NW and NE); what else it sees does not matter.
       Every other predator gets 0 (rewards are individual: in three-sided surroundings only the
       middle predator is rewarded). At a capture every predator sees this: all four get 25.
    5. After a capture only the prey is re-placed: at a uniformly drawn cell that no predator
       holds and that is not its own (so it is never captured twice in place); the predators
       stay where they are, and the prey does not move again in this step. (The paper does not
       say; Sec. V-B re-places everyone. Re-placing the prey alone keeps the task going on for
       ever at the cost of one exact uniform draw per step.) ``after_capture="all"`` re-places
       every entity uniformly at distinct cells instead (Sec. V-B's rule; ``n_predators + 1``
       more uniforms per step), ``"none"`` nothing: the boxed-in prey stays, and every step it
       stays so is a capture.

    After every step the ``n_predators + 1`` entities hold distinct cells.

    Observation (Fig. 5b): predator ``i`` perceives the other ``n_predators`` entities in a fixed
    order, its teammates in increasing index then the prey, each as one of 16 perceptions: the
    direction of the shortest displacement ``(d_row, d_col)`` on the torus, one of the 8 of
    :data:`DIRECTIONS` (N, NE, E, SE, S, SW, W, NW: codes 0..7; ``d_col == 0`` is N or S,
    ``d_row == 0`` E or W, the cross-shaped bands of Fig. 5b; anything else is diagonal), plus 8
    when it is far (outside the predator's 3 x 3 neighbourhood). On a torus of even side a
    displacement of exactly ``grid_size / 2`` is a tie and counts as negative (north or west, as
    :meth:`~hysteretic_torchrl.envs.grid.TorusGrid.signed_offset`); the paper's 7 x 7 torus has no
    ties (displacements run from -3 to 3). ``("agents", "observation")`` is ``sum_k p_k 16**k`` in
    ``[0, 16**n_predators)`` (65536) with ``p_k`` the ``k``-th perception: teammates in the low
    digits, the prey's perception the most significant digit
    (:func:`decode_observation`). ``("agents", "features")`` ``[*B, n_predators,
    3 * n_predators]`` float, for networks, is the same information:
    ``(sign d_row, sign d_col, far)`` of each perceived entity in the same order.
    ``"captures"`` ``[*B, 1]`` (int64, at the root; ``("next", "captures")`` after a step) is 1
    where a capture happened this step: its sum over 1000 steps is the paper's captures per 1000
    steps.

    Explicit placement: ``reset`` reads ``"positions"`` ``[*B, n_predators + 1, 2]`` (int,
    ``(row, col)``: the predators, then the prey) from its input tensordict when present (only
    the envs selected by ``"_reset"``, if given). Two entities on one cell or a position off the
    grid raise a ValueError and leave the env as it was. The current placement is
    :attr:`positions`.

    Implementation: the state is the flat cell of every entity, ``[n_envs, n_predators + 1]``.
    Every rule is a lookup in a small table built at construction (side-neighbour bits and
    perceptions of every (origin, cell) pair, the prey's move per side mask and draw, the reward
    per side mask), so a step is ~40 elementwise torch ops on ``[n_envs, ...]`` tensors with no
    Python branch on values and no host sync beyond the action check.

    Randomness: each step draws ``u = rand(3, n_envs)`` from the env's generator: ``u[0]`` picks
    the prey's free neighbour (column ``floor(12 * u0)``, see
    :func:`~hysteretic_torchrl.envs.grid.kth_free_direction`), ``u[1] < prey_stay_probability``
    makes it stay, and ``u[2]`` re-places it after a capture (the ``floor(u2 * F)``-th of the
    ``F`` free cells, ``F = grid_size**2 - max(n_predators, 4) - 1`` = 44, in increasing offset
    order from its cell). ``after_capture="all"`` adds ``n_predators + 1`` rows (the
    re-placement of every entity), then ``collisions="penalized"`` ``n_predators`` rows (the
    re-placement of the predators after a collision, drawn every step, used where one
    happened). A random reset draws
    ``rand(n_envs, n_predators + 1)`` and places all entities uniformly at distinct cells
    (:func:`~hysteretic_torchrl.envs.grid.sample_distinct_cells`).

    Args:
        grid_size: side of the torus (at least 3).
        n_predators: number of predators, each perceiving all the others (``16**n_predators``
            observations); the prey can only be captured by 4 or more, and the reward needs 3.
        reward: each predator's reward in the situation of Fig. 5c.
        prey_stay_probability: probability that the prey stays put when it moves.
        reward_timing: ``"after_prey_moves"`` or ``"before_prey_moves"``: the cells on which
            rule 4 judges the reward (the prey's cell after or before its move).
        after_capture: what rule 5 re-places: ``"prey"``, ``"all"`` (every entity, uniformly
            at distinct cells, as in Sec. V-B) or ``"none"`` (the prey stays boxed in and every
            step it stays so counts as a capture).
        collisions: rule 1's moves, ``"blocked"`` or ``"penalized"`` (Sec. V-B's).
        collision_reward: each colliding predator's reward with ``collisions="penalized"``.
        teammate_order: ``"index"`` (teammates perceived in increasing index) or ``"sorted"``
            (their perceptions in increasing code, so that swapping two teammates' places
            leaves the observation unchanged; the paper does not say which).
        batch_size: shape of the batch of independent envs.
        device: where tensors live.
        seed: seed of the env's generator.
        validate_actions: check that actions lie in range (see :class:`MultiAgentEnv`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> env = PartiallyObservablePursuitEnv(batch_size=(1,), seed=0)
        >>> env.observation_spec["agents", "observation"].n
        65536
        >>> # Fig. 5c one step before Fig. 5a: predators 0, 1, 2 west, north and south of the
        >>> # prey at (3, 3), predator 3 two cells east of it.
        >>> positions = torch.tensor([[[3, 2], [2, 3], [4, 3], [3, 5], [3, 3]]])
        >>> td = env.reset(TensorDict({"positions": positions}, [1]))
        >>> decode_observation(int(td["agents", "observation"][0, 0]))  # NE, SE, far E; prey E
        [1, 3, 10, 2]
        >>> td["agents", "action"] = torch.tensor([[4, 4, 4, 3]])  # 3 steps west: surrounded
        >>> out = env.step(td)["next"]
        >>> out["agents", "reward"].squeeze(-1), out["captures"]
        (tensor([[25., 25., 25., 25.]]), tensor([[1]]))
    """

    _draws_per_step = _DRAWS

    def __init__(
        self,
        grid_size: int = 7,
        n_predators: int = 4,
        reward: float = 25.0,
        prey_stay_probability: float = 0.2,
        reward_timing: str = "after_prey_moves",
        after_capture: str = "prey",
        collisions: str = "blocked",
        collision_reward: float = -10.0,
        teammate_order: str = "index",
        *,
        batch_size: Sequence[int] | torch.Size = (),
        device: torch.device | str | None = None,
        seed: int | None = None,
        validate_actions: bool = True,
    ) -> None:
        grid_size = positive_int("grid_size", grid_size)
        n_predators = positive_int("n_predators", n_predators)
        if n_predators > 15:
            raise ValueError(
                f"n_predators must be at most 15 (16**n_predators observations must fit in "
                f"int64), got {n_predators}"
            )
        hyperparameter("reward", reward, float("-inf"), float("inf"), open_low=True, open_high=True)
        stay = hyperparameter("prey_stay_probability", prey_stay_probability, 0.0, 1.0)
        grid = TorusGrid(grid_size)  # validates grid_size >= 3
        if grid.n_cells < n_predators + 2:
            raise ValueError(
                f"a {grid_size} x {grid_size} torus has no room for {n_predators} predators, "
                f"the prey and a free cell to re-place it in"
            )
        super().__init__(
            n_agents=n_predators,
            n_actions=N_ACTIONS,
            n_observations=N_PERCEPTIONS**n_predators,
            n_features=3 * n_predators,
            batch_size=batch_size,
            device=device,
            seed=seed,
            validate_actions=validate_actions,
        )
        self._add_root_observation(CAPTURES_KEY, torch.int64)
        self.grid = grid.to(self.device)
        self.grid_size, self.n_cells, self.n_predators = grid_size, grid.n_cells, n_predators
        self.reward = float(reward)
        self.prey_stay_probability = float(stay)
        if reward_timing not in REWARD_TIMINGS:
            raise ValueError(
                f"reward_timing must be one of {REWARD_TIMINGS}, got {reward_timing!r}"
            )
        self.reward_timing = reward_timing
        if after_capture not in AFTER_CAPTURE:
            raise ValueError(f"after_capture must be one of {AFTER_CAPTURE}, got {after_capture!r}")
        self.after_capture = after_capture
        if collisions not in COLLISIONS:
            raise ValueError(f"collisions must be one of {COLLISIONS}, got {collisions!r}")
        self.collisions = collisions
        inf = float("inf")
        hyperparameter(
            "collision_reward", collision_reward, -inf, inf, open_low=True, open_high=True
        )
        self.collision_reward = float(collision_reward)
        if teammate_order not in TEAMMATE_ORDERS:
            raise ValueError(
                f"teammate_order must be one of {TEAMMATE_ORDERS}, got {teammate_order!r}"
            )
        self.teammate_order = teammate_order
        # Re-placing everyone takes one uniform per entity, after the 3 draws of every step;
        # re-placing the predators after a collision one per predator, last.
        self._draws_per_step = (
            _DRAWS
            + (n_predators + 1) * (after_capture == "all")
            + n_predators * (collisions == "penalized")
        )
        self._build_tables()
        self.register_buffer(
            "_cells",
            torch.zeros(self._n_envs, n_predators + 1, dtype=torch.long, device=self.device),
        )

    # -- tables ------------------------------------------------------------------------------
    def _build_tables(self) -> None:
        """Tabulate the rules (see the class docstring, "Implementation")."""
        grid, dev, n, P = self.grid, self.device, self.n_cells, self.n_predators
        # Everything about a cell seen from an origin is indexed like grid.offset:
        # table[origin * n + cell], through the offset of the cell from the origin.
        offset = grid.offset_table
        side_bits = torch.tensor(SIDE_BITS, device=dev)[grid.direction_table[offset]]
        d_row, d_col = grid.signed_offset(offset).unbind(-1)
        signs = (torch.sign(d_row) + 1) * 3 + torch.sign(d_col) + 1
        code_of_signs = torch.zeros(9, dtype=torch.long, device=dev)  # (0, 0): never looked up
        for code, (sr, sc) in enumerate(DIRECTION_SIGNS):
            code_of_signs[(sr + 1) * 3 + sc + 1] = code
        far = torch.maximum(d_row.abs(), d_col.abs()) > 1
        perceptions = code_of_signs[signs] + N_DIRECTIONS * far
        features = torch.tensor(
            [(*DIRECTION_SIGNS[p % N_DIRECTIONS], p // N_DIRECTIONS) for p in range(16)],
            dtype=torch.float32,
            device=dev,
        )
        # The prey's next cell per (cell, side mask, choice).
        direction = prey_choice_table(dev)
        prey_next = grid.move(torch.arange(n, device=dev)[:, None], direction[None, :])
        # Reward per (side mask, own side bit): the predator's side bit is in the mask when set.
        reward = torch.zeros(16, 16, device=dev)
        for side, flanks in _FLANKS.items():
            need = SIDE_BITS[flanks[0]] | SIDE_BITS[flanks[1]] | SIDE_BITS[side]
            for mask in range(16):
                if mask & need == need:
                    reward[mask, SIDE_BITS[side]] = self.reward
        # Re-placement after a capture: the prey's side cells hold predators, so the free cells
        # are, as offsets from it, every offset but 0 and its 4 sides (the "plus"), less any
        # predator beyond the fourth; rank them in increasing offset order.
        plus = torch.zeros(n, dtype=torch.bool, device=dev)
        plus[0] = True
        plus[grid.move_table[:4]] = True
        ring = (~plus).nonzero().squeeze(-1)  # [n - 5] offsets
        ring_rank = torch.full((n,), n, dtype=torch.long, device=dev)  # plus: past every rank
        ring_rank[ring] = torch.arange(ring.numel(), device=dev)
        origins = torch.arange(n, device=dev)[:, None]
        placement = grid.translate(origins, ring[None, :])  # [n, n - 5] cells
        # Observation: perceived entity k of predator i is other[i, k] (teammates, then prey).
        others = [[j for j in range(P) if j != i] + [P] for i in range(P)]

        self.register_buffer("_side_bits", side_bits)
        self.register_buffer("_perceptions", perceptions)
        self.register_buffer("_perception_features", features)
        self.register_buffer("_prey_next", prey_next.reshape(-1))
        self.register_buffer("_reward_table", reward.reshape(-1))
        self.register_buffer("_ring_rank", ring_rank)
        self.register_buffer("_placement", placement.reshape(-1))
        self.register_buffer("_others", torch.tensor(others, device=dev).reshape(-1))
        self.register_buffer(
            "_digit_weights", N_PERCEPTIONS ** torch.arange(P, dtype=torch.long, device=dev)
        )
        self._ring_size = ring.numel()
        # Free cells at a capture: the ring less the predators beyond the fourth.
        self._free_at_capture = n - max(P, 4) - 1
        self.register_buffer(
            "_draw_scale",
            torch.tensor([[DIRECTION_COLUMNS], [1.0], [self._free_at_capture]], device=dev),
        )

    # -- state -------------------------------------------------------------------------------
    @property
    def positions(self) -> torch.Tensor:
        """``[*B, n_predators + 1, 2]`` ``(row, col)`` of the predators, then the prey."""
        return self._unflatten(self.grid.position(self._cells))

    def _set_cells(self, cells: torch.Tensor) -> None:
        # Straight into the buffer dict: nn.Module.__setattr__ costs ~3 us per call per step.
        self._buffers["_cells"] = cells

    def perceptions(self, cells: torch.Tensor | None = None) -> torch.Tensor:
        """The perception codes ``[n_envs, n_predators, n_predators]`` (predator, perceived
        entity) of flat cells ``[n_envs, n_predators + 1]`` (default: the current state)."""
        cells = self._cells if cells is None else cells
        P = self.n_predators
        perceived = cells.index_select(1, self._others).view(-1, P, P)
        key = torch.add(perceived, cells[:, :P, None], alpha=self.n_cells)
        codes = self._perceptions.take(key)
        if self.teammate_order == "sorted":  # the teammates' codes in increasing order
            codes = torch.cat((codes[..., :-1].sort(-1).values, codes[..., -1:]), -1)
        return codes

    def _observation(self, cells: torch.Tensor) -> dict:
        codes = self.perceptions(cells)
        features = self._perception_features.index_select(0, codes.view(-1))
        return {
            "observation": (codes * self._digit_weights).sum(-1),
            "features": features.view(codes.shape[0], self.n_predators, -1),
        }

    def observation_index(self, cells: torch.Tensor) -> torch.Tensor:
        """``("agents", "observation")`` ``[n_envs, n_predators]`` of flat cells
        ``[n_envs, n_predators + 1]``, without the features."""
        return (self.perceptions(cells) * self._digit_weights).sum(-1)

    # -- the step on plain tensors (see TensorStep) ----------------------------------------------
    def tensor_state(self) -> tuple[torch.Tensor]:
        """``(cells,)``: the flat cell of every entity, ``[n_envs, n_predators + 1]``."""
        return (self._cells,)

    def set_tensor_state(self, state: tuple[torch.Tensor]) -> None:
        self._set_cells(state[0])

    def tensor_step(
        self, state: tuple[torch.Tensor], action: torch.Tensor, draws: torch.Tensor
    ) -> TensorStep:
        """:meth:`_step` on plain tensors (no features); ``info["captures"]`` is bool."""
        cells, reward, capture = self._transition(state[0], action, draws)
        observation = self.observation_index(cells)
        return TensorStep(
            (cells,), observation, observation, reward, None, None, {CAPTURES_KEY: capture}
        )

    # -- TorchRL hooks -------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = self._reset_mask(tensordict)
        positions = None if tensordict is None else tensordict.get(POSITIONS_KEY, None)
        if positions is not None:
            names = [f"predator {i}" for i in range(self.n_predators)] + ["prey"]
            cells = check_positions(
                positions,
                batch_size=self.batch_size,
                size=self.grid_size,
                entities=names,
                mask=mask,
            ).to(self.device)
        else:
            u = self._rand(self._n_envs, self.n_predators + 1, batch_dim=0)
            cells = sample_distinct_cells(u, self.n_cells)
        if mask is not None:
            cells = torch.where(mask.reshape(-1, 1), cells, self._cells)
        self._set_cells(cells)
        return self._reset_output(self._observation(cells), CAPTURES_KEY)

    def _transition(
        self, cells: torch.Tensor, action: torch.Tensor, draws: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One step of the rules on plain tensors (no TensorDict, no generator, no sync): the new
        cells ``[n_envs, P + 1]``, the rewards ``[n_envs, P]`` and the captures ``[n_envs]``."""
        P, n = self.n_predators, self.n_cells
        predators, prey = cells[:, :P], cells[:, P]
        stay = draws[_STAY] < self.prey_stay_probability
        column, _, rank = (draws[:_DRAWS] * self._draw_scale).long().unbind(0)
        # Rule 1: a target is free when nothing but the mover itself is on it, neither at the
        # start of the step nor among the other targets (a stayer "targets" its own cell).
        target = self.grid.move(predators, action)
        if self.collisions == "blocked":
            claims = (target.unsqueeze(-1) == torch.cat((cells, target), 1).unsqueeze(1)).sum(-1)
            predators = torch.where(claims > 1, predators, target)
        else:  # Sec. V-B's moves: only the prey's cell blocks; sharing a cell is a collision
            target = torch.where(target == prey.unsqueeze(-1), predators, target)
            collided = (target.unsqueeze(-1) == target.unsqueeze(-2)).sum(-1) > 1
            placed = sample_distinct_cells(draws[-P:].T, n, prey.unsqueeze(-1))
            predators = torch.where(collided.any(-1, keepdim=True), placed, target)
        bits = self._side_bits.take(torch.add(predators, prey.unsqueeze(-1), alpha=n))
        mask = bits.sum(-1)
        if self.reward_timing == "before_prey_moves":  # rules 3-4 on the predators' new cells
            reward = self._reward_table.take(torch.add(bits, mask.unsqueeze(-1), alpha=16))
        # Rule 2: the prey's move, looked up per (cell, side mask, choice).
        choice = column.masked_fill(stay, DIRECTION_COLUMNS)
        key = torch.add(torch.add(choice, mask, alpha=PREY_CHOICES), prey, alpha=16 * PREY_CHOICES)
        prey = self._prey_next.take(key)
        if self.reward_timing == "after_prey_moves":  # rules 3-4 on the cells after both moves
            bits = self._side_bits.take(torch.add(predators, prey.unsqueeze(-1), alpha=n))
            mask = bits.sum(-1)
            reward = self._reward_table.take(torch.add(bits, mask.unsqueeze(-1), alpha=16))
        # A boxed-in prey cannot move: the capture is the same judged before or after its move.
        capture = mask == _ALL_SIDES
        # Rule 5: the rank-th free cell in ring order (the predators past the fourth skipped).
        if P > 4:
            offsets = self.grid.offset(prey.unsqueeze(-1), predators)
            rank = _skip(rank, list(self._ring_rank.take(offsets).unbind(-1)))
            # Without a capture more predators sit in the ring and the rank (unused) can run
            # past it: keep the lookup in range.
            rank = rank.clamp_(max=self._ring_size - 1)
        if self.after_capture == "prey":
            placed = self._placement.take(torch.add(rank, prey, alpha=self._ring_size))
            prey = torch.where(capture, placed, prey)
        cells = torch.cat((predators, prey.unsqueeze(-1)), 1)
        if self.after_capture == "all":
            placed = sample_distinct_cells(draws[_DRAWS : _DRAWS + P + 1].T, n)
            cells = torch.where(capture.unsqueeze(-1), placed, cells)
        if self.collisions == "penalized":
            reward = reward + self.collision_reward * collided
        return cells, reward, capture

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._checked_action(tensordict).reshape(-1, self.n_predators)
        draws = self._rand(self._draws_per_step, self._n_envs, batch_dim=-1)
        cells, reward, capture = self._transition(self._cells, action, draws)
        self._set_cells(cells)
        done, terminated, truncated = torch.zeros(
            (3, self._n_envs, 1), dtype=torch.bool, device=self.device
        ).unbind(0)
        return self._flat_output(
            {**self._observation(cells), "reward": reward.unsqueeze(-1)},
            done=done,
            terminated=terminated,
            truncated=truncated,
            **{CAPTURES_KEY: capture.long().unsqueeze(-1)},
        )
