"""The worlds' structure and dynamics: rooms, doorways, walls, Q(s'|s, a), the batched step."""

import gymnasium as gym
import numpy as np
import pytest

from hel_torch.envs import World

# SPEC "The worlds": doorway -> the two rooms it joins.
HOUSEHOLD_DOORS = {
    "D1": (1, 4),
    "D2": (1, 2),
    "D3": (2, 3),
    "D4": (2, 5),
    "D5": (3, 6),
    "D6": (4, 5),
    "D7": (5, 8),
    "D8": (6, 9),
    "D9": (7, 8),
    "D10": (8, 9),
}
SIZES = {"household_10x10": 10, "household_20x20": 20}


@pytest.fixture(scope="module", params=sorted(SIZES))
def household(request):
    return World.from_map(request.param), SIZES[request.param]


def reachable_from(world, cell):
    seen = {cell}
    frontier = [cell]
    while frontier:
        frontier = [n for c in frontier for n in world.move[c] if n not in seen and not seen.add(n)]
    return seen


def test_household_geometry(household):
    world, n = household
    assert world.map.shape == (3 * n + 4, 3 * n + 4)
    assert world.n_rooms == 9
    assert world.n_cells == 9 * n * n + 10
    for room in range(1, 10):
        cells = world.room_cells(room)
        assert len(cells) == n * n
        rows, cols = world.cell_rc[cells].T
        row_band, col_band = divmod(room - 1, 3)
        assert rows.min() == row_band * (n + 1) + 1 and rows.max() == row_band * (n + 1) + n
        assert cols.min() == col_band * (n + 1) + 1 and cols.max() == col_band * (n + 1) + n
    assert world.rc(world.start_cell) == (1, 1) and world.room(world.start_cell) == 1


