import pytest
import torch
from _pursuit_helpers import assert_distinct, place, step_with, steps_with_their_draws

from hysteretic_torchrl.envs import PartiallyObservablePursuitEnv
from hysteretic_torchrl.envs.grid import (
    DIRECTION_COLUMNS,
    EAST,
    NORTH,
    SOUTH,
    STAY,
    STEPS,
    WEST,
    check_positions,
    prey_choice_table,
)
from hysteretic_torchrl.envs.po_pursuit import (
    DIRECTIONS,
    REWARD_TIMINGS,
    decode_observation,
    perception,
)

N, S, E, W = NORTH, SOUTH, EAST, WEST
NEAR = {name: code for code, name in enumerate(DIRECTIONS)}
FAR = {name: code + 8 for code, name in enumerate(DIRECTIONS)}


def _rewards(out):
    return out["agents", "reward"].squeeze(-1)


def _signed(d, size):
    """Shortest signed displacement on a ring of ``size``; a tie (even size) goes negative."""
    d %= size
    return d - size if 2 * d >= size else d


# -- construction (specs, seeding, placement and bad input: test_pursuit_envs.py) ---------------
def test_arguments_and_their_checks():
    env = PartiallyObservablePursuitEnv(grid_size=9, n_predators=5, reward=2.0, batch_size=(2,))
    assert env.n_agents == 5 and env.n_observations == 16**5 and env.grid_size == 9
    assert env.positions.shape == (2, 6, 2)
    for kwargs, match in [
        ({"grid_size": 2}, "at least 3"),
        ({"n_predators": 0}, "positive integer"),
        ({"n_predators": 16}, "at most 15"),
        ({"grid_size": 3, "n_predators": 8}, "no room"),
        ({"prey_stay_probability": 1.5}, "prey_stay_probability"),
        ({"reward": float("nan")}, "reward"),
    ]:
        with pytest.raises(ValueError, match=match):
            PartiallyObservablePursuitEnv(**kwargs)


# -- perceptions and the observation index ------------------------------------------------------
# One displacement (d_row, d_col) per perception class, by hand from Fig. 5b (north is up).
CLASSES = [
    ((-1, 0), NEAR["N"]),
    ((-1, 1), NEAR["NE"]),
    ((0, 1), NEAR["E"]),
    ((1, 1), NEAR["SE"]),
    ((1, 0), NEAR["S"]),
    ((1, -1), NEAR["SW"]),
    ((0, -1), NEAR["W"]),
    ((-1, -1), NEAR["NW"]),
    ((-3, 0), FAR["N"]),  # the cross-shaped bands: same column or row, outside the 3 x 3
    ((-2, 3), FAR["NE"]),
    ((0, 2), FAR["E"]),
    ((2, 2), FAR["SE"]),
    ((2, 0), FAR["S"]),
    ((3, -1), FAR["SW"]),
    ((0, -3), FAR["W"]),
    ((-1, -2), FAR["NW"]),  # a diagonal quadrant reaches into the band rows next to the 3 x 3
]


def test_the_sixteen_classes_are_all_listed():
    assert sorted(code for _, code in CLASSES) == list(range(16))


@pytest.mark.parametrize("displacement, code", CLASSES)
@pytest.mark.parametrize("slot", [0, 1, 2, 3])  # teammates 1, 2, 3 of predator 0, then the prey
def test_each_perception_class_in_each_slot(displacement, code, slot):
    env = PartiallyObservablePursuitEnv(batch_size=(1,))
    observer = (3, 3)
    target = ((3 + displacement[0]) % 7, (3 + displacement[1]) % 7)
    # Park the other entities on cells distinct from both.
    spare = iter(p for p in [(6, 6), (5, 0), (0, 5), (6, 0)] if p not in (observer, target))
    positions = [observer] + [None] * 4
    positions[slot + 1] = target
    positions = [p if p is not None else next(spare) for p in positions]
    td = place(env, [positions])
    assert perception(*displacement) == code
    assert decode_observation(int(td["agents", "observation"][0, 0]))[slot] == code


