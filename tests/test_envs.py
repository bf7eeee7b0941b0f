"""The gymnasium environments: API conformance, determinism, rendering, task rules."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import hel_torch
from hel_torch.envs import ENV_IDS, env_world, world_name

ALL_IDS = sorted(ENV_IDS)


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_registered_and_checked_by_gymnasium(env_id):
    env = gym.make(env_id)
    check_env(env.unwrapped)
    env.close()


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_env_world_is_the_world_the_env_runs_on(env_id):
    """What sweeps, hel-plan and the benchmarks rebuild from a run's config is the dynamics gymnasium.make steps:
    the id's own map, or the map file in its place (and the name follows the map that was run)."""
    for map_file in (None, "household_2x2"):
        kwargs = {"slip": 0.1} | ({"map_file": map_file} if map_file else {})
        env = gym.make(env_id, **kwargs)
        world = env_world(env_id, map_file, slip=0.1)
        assert np.array_equal(world.transition_matrix(), env.unwrapped.world.transition_matrix())
        assert world_name(env_id, map_file) == (map_file or env_id.split("/")[1])
        env.close()


def test_env_world_refuses_an_unknown_id_by_name():
    with pytest.raises(ValueError, match="unknown env id 'hel_torch/Nowhere-v0'"):
        env_world("hel_torch/Nowhere-v0", slip=0.2)


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_same_seed_same_rollout(env_id):
    def rollout(seed):
        env = gym.make(env_id)
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        trace = [obs]
        for _ in range(300):
            obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            trace.append((obs, reward, terminated, truncated))
            if terminated or truncated:
                obs, _ = env.reset()
                trace.append(obs)
        return trace

    assert rollout(7) == rollout(7)
    assert rollout(7) != rollout(8)


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_render_modes(env_id):
    text_env = gym.make(env_id, render_mode="ansi")
    text_env.reset(seed=0)
    text = text_env.render()
    world = text_env.unwrapped.world
    rows, cols = world.map.shape
    lines = text.splitlines()
    grid, legend = lines[:rows], lines[rows:]
    assert all(len(line) == cols for line in grid) and legend
    r, c = world.map.start
    assert grid[r][c] == "R" and "R=robot" in legend[-1]
    # every goal and door by its own marker, and the legend says which label each marker is
    for label in world.map.labels:
        assert grid[label.row][label.col] in (label.char, "O", "X")
        assert f"{label.char}={label.name}" in " ".join(legend).split()

    image_env = gym.make(env_id, render_mode="rgb_array")
    image_env.reset(seed=0)
    image = image_env.render()
    px = image_env.unwrapped.cell_px
    assert image.dtype == np.uint8 and image.shape == (rows * px, cols * px, 3)
    robot = image[r * px + px // 2, c * px + px // 2]
    assert tuple(robot) == hel_torch.envs.render.ROBOT_RGB
    assert tuple(image[0, 0]) == hel_torch.envs.render.WALL_RGB

    moving = gym.make(env_id, render_mode="rgb_array", slip=0.0)
    moving.reset(seed=0)
    before = moving.render()
    moving.step(1)  # down, no slip: the start's lower neighbour is free on every map
    after = moving.render()
    centre = lambda img, row, col: tuple(img[row * px + px // 2, col * px + px // 2])  # noqa: E731
    assert centre(before, r, c) == hel_torch.envs.render.ROBOT_RGB != centre(after, r, c)
    assert centre(after, r + 1, c) == hel_torch.envs.render.ROBOT_RGB


def test_bad_render_mode_is_refused():
    with pytest.raises(ValueError, match="render_mode"):
        hel_torch.envs.ExploreEnv("fourrooms", render_mode="svg")


def test_explore_never_ends_and_pays_nothing():
    env = gym.make("hel_torch/HouseholdExplore-10x10-v0")
    env.reset(seed=0)
    for action in np.random.default_rng(0).integers(0, 4, size=2000):
        _, reward, terminated, truncated, _ = env.step(action)
        assert reward == 0.0 and not terminated and not truncated


def _walk_to(env, target_cell, rng_seed=0, limit=5000):
    """Drive the robot to a cell along a shortest path, re-planning after every slip."""
    world = env.unwrapped.world
    n = world.n_cells
    # Breadth-first distances to the target over deterministic moves.
    dist = np.full(n, np.inf)
    dist[target_cell] = 0
    frontier = [target_cell]
    while frontier:
        nxt = []
        for cell in frontier:
            for s in np.flatnonzero((world.move == cell).any(axis=1)):
                if dist[s] == np.inf:
                    dist[s] = dist[cell] + 1
                    nxt.append(s)
        frontier = nxt
    rewards = []
    for _ in range(limit):
        cell = env.unwrapped.cell
        if cell == target_cell:
            return rewards
        action = int(np.argmin(dist[world.move[cell]]))
        _, reward, terminated, truncated, _ = env.step(action)
        rewards.append((reward, terminated, truncated))
        if terminated or truncated:
            return rewards
    raise AssertionError("did not reach the target")


def test_pickplace_rewards_and_termination():
    env = gym.make("hel_torch/HouseholdPickPlace-10x10-v0", object_at="g5", destination="g9", slip=0.0)
    obs, _ = env.reset(seed=0)
    pp = env.unwrapped
    g5, g9 = pp.goals.index("g5"), pp.goals.index("g9")
    assert obs == (pp.world.start_cell, g5, g9)

    to_object = _walk_to(env, pp.world.subgoals["g5"])
    assert [r for r, _, _ in to_object[:-1]] == [-1.0] * (len(to_object) - 1)
    assert to_object[-1] == (-1.0 + 10.0, False, False)
    assert env.unwrapped.object_status == pp.held

    to_destination = _walk_to(env, pp.world.subgoals["g9"])
    assert all(r == -1.0 and not t for r, t, _ in to_destination[:-1])
    assert to_destination[-1] == (-1.0 + 10.0, True, False)
    total = sum(r for r, _, _ in to_object + to_destination)
    steps = len(to_object) + len(to_destination)
    assert total == -steps + 20


def test_pickplace_truncates_at_400():
    env = gym.make("hel_torch/HouseholdPickPlace-10x10-v0", object_at="g9", destination="g5")
    env.reset(seed=0)
    for t in range(1, 401):
        _, reward, terminated, truncated, _ = env.step(0)  # bump into the top wall
        assert reward == -1.0 and not terminated
        assert truncated == (t == 400)


def test_pickplace_draws_distinct_goals_and_takes_options():
    env = gym.make("hel_torch/HouseholdPickPlace-20x20-v0")
    pairs = {env.reset(seed=s)[0][1:] for s in range(200)}
    assert all(obj != dest for obj, dest in pairs)
    assert len(pairs) > 30
    obs, _ = env.reset(seed=0, options={"object_at": "g1", "destination": "g10"})
    assert obs[1:] == (0, 9)
    with pytest.raises(ValueError, match="unknown goal 'g11'"):
        env.reset(options={"object_at": "g11"})
    with pytest.raises(ValueError, match="must differ"):
        env.reset(options={"object_at": "g2", "destination": "g2"})


@pytest.mark.parametrize("env_id", ["hel_torch/FourRooms-v0", "hel_torch/HouseholdExplore-20x20-v0"])
def test_policy_arrows_show_their_direction(env_id):
    """Each primitive choice is an arrow: a shaft through the cell's centre and, at the front end, a head at
    least three pixels wide; so the four directions cannot be confused (a bare tick from the centre could)."""
    from hel_torch.envs.render import ARROW_RGB, POLICY_MIN_CELL_PX, draw_policy

    world = gym.make(env_id).unwrapped.world
    cells = range(0, world.n_cells, max(1, world.n_cells // 40))
    choices = {cell: cell % 4 for cell in cells}
    image = draw_policy(world, np.ones(world.n_cells, dtype=bool), world.start_cell, choices)
    px = image.shape[0] // world.map.shape[0]
    assert px >= POLICY_MIN_CELL_PX  # the 20x20 map's 4 pixels a cell would hold no head
    for cell, action in choices.items():
        r, c = world.rc(cell)
        ys, xs = np.nonzero((image[r * px : (r + 1) * px, c * px : (c + 1) * px] == ARROW_RGB).all(-1))
        dr, dc = ((-1, 0), (1, 0), (0, -1), (0, 1))[action]
        forward = dr * (ys - px // 2) + dc * (xs - px // 2)  # how far ahead of the centre each pixel is
        assert forward.min() < 0 < forward.max(), (cell, action)  # the shaft runs through the centre
        widths = np.bincount(forward - forward.min())
        widest = int(np.argmax(widths)) + forward.min()
        assert widths.max() >= 3 and widest > 0, (cell, action)  # the head is wide, and in front
