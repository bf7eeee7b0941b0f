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

    def _marks(self) -> dict[int, str]:
        return {self.cell: "R"}

    def _paint(self, image: np.ndarray) -> None:
        render.fill_cell(image, self.world, self.cell, render.ROBOT_RGB, self.cell_px, self.cell_px // 4)

    def render(self) -> str | np.ndarray | None:
        if self.render_mode == "ansi":
            return render.ansi_map(self.world, self._marks())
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
        reward, terminated = self.step_reward, False
        if self.object_status != self.held and cell == self.goal_cells[self.object_status]:
            self.object_status = self.held
            reward += self.pickup_reward
        elif self.object_status == self.held and cell == self.goal_cells[self.destination]:
            reward += self.place_reward
            terminated = True
        truncated = not terminated and self.steps >= self.max_steps
        return self._obs(), reward, terminated, truncated, {}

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