def test_perception_table_over_every_displacement_and_the_torus_wrap():
    env = PartiallyObservablePursuitEnv(batch_size=(1,))
    spare = [(3, 3), (3, 4), (4, 3), (4, 4)]
    counts = [0] * 16
    for row in range(7):
        for col in range(7):
            if (row, col) == (0, 0):
                continue
            # Observer (predator 0) at (0, 0): displacements wrap around the torus edge.
            td = place(env, [[(0, 0), (row, col), *[p for p in spare if p != (row, col)][:3]]])
            code = decode_observation(int(td["agents", "observation"][0, 0]))[0]
            assert code == perception(_signed(row, 7), _signed(col, 7))
            counts[code] += 1
    # 8 near cells (one per direction); far: the bands hold 2 cells each, the quadrants 8.
    assert counts == [1] * 8 + [2, 8, 2, 8, 2, 8, 2, 8]
    # Wrap, by hand: (6, 6) is north-west of (0, 0), (0, 4) far west, (4, 0) far north.
    assert perception(_signed(6, 7), _signed(6, 7)) == NEAR["NW"]
    assert perception(_signed(0, 7), _signed(4, 7)) == FAR["W"]
    assert perception(_signed(4, 7), _signed(0, 7)) == FAR["N"]


def test_tie_at_half_the_torus_counts_as_north_or_west():
    env = PartiallyObservablePursuitEnv(grid_size=6, batch_size=(1,))
    td = place(env, [[[0, 0], [3, 0], [0, 3], [3, 3], [1, 1]]])
    assert decode_observation(int(td["agents", "observation"][0, 0])) == [
        FAR["N"],
        FAR["W"],
        FAR["NW"],
        NEAR["SE"],
    ]


def _expected_observation(positions, size=7):
    """Every predator's index ``sum_k p_k 16**k`` and features, in plain Python."""
    n_pred = len(positions) - 1
    index, features = [], []
    for i in range(n_pred):
        perceived = [j for j in range(n_pred) if j != i] + [n_pred]
        digits, feats = [], []
        for j in perceived:
            dr = _signed(positions[j][0] - positions[i][0], size)
            dc = _signed(positions[j][1] - positions[i][1], size)
            digits.append(perception(dr, dc))
            far = float(max(abs(dr), abs(dc)) > 1)
            feats += [float((dr > 0) - (dr < 0)), float((dc > 0) - (dc < 0)), far]
        index.append(sum(p * 16**k for k, p in enumerate(digits)))
        features.append(feats)
    return index, features


def test_observation_index_order_and_features():
    env = PartiallyObservablePursuitEnv(batch_size=(64,), seed=2)
    td = env.reset()
    index, features = zip(*(_expected_observation(p) for p in env.positions.tolist()), strict=True)
    assert td["agents", "observation"].tolist() == list(index)
    assert torch.equal(td["agents", "features"], torch.tensor(features))
    # Spot check by hand: predator 2 sees teammates 0, 1, 3 then the prey.
    td = place(env, [[[3, 3], [3, 4], [0, 0], [6, 6], [2, 0]]])
    assert decode_observation(int(td["agents", "observation"][0, 2])) == [
        FAR["SE"],  # (3, 3): 3 rows down, 3 cols right
        FAR["SW"],  # (3, 4): 3 down, 4 right = 3 left round the torus
        NEAR["NW"],  # (6, 6): across both edges
        FAR["S"],  # the prey at (2, 0)
    ]


def test_sorted_teammates_make_the_observation_blind_to_which_teammate_is_where():
    env = PartiallyObservablePursuitEnv(batch_size=(1,), seed=0, teammate_order="sorted")
    by_index = PartiallyObservablePursuitEnv(batch_size=(1,), seed=0)
    scene = [[3, 3], [3, 4], [0, 0], [6, 6], [2, 0]]
    swapped = [scene[0], scene[3], scene[2], scene[1], scene[4]]  # teammates 1 and 3 swap
    first = place(env, [scene])["agents", "observation"][0, 0]
    assert place(env, [swapped])["agents", "observation"][0, 0] == first
    assert (
        place(by_index, [swapped])["agents", "observation"][0, 0]
        != place(by_index, [scene])["agents", "observation"][0, 0]
    )
    codes = decode_observation(int(first))
    index_codes = decode_observation(int(place(by_index, [scene])["agents", "observation"][0, 0]))
    assert codes[:3] == sorted(index_codes[:3]) and codes[3] == index_codes[3]  # prey last
    with pytest.raises(ValueError, match="teammate_order must be one of"):
        PartiallyObservablePursuitEnv(teammate_order="random")