def test_household_doorways_join_exactly_their_rooms(household):
    world, n = household
    assert world.doors == HOUSEHOLD_DOORS
    for name, rooms in HOUSEHOLD_DOORS.items():
        cell = world.subgoals[name]
        assert world.room(cell) == 0
        neighbours = {c for c in world.move[cell] if c != cell}
        assert len(neighbours) == 2
        assert sorted(world.room(c) for c in neighbours) == list(rooms)
        r, c = world.rc(cell)
        along = c if rooms[1] - rooms[0] == 3 else r  # vertical neighbour rooms: door in a row wall
        offset = (along - 1) % (n + 1)
        assert offset not in ((n - 1) // 2, n // 2), f"{name} is centred in its wall"
    # Walls are solid everywhere else: adjacent free cells of different rooms do not exist.
    room_links = set()
    for cell in range(world.n_cells):
        for nxt in world.move[cell]:
            a, b = world.room(cell), world.room(nxt)
            if a and b:
                assert a == b, "two rooms touch without a doorway"
            elif a or b:
                room_links.add((cell if a == 0 else nxt, max(a, b)))
    joined = {
        tuple(sorted(r for d, r in room_links if d == cell))
        for cell in world.subgoals.values()
        if world.room(cell) == 0
    }
    assert joined == set(HOUSEHOLD_DOORS.values())
    assert (4, 7) not in joined and (5, 6) not in joined


def test_household_goals(household):
    world, _ = household
    assert world.goal_names == tuple(f"g{i}" for i in range(1, 11))
    for i in range(1, 10):
        assert world.room(world.subgoals[f"g{i}"]) == i
    assert world.room(world.subgoals["g10"]) == 5
    goal_cells = {world.subgoals[g] for g in world.goal_names}
    assert len(goal_cells) == 10 and world.start_cell not in goal_cells


def test_every_cell_reachable_from_start(household):
    world, _ = household
    assert len(reachable_from(world, world.start_cell)) == world.n_cells


def test_fourrooms():
    world = World.from_map("fourrooms")
    assert world.map.shape == (13, 13) and world.n_rooms == 4 and world.n_cells == 104
    assert world.doors == {"H1": (1, 2), "H2": (1, 3), "H3": (2, 4), "H4": (3, 4)}
    assert len(reachable_from(world, world.start_cell)) == world.n_cells


@pytest.mark.parametrize("map_name", ["fourrooms", "household_10x10"])
def test_walls_block(map_name):
    world = World.from_map(map_name)
    walls = world.map.walls
    for cell in range(world.n_cells):
        r, c = world.rc(cell)
        for action, (dr, dc) in enumerate([(-1, 0), (1, 0), (0, -1), (0, 1)]):
            expected = cell if walls[r + dr, c + dc] else world.cell(r + dr, c + dc)
            assert world.move[cell, action] == expected
    # Pushing into the corner: from the start, up and left keep the robot in place.
    assert world.move[world.start_cell, 0] == world.start_cell
    assert world.move[world.start_cell, 2] == world.start_cell


@pytest.mark.parametrize("map_name", sorted(SIZES) + ["fourrooms"])
def test_true_transitions_are_distributions(map_name):
    world = World.from_map(map_name, slip=0.2)
    next_cells, probs = world.true_transitions()
    assert next_cells.shape == probs.shape == (world.n_cells, 4, 3)
    np.testing.assert_allclose(probs.sum(-1), 1.0, atol=1e-12)
    assert (probs >= 0).all()
    # Each listed next cell appears once per (s, a).
    for k in range(3):
        for j in range(k):
            dup = (next_cells[..., k] == next_cells[..., j]) & (probs[..., k] > 0) & (probs[..., j] > 0)
            assert not dup.any()
    # Corner start, action up: stays with 0.8 + 0.1 (left slip blocked), right with 0.1.
    s = world.start_cell
    dense = world.transition_matrix()[s, 0]
    assert dense[s] == pytest.approx(0.9) and dense[world.move[s, 3]] == pytest.approx(0.1)


def chi_square_per_dof(counts, expected_probs):
    """Pearson's statistic over (s, a) rows with total count N each, divided by its dof."""
    total = counts.sum(-1, keepdims=True)
    expected = expected_probs * total
    mask = expected_probs > 0
    assert counts[~mask].sum() == 0, "an outcome Q says is impossible happened"
    stat = (((counts - expected) ** 2)[mask] / expected[mask]).sum()
    dof = (mask.sum(-1) - 1).sum()
    return stat / dof


def test_step_matches_true_transitions_empirically():
    """env.step from every (s, a) of FourRooms, 1000 times each, against Q (seed fixed).

    Pearson's chi-square per degree of freedom is ~1 under Q (dof ~ 600, sd ~0.06): we accept
    0.75..1.25, and every frequency within 0.06 of its probability (~5 sd). A wrong slip or a
    wrong direction table moves the statistic by orders of magnitude.
    """
    env = gym.make("hel_torch/FourRooms-v0").unwrapped
    env.reset(seed=123)
    world = env.world
    next_cells, probs = world.true_transitions()
    samples = 1000
    counts = np.zeros(next_cells.shape)
    for s in range(world.n_cells):
        for a in range(4):
            outcomes = []
            for _ in range(samples):
                env.cell = s
                outcomes.append(env.step(a)[0])
            outcomes = np.array(outcomes)
            counts[s, a] = [(outcomes == n).sum() if p > 0 else 0 for n, p in zip(next_cells[s, a], probs[s, a])]
            assert counts[s, a].sum() == samples
    assert 0.75 < chi_square_per_dof(counts, probs) < 1.25
    assert np.abs(counts / samples - probs).max() < 0.06


def test_batched_step_matches_true_transitions_empirically():
    world = World.from_map("household_10x10")
    rng = np.random.default_rng(5)
    next_cells, probs = world.true_transitions()
    samples = 400
    cells = np.repeat(np.arange(world.n_cells), 4 * samples)
    actions = np.tile(np.repeat(np.arange(4), samples), world.n_cells)
    outcome = world.step_cells(cells, actions, rng).reshape(world.n_cells, 4, samples)
    counts = (outcome[..., None, :] == next_cells[..., :, None]).sum(-1) * (probs > 0)
    assert (counts.sum(-1) == samples).all()
    assert 0.85 < chi_square_per_dof(counts, probs) < 1.15


def test_batched_step_equals_scalar_step_draw_for_draw():
    world = World.from_map("household_20x20")
    rng = np.random.default_rng(0)
    cells = rng.integers(0, world.n_cells, size=5000)
    actions = rng.integers(0, 4, size=5000)
    batched = world.step_cells(cells, actions, np.random.default_rng(42))
    scalar_rng = np.random.default_rng(42)
    scalar = [world.step_cell(int(c), int(a), scalar_rng) for c, a in zip(cells, actions)]
    np.testing.assert_array_equal(batched, scalar)
    # And the env's own step takes the same path.
    env = gym.make("hel_torch/HouseholdExplore-20x20-v0").unwrapped
    env.reset(seed=9)
    env_rng = np.random.default_rng(9)
    cell = world.start_cell
    for a in actions[:500]:
        cell = world.step_cell(cell, int(a), env_rng)
        assert env.step(a)[0] == cell


def test_slip_out_of_range_is_refused():
    with pytest.raises(ValueError, match="slip"):
        World.from_map("fourrooms", slip=1.5)
