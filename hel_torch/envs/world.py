"""The dynamics of a grid world: cells, rooms, subgoals, slip, and the true Q(s'|s, a).

A :class:`World` is what learning, evaluation and planning need from an environment; every
env of this package holds one as ``env.unwrapped.world``. Cells are the free squares of the
map (doorways included), indexed 0..n_cells-1 in row-major order.

Dynamics (SPEC "The worlds"): an action moves in its direction with probability ``1 - slip``,
otherwise in one of the two perpendicular directions (``slip / 2`` each); a move into a wall
leaves the robot where it is. :meth:`World.step_cells` (many robots) and :meth:`World.step_cell`
(one robot, what ``env.step`` calls) are the two forms of this rule; they consume the generator
identically and are tested to agree draw for draw.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hel_torch.envs.gridmap import GridMap, load_map

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
ACTION_NAMES = ("up", "down", "left", "right")
N_ACTIONS = 4
_DELTAS = np.array([(-1, 0), (1, 0), (0, -1), (0, 1)], dtype=np.int64)
# The two directions perpendicular to each action, in the order slip picks them.
_PERPENDICULAR = np.array([(LEFT, RIGHT), (LEFT, RIGHT), (UP, DOWN), (UP, DOWN)], dtype=np.int64)


class World:
    """A validated map plus slip dynamics, with array views for learning and planning.

    Attributes:
        map: the parsed :class:`~hel_torch.envs.gridmap.GridMap`.
        slip: probability that a move goes perpendicular to the intended direction.
        n_cells: number of free cells (the size of the ``Discrete`` observation).
        cell_rc: ``[n_cells, 2]`` (row, col) of each cell.
        rc_cell: ``[rows, cols]`` cell index of each square, -1 on walls.
        cell_room: ``[n_cells]`` room number of each cell (1..n_rooms), 0 on doorways.
        start_cell: the start cell.
        subgoals: label name -> cell, in legend order (goals g1.. then doors D1.. on Household).
        doors: door name -> the two rooms it joins (smaller first).
        neighbours: ``[n_cells, 4]`` the cell next to each one in each direction, -1 where a wall is.
        move: ``[n_cells, 4]`` the cell reached by moving in each direction (walls block).
    """

    def __init__(self, grid_map: GridMap, slip: float = 0.2):
        if not 0.0 <= slip <= 1.0:
            raise ValueError(f"slip must be in [0, 1], got {slip}")
        self.map = grid_map
        self.slip = float(slip)
        free = ~grid_map.walls
        self.cell_rc = np.argwhere(free).astype(np.int64)
        self.n_cells = len(self.cell_rc)
        self.rc_cell = np.full(grid_map.shape, -1, dtype=np.int64)
        self.rc_cell[free] = np.arange(self.n_cells)
        self.cell_room = grid_map.room_grid[free].astype(np.int64)
        self.n_rooms = grid_map.n_rooms
        self.start_cell = int(self.rc_cell[grid_map.start])
        self.subgoals = {lab.name: int(self.rc_cell[lab.row, lab.col]) for lab in grid_map.labels}
        self.goal_names = tuple(lab.name for lab in grid_map.labels if lab.kind == "goal")
        self.door_names = tuple(lab.name for lab in grid_map.labels if lab.kind == "door")
        self.doors = {}
        for name in self.door_names:
            r, c = self.cell_rc[self.subgoals[name]]
            rooms = {int(grid_map.room_grid[r + dr, c + dc]) for dr, dc in _DELTAS} - {0}
            self.doors[name] = tuple(sorted(rooms))

        target = self.cell_rc[:, None, :] + _DELTAS[None, :, :]  # [n, 4, 2]
        self.neighbours = self.rc_cell[target[..., 0], target[..., 1]]
        self.move = np.where(self.neighbours >= 0, self.neighbours, np.arange(self.n_cells)[:, None])
        # Direction actually taken, by action, for each of the three outcomes of the slip rule.
        self._outcome_dirs = np.concatenate([np.arange(N_ACTIONS)[:, None], _PERPENDICULAR], axis=1)
        self._outcome_probs = np.array([1.0 - self.slip, self.slip / 2, self.slip / 2])
        self._move_list = self.move.tolist()
        self._dir_list = self._outcome_dirs.tolist()

    @classmethod
    def from_map(cls, source: str | Path, slip: float = 0.2) -> World:
        """Build from a built-in map name or a map file path."""
        return cls(load_map(source), slip=slip)

    # -- cells, rooms, labels -------------------------------------------------------------
    def cell(self, row: int, col: int) -> int:
        """The cell index of square (row, col); raises ValueError on a wall or off the grid."""
        rows, cols = self.rc_cell.shape
        if not (0 <= row < rows and 0 <= col < cols) or self.rc_cell[row, col] < 0:
            raise ValueError(f"(row {row}, col {col}) is not a free cell")
        return int(self.rc_cell[row, col])

    def rc(self, cell: int) -> tuple[int, int]:
        """The (row, col) square of a cell index."""
        r, c = self.cell_rc[cell]
        return int(r), int(c)

    def room(self, cell: int) -> int:
        """The room number (1..n_rooms) of a cell; 0 for a doorway."""
        return int(self.cell_room[cell])

    def room_cells(self, room: int) -> np.ndarray:
        """All cells of a room (doorways excluded)."""
        return np.flatnonzero(self.cell_room == room)

    # -- dynamics -------------------------------------------------------------------------
    def true_transitions(self) -> tuple[np.ndarray, np.ndarray]:
        """Q(s'|s, a) in sparse form: ``next_cells, probs``, both ``[n_cells, 4, 3]``.

        ``probs[s, a, k]`` is the probability of ``next_cells[s, a, k]``; each next cell appears
        once (outcomes that land on the same cell, e.g. two blocked slips, are merged) and unused
        slots have probability 0 and ``next_cells = s``. ``probs`` sums to 1 over the last axis.
        """
        n = self.n_cells
        raw = self.move[np.arange(n)[:, None, None], self._outcome_dirs[None, :, :]]  # [n, 4, 3]
        probs = np.broadcast_to(self._outcome_probs, raw.shape).copy()
        next_cells = raw.copy()
        for k in (1, 2):
            for j in range(k):
                same = (next_cells[..., k] == next_cells[..., j]) & (probs[..., j] > 0)
                probs[..., j] += np.where(same, probs[..., k], 0.0)
                probs[..., k] = np.where(same, 0.0, probs[..., k])
        unused = probs == 0.0
        next_cells[unused] = np.broadcast_to(np.arange(n)[:, None, None], raw.shape)[unused]
        return next_cells, probs

    def transition_matrix(self, dtype: type = np.float64) -> np.ndarray:
        """Q(s'|s, a) dense, ``[n_cells, 4, n_cells]`` (about 0.4 GB at float64 on 20x20)."""
        next_cells, probs = self.true_transitions()
        q = np.zeros((self.n_cells, N_ACTIONS, self.n_cells), dtype=dtype)
        s, a = np.meshgrid(np.arange(self.n_cells), np.arange(N_ACTIONS), indexing="ij")
        np.add.at(q, (s[..., None], a[..., None], next_cells), probs)
        return q

    def step_cells(self, cells: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Advance many robots at once: one uniform draw per robot decides its outcome.

        ``u < 1 - slip`` moves as intended, ``u < 1 - slip/2`` slips to the first perpendicular
        direction, otherwise to the second. Uses exactly one ``rng.random`` draw per robot, so a
        loop of :meth:`step_cell` calls on the same generator gives the same cells.
        """
        u = rng.random(np.shape(cells))
        outcome = (u >= 1.0 - self.slip).astype(np.int64) + (u >= 1.0 - self.slip / 2)
        direction = self._outcome_dirs[actions, outcome]
        return self.move[cells, direction]

    def step_cell(self, cell: int, action: int, rng: np.random.Generator) -> int:
        """One robot, one step: the scalar form of :meth:`step_cells` (same rule, same draws)."""
        u = rng.random()
        outcome = (u >= 1.0 - self.slip) + (u >= 1.0 - self.slip / 2)
        return self._move_list[cell][self._dir_list[action][outcome]]