# -- reward: Fig. 5c and its rotations -----------------------------------------------------------
PREY = (3, 3)
# (observer's cell, its two teammates' cells, what the observer perceives of them and the prey)
ROTATIONS = [
    ((3, 2), [(2, 3), (4, 3)], ("NE", "SE", "E")),  # Fig. 5c: prey east, teammates NE and SE
    ((2, 3), [(3, 2), (3, 4)], ("SW", "SE", "S")),
    ((3, 4), [(2, 3), (4, 3)], ("NW", "SW", "W")),
    ((4, 3), [(3, 2), (3, 4)], ("NW", "NE", "N")),
]


@pytest.mark.parametrize("rotation", range(4))
@pytest.mark.parametrize("observer_index", [0, 3])
def test_reward_of_fig_5c_and_its_rotations(rotation, observer_index):
    observer, mates, seen = ROTATIONS[rotation]
    env = PartiallyObservablePursuitEnv(batch_size=(1,), prey_stay_probability=1.0)
    predators = [(0, 0)] * 4
    predators[observer_index] = observer
    others = [i for i in range(4) if i != observer_index]
    predators[others[0]], predators[others[1]] = mates
    predators[others[2]] = (6, 6)  # far from everyone: irrelevant
    td = place(env, [[*predators, PREY]])
    # The situation, in the observer's own perceptions.
    digits = decode_observation(int(td["agents", "observation"][0, observer_index]))
    assert digits[3] == NEAR[seen[2]]
    assert {NEAR[seen[0]], NEAR[seen[1]]} <= set(digits[:3])
    out, _ = step_with(env, td, [STAY] * 4)
    expected = [0.0] * 4
    expected[observer_index] = 25.0  # individual: the flanking teammates get nothing
    assert _rewards(out)[0].tolist() == expected
    assert out["captures"].item() == 0
    assert env.positions[0].tolist() == [list(p) for p in [*predators, PREY]]


@pytest.mark.parametrize(
    "predators",
    [
        [(3, 2), (2, 3), (0, 0), (6, 6)],  # one flank only
        [(3, 2), (2, 2), (4, 2), (6, 6)],  # teammates beside the observer, not the prey
        [(3, 2), (2, 4), (4, 4), (6, 6)],  # teammates on the prey's far diagonals
        [(3, 1), (2, 3), (4, 3), (6, 6)],  # prey two cells away (far E)
        [(2, 2), (2, 3), (3, 2), (6, 6)],  # prey diagonal (near SE)
    ],
)
def test_no_reward_without_the_exact_situation(predators):
    env = PartiallyObservablePursuitEnv(batch_size=(1,), prey_stay_probability=1.0)
    td = place(env, [[*predators, PREY]])
    out, _ = step_with(env, td, [STAY] * 4)
    assert _rewards(out)[0].tolist() == [0.0] * 4


@pytest.mark.parametrize(
    ("timing", "expected"), [("after_prey_moves", 0.0), ("before_prey_moves", 25.0)]
)
def test_reward_timing_judges_before_or_after_the_prey_escapes(timing, expected):
    # Fig. 5c around the prey at (3, 3); it must move (never stays) and east is its only way.
    env = PartiallyObservablePursuitEnv(
        batch_size=(1,), prey_stay_probability=0.0, reward_timing=timing
    )
    td = place(env, [[(3, 2), (2, 3), (4, 3), (0, 0), PREY]])
    out, _ = step_with(env, td, [STAY] * 4)
    assert env.positions[0, 4].tolist() == [3, 4]
    assert _rewards(out)[0].tolist() == [expected, 0.0, 0.0, 0.0]


def test_reward_timing_is_checked():
    with pytest.raises(ValueError, match="reward_timing"):
        PartiallyObservablePursuitEnv(reward_timing="during")


def test_reward_argument_and_the_situation_across_the_torus_edge():
    env = PartiallyObservablePursuitEnv(batch_size=(1,), reward=3.0, prey_stay_probability=1.0)
    # Prey at (0, 0); predator 1 west of it across the edge, teammates north (across) and south.
    td = place(env, [[[3, 3], [0, 6], [6, 0], [1, 0], [0, 0]]])
    out, _ = step_with(env, td, [STAY] * 4)
    assert _rewards(out)[0].tolist() == [0.0, 3.0, 0.0, 0.0]


