"""Gymnasium environments on grid-world maps: the Explore and PickPlace tasks.

Both tasks share a :class:`~hel_torch.envs.world.World` (map + slip dynamics), available as
``env.unwrapped.world`` for learning, evaluation and planning.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from hel_torch.envs import render
from hel_torch.envs.world import N_ACTIONS, World


def pickplace_rule(
    next_cell: Any,
    held: Any,
    object_cell: Any,
    destination_cell: Any,
    step_reward: float = -1.0,
    pickup_reward: float = 10.0,
    place_reward: float = 10.0,
) -> tuple[Any, Any, Any]:
    """The Pickup-and-Place reward and termination rule (paper §5.3.2), applied after a move.

    ``next_cell`` is the cell the robot has just moved to and ``held`` whether it held the object
    *before* the move. The step costs ``step_reward`` (-1); entering ``object_cell`` while not
    holding the object picks it up (+``pickup_reward``, so +9 in all); entering
    ``destination_cell`` while holding it places it (+``place_reward``) and ends the episode.
    Returns ``(held_after, reward, placed)``.

    Pure and elementwise: Python scalars (what :class:`PickPlaceEnv` passes) and numpy arrays
    (what :class:`PickPlaceSimulator` passes) go through the same expression, so the planner's
    model of the task is the env's rule itself, not a copy of it.
    """
    picked = (held ^ True) & (next_cell == object_cell)
    placed = held & (next_cell == destination_cell)
    reward = step_reward + pickup_reward * picked + place_reward * placed
    return held | picked, reward, placed


class GridEnv(gym.Env):
    """Shared machinery: the world, the action space, seeding and rendering."""

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 8}

    def __init__(
        self,
        map_file: str | Path = "household_10x10",
        slip: float = 0.2,
        render_mode: str | None = None,
        cell_px: int | None = None,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.world = World.from_map(map_file, slip=slip)
        self.render_mode = render_mode
        self.cell_px = cell_px or render.default_cell_px(self.world)
        self.action_space = spaces.Discrete(N_ACTIONS)
        self.cell = self.world.start_cell
        self._background: np.ndarray | None = None

    def _move(self, action: Any) -> int:
        a = int(action)
        if not 0 <= a < N_ACTIONS:
            raise ValueError(f"action must be in 0..{N_ACTIONS - 1}, got {action!r}")
        self.cell = self.world.step_cell(self.cell, a, self.np_random)
        return self.cell

    # What the marks of the ansi picture mean (its legend line).
    mark_key = {"R": "robot"}

    def _marks(self) -> dict[int, str]:
        return {self.cell: "R"}

    def _paint(self, image: np.ndarray) -> None:
        render.fill_cell(image, self.world, self.cell, render.ROBOT_RGB, self.cell_px, self.cell_px // 4)

    def render(self) -> str | np.ndarray | None:
        if self.render_mode == "ansi":
            return render.ansi_map(self.world, self._marks(), self.mark_key)
        if self.render_mode == "rgb_array":
            if self._background is None:
                self._background = render.draw_world(self.world, self.cell_px)
            image = self._background.copy()
            self._paint(image)
            return image
        return None


class ExploreEnv(GridEnv):
    """Explore: task-free, lifelong exploration of a grid world (phase 1, paper §5.1).

    ## Description
    A robot moves through a house of rooms joined by doorways. There is no task: the agent
    explores out of curiosity and learns a model of the world.

    ## Action Space
    ``Discrete(4)``: 0 up, 1 down, 2 left, 3 right. With probability ``1 - slip`` the robot moves
    as intended, otherwise perpendicular (``slip/2`` each side); walls block.

    ## Observation
    ``Discrete(n_cells)``: the robot's cell (``env.unwrapped.world.rc(cell)`` gives row, col).

    ## Rewards
    Always 0.

    ## Termination
    Never terminates and never truncates: a run is one lifelong stream of steps.

    ## Registered Configurations
    ``hel_torch/HouseholdExplore-10x10-v0``, ``hel_torch/HouseholdExplore-20x20-v0``,
    ``hel_torch/FourRooms-v0``. Any map: ``gymnasium.make(id, map_file="my_map.txt")``.
    """

    def __init__(self, map_file: str | Path = "household_10x10", slip: float = 0.2, **kwargs: Any):
        super().__init__(map_file, slip, **kwargs)
        self.observation_space = spaces.Discrete(self.world.n_cells)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[int, dict]:
        super().reset(seed=seed)
        self.cell = self.world.start_cell
        return self.cell, {}

    def step(self, action: Any) -> tuple[int, float, bool, bool, dict]:
        return self._move(action), 0.0, False, False, {}


class PickPlaceEnv(GridEnv):
    """Pickup-and-Place: carry an object from one goal cell to another (phase 2, paper §5.3.2).

    ## Description
    The object lies on one goal cell, the destination is another. The robot picks the object up
    by entering its cell and places it by entering the destination while holding it.

    ## Action Space
    ``Discrete(4)`` with the same slip dynamics as :class:`ExploreEnv`.

    ## Observation
    ``Tuple(Discrete(n_cells), Discrete(n_goals + 1), Discrete(n_goals))``: the robot's cell,
    the object status (``i`` = lying on goal ``i`` of ``world.goal_names``, ``n_goals`` = held),
    and the destination goal index.

    ## Rewards
    ``step_reward`` (-1) on every step; in addition ``pickup_reward`` (+10) on the step that
    first reaches the object's cell, and ``place_reward`` (+10) on the step that reaches the
    destination while holding it. The step cost applies on those steps too (so they give +9).

    ## Termination
    Terminates when the object is placed; truncated after ``max_steps`` (400) steps.

    ## Starting State
    The robot at the map's start ((1, 1) on Household). ``object_at`` / ``destination`` fix the
    goals by name (the paper's instance: ``object_at="g5", destination="g9"``); left ``None``
    they are drawn at reset, uniformly among distinct pairs (paper §5.1). ``reset(options=
    {"object_at": ..., "destination": ...})`` overrides both for one episode.

    ## Registered Configurations
    ``hel_torch/HouseholdPickPlace-10x10-v0``, ``hel_torch/HouseholdPickPlace-20x20-v0``.
    """

    def __init__(
        self,
        map_file: str | Path = "household_10x10",
        slip: float = 0.2,
        object_at: str | None = None,
        destination: str | None = None,
        max_steps: int = 400,
        step_reward: float = -1.0,
        pickup_reward: float = 10.0,
        place_reward: float = 10.0,
        **kwargs: Any,
    ):
        super().__init__(map_file, slip, **kwargs)
        self.goals = self.world.goal_names
        if len(self.goals) < 2:
            raise ValueError(f"PickPlace needs at least two goals on the map, found {len(self.goals)}")
        self.goal_cells = [self.world.subgoals[g] for g in self.goals]
        self.fixed_object = self._goal_index("object_at", object_at)
        self.fixed_destination = self._goal_index("destination", destination)
        self.max_steps = int(max_steps)
        self.step_reward = float(step_reward)
        self.pickup_reward = float(pickup_reward)
        self.place_reward = float(place_reward)
        self.held = len(self.goals)
        self.observation_space = spaces.Tuple(
            (spaces.Discrete(self.world.n_cells), spaces.Discrete(self.held + 1), spaces.Discrete(self.held))
        )
        self.object_status = 0
        self.destination = 1
        self.steps = 0

    def _goal_index(self, field: str, name: str | None) -> int | None:
        if name is None:
            return None
        if name not in self.goals:
            raise ValueError(f"{field}: unknown goal {name!r}; the map has {', '.join(self.goals)}")
        return self.goals.index(name)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[tuple, dict]:
        super().reset(seed=seed)
        options = options or {}
        obj, dest = self.fixed_object, self.fixed_destination
        if "object_at" in options:
            obj = self._goal_index("object_at", options["object_at"])
        if "destination" in options:
            dest = self._goal_index("destination", options["destination"])
        if obj is None:
            obj = int(self.np_random.choice([g for g in range(self.held) if g != dest]))
        if dest is None:
            dest = int(self.np_random.choice([g for g in range(self.held) if g != obj]))
        if obj == dest:
            raise ValueError(f"object and destination must differ, both are {self.goals[obj]}")
        self.cell = self.world.start_cell
        self.object_status, self.destination, self.steps = obj, dest, 0
        return self._obs(), {}

    def _obs(self) -> tuple[int, int, int]:
        return (self.cell, self.object_status, self.destination)

    def step(self, action: Any) -> tuple[tuple, float, bool, bool, dict]:
        cell = self._move(action)
        self.steps += 1
        held = self.object_status == self.held
        object_cell = -1 if held else self.goal_cells[self.object_status]
        now_held, reward, placed = pickplace_rule(
            cell,
            held,
            object_cell,
            self.goal_cells[self.destination],
            self.step_reward,
            self.pickup_reward,
            self.place_reward,
        )
        if now_held:
            self.object_status = self.held
        terminated = bool(placed)
        truncated = not terminated and self.steps >= self.max_steps
        return self._obs(), float(reward), terminated, truncated, {}

    mark_key = {"R": "robot", "@": "robot holding the object", "O": "object", "X": "destination"}

    def _marks(self) -> dict[int, str]:
        marks = {self.goal_cells[self.destination]: "X"}
        if self.object_status != self.held:
            marks[self.goal_cells[self.object_status]] = "O"
        marks[self.cell] = "@" if self.object_status == self.held else "R"
        return marks

    def _paint(self, image: np.ndarray) -> None:
        px = self.cell_px
        render.fill_cell(image, self.world, self.goal_cells[self.destination], render.DESTINATION_RGB, px)
        if self.object_status != self.held:
            render.fill_cell(image, self.world, self.goal_cells[self.object_status], render.OBJECT_RGB, px)
        super()._paint(image)
        if self.object_status == self.held:
            render.fill_cell(image, self.world, self.cell, render.OBJECT_RGB, px, px // 3)


# Task status of a PickPlaceSimulator state.
NOT_HELD, HELD, PLACED = 0, 1, 2


class _ConstantDraws:
    """Stands in for a generator whose uniform draws all equal ``u``, so that
    :meth:`World.step_cells` takes one chosen slip outcome everywhere (used to tabulate it)."""

    def __init__(self, u: float):
        self.u = u

    def random(self, shape: Any = None) -> np.ndarray:
        return np.full(shape, self.u)


class PickPlaceSimulator:
    """The PickPlace task as a generative model over task states, for planning (paper §5.3.2).

    A task state is (robot cell, status) with status :data:`NOT_HELD`, :data:`HELD` or
    :data:`PLACED`, encoded as the integer ``status * n_cells + cell`` (``n_states = 3 n_cells``);
    placed states are terminal (absorbing, reward 0). Object and destination are fixed: one
    simulator models one task instance. Time (the 400-step truncation) is the planner's business.

    The dynamics are the env's, in two forms of one rule:

    * :meth:`step`, batched: :meth:`World.step_cells` (the env's slip dynamics, one uniform draw
      per robot) followed by :func:`pickplace_rule` on arrays;
    * outcome tables ``next_state``, ``reward``, ``done``, each ``[n_states, 4, 3]``, indexed by
      the slip outcome (0 as intended, 1 and 2 the perpendicular slips), built once by passing
      every (state, action, outcome) through the same two functions. A tight loop (MCTS rollouts)
      draws ``u`` uniform and looks up outcome :meth:`outcome_of` ``(u) = [u >= 1 - slip] +
      [u >= 1 - slip/2]``, World's own thresholds, so one uniform gives the same next state as
      ``step_cells`` with that draw (tested draw for draw).
    """

    def __init__(
        self,
        world: World,
        object_cell: int,
        destination_cell: int,
        step_reward: float = -1.0,
        pickup_reward: float = 10.0,
        place_reward: float = 10.0,
    ):
        if object_cell == destination_cell:
            raise ValueError(f"object and destination must differ, both are cell {object_cell}")
        self.world = world
        self.n_cells = n = world.n_cells
        self.n_states = 3 * n
        self.object_cell, self.destination_cell = int(object_cell), int(destination_cell)
        self.rewards = (float(step_reward), float(pickup_reward), float(place_reward))
        self.slip = world.slip
        self.thresholds = (1.0 - world.slip, 1.0 - world.slip / 2)
        self.outcome_probs = np.array([1.0 - world.slip, world.slip / 2, world.slip / 2])

        live = 2 * n  # NOT_HELD and HELD states
        cells = np.tile(np.arange(n), 2)[:, None].repeat(N_ACTIONS, 1)  # [2n, 4]
        held = (np.arange(live) >= n)[:, None]
        actions = np.broadcast_to(np.arange(N_ACTIONS), cells.shape)
        self.next_state = np.empty((self.n_states, N_ACTIONS, 3), dtype=np.int64)
        self.reward = np.zeros((self.n_states, N_ACTIONS, 3))
        self.done = np.ones((self.n_states, N_ACTIONS, 3), dtype=bool)
        # One representative uniform per slip outcome: 0 moves as intended, 1 - slip slips first
        # way, 1 - slip/2 the second way (with slip = 0 the slips are never drawn).
        for o, u in enumerate((0.0, *self.thresholds)):
            next_cells = world.step_cells(cells, actions, _ConstantDraws(u))
            self.next_state[:live, :, o], self.reward[:live, :, o], self.done[:live, :, o] = self._apply_rule(
                next_cells, held
            )
        self.next_state[live:] = np.arange(live, self.n_states)[:, None, None]  # placed: absorbing

    @classmethod
    def from_env(cls, env: PickPlaceEnv) -> PickPlaceSimulator:
        """The task of ``env``'s current episode (after ``reset``), with its world and rewards."""
        env = env.unwrapped
        obj = env.goal_cells[env.object_status] if env.object_status != env.held else -1
        if obj < 0:
            raise ValueError("from_env needs an episode whose object has not been picked up yet")
        return cls(
            env.world, obj, env.goal_cells[env.destination], env.step_reward, env.pickup_reward, env.place_reward
        )

    def _apply_rule(self, next_cells: np.ndarray, held: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        held_after, reward, placed = pickplace_rule(
            next_cells, held, self.object_cell, self.destination_cell, *self.rewards
        )
        status = np.where(placed, PLACED, np.where(held_after, HELD, NOT_HELD))
        return status * self.n_cells + next_cells, np.broadcast_to(reward, next_cells.shape), placed

    # -- states -----------------------------------------------------------------------------------
    def state(self, cell: int, status: int = NOT_HELD) -> int:
        """The integer task state of (cell, status)."""
        return int(status) * self.n_cells + int(cell)

    def state_of_env(self, env: PickPlaceEnv) -> int:
        """The task state of ``env``'s current robot cell and object status."""
        env = env.unwrapped
        return self.state(env.cell, HELD if env.object_status == env.held else NOT_HELD)

    def cell_status(self, state: int) -> tuple[int, int]:
        """(cell, status) of an integer task state."""
        status, cell = divmod(int(state), self.n_cells)
        return cell, status

    def outcome_of(self, u: float) -> int:
        """The slip outcome of a uniform draw ``u`` (World's thresholds)."""
        return int(u >= self.thresholds[0]) + int(u >= self.thresholds[1])

    # -- dynamics ---------------------------------------------------------------------------------
    def step(
        self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance many task states at once: ``(next_states, rewards, done)``.

        The move is :meth:`World.step_cells` (one draw per state, terminal states included, so the
        generator advances as in ``step_cells``), then :func:`pickplace_rule`. Placed states stay
        put with reward 0 and ``done``.
        """
        states = np.asarray(states, dtype=np.int64)
        status, cells = np.divmod(states, self.n_cells)
        next_cells = self.world.step_cells(cells, np.asarray(actions, dtype=np.int64), rng)
        next_states, rewards, placed = self._apply_rule(next_cells, status == HELD)
        terminal = status == PLACED
        return np.where(terminal, states, next_states), np.where(terminal, 0.0, rewards), terminal | placed

    def optimal_values(self, horizon: int, gamma: float = 1.0) -> np.ndarray:
        """Exact finite-horizon dynamic programming on the true task model: ``V[h, s]``, the best
        expected (γ-discounted, by default undiscounted) return from ``s`` with ``h`` steps left,
        ``h = 0..horizon``. ``V[horizon, start]`` is the optimal return of an episode."""
        values = np.zeros((horizon + 1, self.n_states))
        continuing = ~self.done
        for h in range(1, horizon + 1):
            backup = self.reward + gamma * continuing * values[h - 1][self.next_state]  # [S, 4, 3]
            values[h] = (backup @ self.outcome_probs).max(1)
        return values

    def optimal_return(self, state: int, horizon: int, gamma: float = 1.0) -> float:
        """The optimal expected return from ``state`` with ``horizon`` steps left (see :meth:`optimal_values`)."""
        return float(self.optimal_values(horizon, gamma)[horizon, state])