# -- capture and re-placement --------------------------------------------------------------------
@pytest.mark.parametrize(
    "positions, actions",
    [
        # Fig. 5a: the fourth predator (3, 5) closes the east side.
        ([(3, 2), (2, 3), (4, 3), (3, 5), (3, 3)], [STAY, STAY, STAY, W]),
        # Across the torus edge: prey at (0, 0), predator 0 steps in from (5, 0) to (6, 0).
        ([(5, 0), (1, 0), (0, 6), (0, 1), (0, 0)], [S, STAY, STAY, STAY]),
    ],
)
def test_capture_rewards_everyone_and_re_places_only_the_prey(positions, actions):
    env = PartiallyObservablePursuitEnv(batch_size=(500,), seed=1)
    td = place(env, [positions])
    out, _ = step_with(env, td, actions)
    assert (out["captures"] == 1).all()
    assert (_rewards(out) == 25.0).all()
    moved = [list(p) for p in positions[:4]]
    moved[actions.index(next(a for a in actions if a != STAY))] = None
    pos = env.positions
    surrounded = env.grid.cell(pos[:, :4])
    prey = env.grid.cell(pos[:, 4])
    old_prey = env.grid.cell(torch.tensor(positions[4]))
    for k, p in enumerate(moved):
        if p is not None:
            assert (pos[:, k] == torch.tensor(p)).all()  # the predators stay where they were
    assert (prey != old_prey).all()
    assert_distinct(env)
    # Re-placed over all 44 free cells; the observation shows the new prey.
    assert len(set(prey.tolist())) > 30
    assert not (surrounded == prey[:, None]).any()
    index, _ = zip(*(_expected_observation(p) for p in pos.tolist()), strict=True)
    assert out["agents", "observation"].tolist() == list(index)


FIG_5A = [(3, 2), (2, 3), (4, 3), (3, 5), (3, 3)]  # one step before: predator 3 steps west


def test_after_capture_all_re_places_everyone_at_distinct_cells():
    env = PartiallyObservablePursuitEnv(batch_size=(500,), seed=1, after_capture="all")
    td = place(env, [FIG_5A])
    out, _ = step_with(env, td, [STAY, STAY, STAY, W])
    assert (out["captures"] == 1).all() and (_rewards(out) == 25.0).all()
    assert_distinct(env)
    cells = env.grid.cell(env.positions)  # [500, 5]
    for k in range(5):  # every entity re-placed, over (nearly) every cell
        assert len(set(cells[:, k].tolist())) > 40


def test_after_capture_none_keeps_the_prey_boxed_in_and_counts_every_step():
    env = PartiallyObservablePursuitEnv(batch_size=(3,), seed=1, after_capture="none")
    td = place(env, [FIG_5A])
    out, td = step_with(env, td, [STAY, STAY, STAY, W])
    boxed = [[3, 2], [2, 3], [4, 3], [3, 4], [3, 3]]
    for _ in range(3):
        assert (out["captures"] == 1).all() and (_rewards(out) == 25.0).all()
        assert env.positions.tolist() == [boxed] * 3
        out, td = step_with(env, td, [STAY] * 4)
    out, td = step_with(env, td, [N, STAY, STAY, STAY])  # predator 0 leaves: no capture
    assert (out["captures"] == 0).all()


def test_after_capture_is_checked():
    with pytest.raises(ValueError, match="after_capture"):
        PartiallyObservablePursuitEnv(after_capture="some")


def test_re_placement_is_uniform_over_the_free_cells():
    n = 44 * 300
    env = PartiallyObservablePursuitEnv(batch_size=(n,), seed=8)
    td = place(env, [[(3, 2), (2, 3), (4, 3), (3, 5), (3, 3)]])
    step_with(env, td, [STAY, STAY, STAY, W])
    prey = env.grid.cell(env.positions[:, 4])
    counts = torch.bincount(prey, minlength=49).float()
    occupied = env.grid.cell(torch.tensor([(3, 2), (2, 3), (4, 3), (3, 4), (3, 3)]))
    assert (counts[occupied] == 0).all()
    free = torch.ones(49, dtype=torch.bool)
    free[occupied] = False
    chi2 = ((counts[free] - 300) ** 2 / 300).sum().item()
    assert chi2 < 90  # 43 degrees of freedom: p ~ 5e-5


def test_five_predators_the_extra_one_is_never_under_the_re_placed_prey():
    env = PartiallyObservablePursuitEnv(n_predators=5, batch_size=(4000,), seed=3)
    td = place(env, [[(3, 2), (2, 3), (4, 3), (3, 5), (0, 0), (3, 3)]])
    out, _ = step_with(env, td, [STAY, STAY, STAY, W, STAY])
    assert (out["captures"] == 1).all()
    assert (_rewards(out)[:, :4] == 25).all() and (_rewards(out)[:, 4] == 0).all()
    assert_distinct(env)
    prey = env.grid.cell(env.positions[:, 5])
    assert torch.bincount(prey, minlength=49).count_nonzero() == 49 - 6


# -- moves (the torus wrap and the prey's policy: test_pursuit_envs.py) --------------------------
@pytest.mark.parametrize(
    "positions, actions, expected",
    [
        # Onto the prey: blocked, whether the prey stays or leaves (it moves at random here).
        ([(3, 2), (0, 0), (0, 2), (0, 4), (3, 3)], [E, STAY, STAY, STAY], [(3, 2)]),
        # Two predators into one empty cell: both stay.
        ([(1, 1), (1, 3), (5, 5), (0, 4), (3, 3)], [E, W, STAY, STAY], [(1, 1), (1, 3)]),
        # Into a teammate that stays: blocked.
        ([(1, 1), (1, 2), (5, 5), (0, 4), (3, 3)], [E, STAY, STAY, STAY], [(1, 1), (1, 2)]),
        # Into a teammate's cell as it moves away: blocked, the teammate moves.
        ([(1, 1), (1, 2), (5, 5), (0, 4), (3, 3)], [E, E, STAY, STAY], [(1, 1), (1, 3)]),
        # Swapping: both blocked.
        ([(1, 1), (1, 2), (5, 5), (0, 4), (3, 3)], [E, W, STAY, STAY], [(1, 1), (1, 2)]),
        # Everyone moving freely, one across the edge.
        (
            [(1, 1), (1, 2), (5, 5), (0, 4), (3, 3)],
            [N, S, W, N],
            [(0, 1), (2, 2), (5, 4), (6, 4)],
        ),
    ],
)
def test_blocked_moves(positions, actions, expected):
    env = PartiallyObservablePursuitEnv(batch_size=(200,), seed=0)  # the prey moves at random
    td = place(env, [positions])
    out, _ = step_with(env, td, actions)
    for k, cell in enumerate(expected):
        assert (env.positions[:, k] == torch.tensor(cell)).all()
    assert_distinct(env)
    assert (_rewards(out) == 0).all()


def _penalized(**kwargs):
    # Prey that never moves, so that the cells after the predators' moves can be checked.
    return PartiallyObservablePursuitEnv(
        batch_size=(200,), seed=0, collisions="penalized", prey_stay_probability=1.0, **kwargs
    )


@pytest.mark.parametrize(
    "positions, actions, expected",
    [
        # Onto the prey: the predator stays, at no cost.
        ([(3, 2), (0, 0), (0, 2), (0, 4), (3, 3)], [E, STAY, STAY, STAY], [(3, 2)]),
        # Into a teammate's cell as it moves away: both move.
        ([(1, 1), (1, 2), (5, 5), (0, 4), (3, 3)], [E, E, STAY, STAY], [(1, 2), (1, 3)]),
        # Swapping: they pass through each other.
        ([(1, 1), (1, 2), (5, 5), (0, 4), (3, 3)], [E, W, STAY, STAY], [(1, 2), (1, 1)]),
        # A chain of three following one another.
        ([(1, 1), (1, 2), (1, 3), (0, 5), (3, 3)], [E, E, E, STAY], [(1, 2), (1, 3), (1, 4)]),
    ],
)
def test_penalized_collisions_moves_without_a_collision(positions, actions, expected):
    env = _penalized()
    out, _ = step_with(env, place(env, [positions]), actions)
    for k, cell in enumerate(expected):
        assert (env.positions[:, k] == torch.tensor(cell)).all()
    assert (_rewards(out) == 0).all()


@pytest.mark.parametrize(
    "positions, actions, collided",
    [
        # Two predators into one empty cell.
        ([(1, 1), (1, 3), (5, 5), (0, 4), (3, 3)], [E, W, STAY, STAY], [0, 1]),
        # Into a teammate that stays.
        ([(1, 1), (1, 2), (5, 5), (0, 4), (3, 3)], [E, STAY, STAY, STAY], [0, 1]),
        # Into a teammate that stays because it is blocked by the prey.
        ([(3, 1), (3, 2), (5, 5), (0, 4), (3, 3)], [E, E, STAY, STAY], [0, 1]),
        # Three into one cell.
        ([(1, 1), (1, 3), (0, 2), (5, 5), (3, 3)], [E, W, S, STAY], [0, 1, 2]),
    ],
)
def test_penalized_collisions_cost_and_re_place_every_predator(positions, actions, collided):
    env = _penalized(collision_reward=-7.0)
    out, _ = step_with(env, place(env, [positions]), actions)
    expected = torch.zeros(4)
    expected[collided] = -7.0
    assert (_rewards(out) == expected).all()
    assert_distinct(env)
    assert (env.positions[:, 4] == torch.tensor((3, 3))).all()  # the prey stays put
    # Every predator is re-placed, uniformly on the 48 cells other than the prey's.
    cells = env.positions[:, :4, 0] * 7 + env.positions[:, :4, 1]
    assert not (cells == torch.tensor([r * 7 + c for r, c in positions[:4]])).all(-1).any()
    assert (cells != 3 * 7 + 3).all()
    assert torch.bincount(cells.flatten(), minlength=49).count_nonzero() > 40


def test_penalized_collisions_keep_the_capture_and_its_reward():
    env = _penalized()
    # Fig. 5a one step before: predator 3 steps west into the prey's last free side cell.
    positions = [(3, 2), (2, 3), (4, 3), (3, 5), (3, 3)]
    out, _ = step_with(env, place(env, [positions]), [STAY, STAY, STAY, W])
    assert (out["captures"] == 1).all() and (_rewards(out) == 25.0).all()


def test_collisions_and_collision_reward_are_checked():
    with pytest.raises(ValueError, match="collisions must be one of"):
        PartiallyObservablePursuitEnv(collisions="bounce")
    with pytest.raises(ValueError, match="collision_reward"):
        PartiallyObservablePursuitEnv(collisions="penalized", collision_reward=float("nan"))


def test_prey_choice_table_is_the_shared_prey_policy():
    table = prey_choice_table().view(16, 13)
    assert (table[:, DIRECTION_COLUMNS] == STAY).all()  # the stay choice
    assert (table[15] == STAY).all()  # boxed in
    for mask in range(16):
        free = [d for d in range(4) if not mask >> d & 1]
        counts = torch.bincount(table[mask, :DIRECTION_COLUMNS], minlength=5).tolist()
        assert counts == [12 // len(free) if d in free else 0 for d in range(4)] + [
            0 if free else 12
        ]


# -- bad input (refused placements and actions: test_pursuit_envs.py) ---------------------------
def test_check_positions_names_the_entities():
    with pytest.raises(ValueError, match="batch, predator 0, prey"):
        check_positions(
            torch.zeros(2, 3, 2, dtype=torch.long),
            batch_size=torch.Size([2]),
            size=5,
            entities=["predator 0", "prey"],
        )


# -- against a plain-Python re-implementation of the documented rules ------------------------------
def _reference_step(positions, actions, scaled, stay, size, n_pred, timing="after_prey_moves"):
    """One step of the docstring's rules for one env, in plain Python; ``scaled``: its draws
    ``(column, stay coin, rank)`` as the env scales them, ``stay``: the stay coin's outcome."""

    def move(p, a):
        return ((p[0] + STEPS[a][0]) % size, (p[1] + STEPS[a][1]) % size)

    pred, prey = [tuple(p) for p in positions[:n_pred]], tuple(positions[n_pred])
    occupied = set(pred) | {prey}
    targets = [move(p, a) for p, a in zip(pred, actions, strict=True)]
    new = []
    for i, (p, t) in enumerate(zip(pred, targets, strict=True)):
        clash = t in occupied or any(t == u for j, u in enumerate(targets) if j != i)
        new.append(p if clash else t)

    def rewards_around(prey):
        sides = [move(prey, d) for d in range(4)]
        flanks = {N: (E, W), S: (E, W), E: (N, S), W: (N, S)}
        rewards = []
        for p in new:
            side = next((d for d in range(4) if sides[d] == p), None)
            ok = side is not None and all(sides[f] in new for f in flanks[side])
            rewards.append(25.0 if ok else 0.0)
        return rewards

    if timing == "before_prey_moves":
        rewards = rewards_around(prey)
    if not stay:
        free = [d for d in range(4) if move(prey, d) not in new]
        if free:
            prey = move(prey, free[scaled[0] * len(free) // DIRECTION_COLUMNS])
    if timing == "after_prey_moves":
        rewards = rewards_around(prey)
    sides = [move(prey, d) for d in range(4)]
    capture = all(s in new for s in sides)
    if capture:
        free = []
        for offset in range(1, size * size):
            cell = ((prey[0] + offset // size) % size, (prey[1] + offset % size) % size)
            if cell not in sides and cell not in new:
                free.append(cell)
        prey = free[scaled[2]]
    return [*new, prey], rewards, int(capture)


@pytest.mark.parametrize("timing", REWARD_TIMINGS)
@pytest.mark.parametrize(
    "size, n_pred, stay", [(7, 4, 0.2), (5, 4, 0.2), (4, 4, 0.5), (7, 5, 0.2), (6, 3, 0.2)]
)
def test_matches_a_plain_python_reference(size, n_pred, stay, timing):
    n, steps = 48, 80
    env = PartiallyObservablePursuitEnv(
        grid_size=size,
        n_predators=n_pred,
        prey_stay_probability=stay,
        reward_timing=timing,
        batch_size=(n,),
        seed=11,
    )
    td = env.reset()
    positions = env.positions.tolist()
    seen = set()
    for u, actions, out in steps_with_their_draws(env, td, steps, n_draws=3):
        scaled = (u * env._draw_scale).long()
        coin = u[1] < stay
        for b in range(n):
            positions[b], rewards, capture = _reference_step(
                positions[b],
                actions[b].tolist(),
                scaled[:, b].tolist(),
                bool(coin[b]),
                size,
                n_pred,
                timing,
            )
            seen.add((capture, max(rewards)))
            assert out["agents", "reward"][b, :, 0].tolist() == rewards
            assert out["captures"][b, 0].item() == capture
        assert env.positions.tolist() == [[list(p) for p in pos] for pos in positions]
        index, _ = zip(*(_expected_observation(p, size) for p in positions), strict=True)
        assert out["agents", "observation"].tolist() == list(index)
    if size <= 5:
        assert seen == {(0, 0.0), (0, 25.0), (1, 25.0)}  # every rule exercised


def _perceived_reward(digits):
    """Fig. 5c in a predator's own perceptions: prey near on a side, teammates near on both of
    the diagonals beside it."""
    flanks = {"E": ("NE", "SE"), "S": ("SE", "SW"), "W": ("SW", "NW"), "N": ("NW", "NE")}
    mates = set(digits[:-1])
    return any(
        digits[-1] == NEAR[side] and {NEAR[a], NEAR[b]} <= mates for side, (a, b) in flanks.items()
    )


def test_reward_is_a_function_of_the_predators_own_perceptions():
    env = PartiallyObservablePursuitEnv(batch_size=(500,), seed=4)
    td = env.reset()
    rewarded = 0
    for _ in range(40):
        td["agents", "action"] = torch.randint(0, 5, (500, 4))
        step = env.step(td)
        out, td = step["next"], env.step_mdp(step)
        quiet = out["captures"][:, 0] == 0  # after a capture the observation shows the new prey
        obs = out["agents", "observation"][quiet]
        expected = [
            [25.0 * _perceived_reward(decode_observation(int(o))) for o in row] for row in obs
        ]
        assert _rewards(out)[quiet].tolist() == expected
        rewarded += int((_rewards(out)[quiet] > 0).sum())
    assert rewarded > 0


def test_tensor_step_is_step():
    a, b = (PartiallyObservablePursuitEnv(batch_size=(64,), seed=9) for _ in range(2))
    td = a.reset()
    b.reset()
    actions = torch.Generator().manual_seed(2)
    for _ in range(30):
        action = torch.randint(0, 5, (64, 4), generator=actions)
        td["agents", "action"] = action
        step = a.step(td)
        out, td = step["next"], a.step_mdp(step)
        got = b.tensor_step(b.tensor_state(), action, b.tensor_draws(1)[0])
        b.set_tensor_state(got.state)
        assert torch.equal(got.observation, out["agents", "observation"])
        assert torch.equal(got.next_observation, got.observation)
        assert torch.equal(got.reward, _rewards(out))
        assert torch.equal(got.info["captures"], out["captures"][:, 0] == 1)
        assert got.terminated is None and got.done is None
    assert torch.equal(a._cells, b._cells)
