"""Plain-text map files: the layout of a grid world.

Format (one file, UTF-8)::

    ; lines starting with ';' are comments, anywhere in the file
    #############
    #S....#.....#
    #.....A..1..#
    ...
    #############

    1 goal g1
    A door H1

* The **grid** is the first block of non-comment lines; it ends at the first blank line.
  ``#`` is a wall, ``.`` a free cell, ``S`` the start (exactly one). Every other character is a
  **marker**: a free cell that carries a label, declared in the legend. All rows have the same
  length and the border is wall.
* The **legend** follows the blank line, one marker per line: ``<char> <kind> <label>``, with
  kind ``goal`` (a subgoal inside a room) or ``door`` (a doorway joining exactly two rooms).
  Each marker appears exactly once in the grid; labels are unique.
* **Rooms** are the 4-connected components of free cells once doorways are removed, numbered
  1, 2, ... in row-major order of their first cell (so room 1 holds the top-left free cell).
  Doorway cells belong to no room (room 0).
* Every free cell, and so every subgoal, must be reachable from the start.
* A goal must not be the only passage between two parts of its room (a marker put in a gap of a
  wall): that cell joins two rooms, so it is a door, and as a goal it would silently merge them.

A malformed file raises :class:`MapError` whose one-line message names the file, the line and
the problem, e.g. ``household.txt:7: unknown character 'x' at column 12``. Lines and columns are
1-based, as editors count them.
"""

from __future__ import annotations

import importlib.resources
import re
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

WALL, FLOOR, START = "#", ".", "S"
COMMENT = ";"
KINDS = ("goal", "door")
# A legend entry; recognised in the grid too, to say that the blank line before the legend is missing.
_LEGEND_ENTRY = re.compile(rf"\S\s+({'|'.join(KINDS)})\s+\S+")
BUILTIN_MAPS = ("household_10x10", "household_20x20", "fourrooms", "household_2x2", "deadends")


class MapError(ValueError):
    """A map file that cannot be used; the message is one line naming the line and problem."""


@dataclass(frozen=True)
class Label:
    name: str
    kind: str  # "goal" or "door"
    row: int
    col: int
    char: str = ""  # the marker in the map file


@dataclass(frozen=True)
class GridMap:
    """A parsed, validated map. ``walls[r, c]`` is True on walls; labels are in legend order."""

    name: str
    walls: np.ndarray
    start: tuple[int, int]
    labels: tuple[Label, ...]
    room_grid: np.ndarray  # [rows, cols] int: room number of each free cell, 0 on doors/walls

    @property
    def shape(self) -> tuple[int, int]:
        return self.walls.shape

    @property
    def n_rooms(self) -> int:
        return int(self.room_grid.max())


def builtin_map_path(name: str) -> Path:
    """The path of a map shipped with the package (one of :data:`BUILTIN_MAPS`)."""
    if name not in BUILTIN_MAPS:
        raise MapError(f"unknown built-in map {name!r}; choose one of {', '.join(BUILTIN_MAPS)}")
    return Path(str(importlib.resources.files("hel_torch.envs") / "maps" / f"{name}.txt"))


def load_map(source: str | Path) -> GridMap:
    """Load a map by built-in name (``"household_10x10"``) or from a file path."""
    if isinstance(source, str) and source in BUILTIN_MAPS:
        path = builtin_map_path(source)
    else:
        path = Path(source)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise MapError(f"{path}: cannot read map file ({err.strerror or err})") from None
    except UnicodeDecodeError:
        raise MapError(f"{path}: map file is not UTF-8 text") from None
    return parse_map(text, name=path.name)


def parse_map(text: str, name: str = "<map>") -> GridMap:
    """Parse and validate the text of a map file; see the module docstring for the format."""
    lines = text.splitlines()
    grid: list[tuple[int, str]] = []  # (1-based line number, row text)
    legend: list[tuple[int, str]] = []
    in_grid = True
    for number, raw in enumerate(lines, start=1):
        line = raw.rstrip("\r\n")
        if line.startswith(COMMENT):
            continue
        if in_grid:
            if line.strip() == "":
                if grid:
                    in_grid = False
                continue
            grid.append((number, line.rstrip()))
        elif line.strip():
            legend.append((number, line.strip()))

    def fail(line: int, problem: str) -> MapError:
        return MapError(f"{name}:{line}: {problem}")

    if not grid:
        raise fail(max(len(lines), 1), "the map has no grid")

    width = len(grid[0][1])
    for number, row in grid:
        if _LEGEND_ENTRY.fullmatch(row):
            problem = f"legend line {row!r} was read as grid: put a blank line between the grid and the legend"
            raise fail(number, problem)
        if len(row) != width:
            raise fail(number, f"ragged grid: row has {len(row)} characters, expected {width}")
    last_line = grid[-1][0]

    markers: dict[str, tuple[str, str, int]] = {}  # char -> (kind, label, legend line)
    label_lines: dict[str, int] = {}
    for number, entry in legend:
        parts = entry.split()
        if len(parts) != 3:
            raise fail(number, f"legend entry must be '<char> <kind> <label>', got {entry!r}")
        char, kind, label = parts
        if len(char) != 1:
            raise fail(number, f"legend key must be one character, got {char!r}")
        if char in (WALL, FLOOR, START, COMMENT):
            raise fail(number, f"legend key {char!r} is reserved")
        if kind not in KINDS:
            raise fail(number, f"unknown kind {kind!r}; use one of {', '.join(KINDS)}")
        if char in markers:
            raise fail(number, f"duplicate legend key {char!r} (first on line {markers[char][2]})")
        if label in label_lines:
            raise fail(number, f"duplicate label {label!r} (first on line {label_lines[label]})")
        markers[char] = (kind, label, number)
        label_lines[label] = number

    rows, cols = len(grid), width
    walls = np.zeros((rows, cols), dtype=bool)
    start: tuple[int, int] | None = None
    found: dict[str, tuple[int, int, int]] = {}  # char -> (row, col, grid line)
    for r, (number, row) in enumerate(grid):
        for c, char in enumerate(row):
            if char == WALL:
                walls[r, c] = True
                continue
            if r in (0, rows - 1) or c in (0, cols - 1):
                raise fail(number, f"the border must be wall '#', found {char!r} at column {c + 1}")
            if char == START:
                if start is not None:
                    raise fail(number, f"second start 'S' at column {c + 1} (one start only)")
                start = (r, c)
            elif char in markers:
                if char in found:
                    first = found[char][2]
                    raise fail(
                        number,
                        f"duplicate label {markers[char][1]!r}: marker {char!r} at column {c + 1}"
                        f" also appears on line {first}",
                    )
                found[char] = (r, c, number)
            elif char != FLOOR:
                raise fail(number, f"unknown character {char!r} at column {c + 1}")
    if start is None:
        raise fail(last_line, "the map has no start 'S'")
    for char, (_, label, number) in markers.items():
        if char not in found:
            raise fail(number, f"label {label!r}: marker {char!r} does not appear in the grid")

    labels = tuple(
        Label(label, kind, found[char][0], found[char][1], char) for char, (kind, label, _) in markers.items()
    )
    door_cells = {(lab.row, lab.col) for lab in labels if lab.kind == "door"}
    room_grid = _rooms(walls, door_cells)

    reachable = _reachable(walls, start)
    for lab in labels:
        if not reachable[lab.row, lab.col]:
            raise fail(
                grid[lab.row][0], f"{lab.kind} {lab.name!r} at column {lab.col + 1} is not reachable from the start"
            )
    unreachable = np.argwhere(~walls & ~reachable)
    if len(unreachable):
        r, c = unreachable[0]
        raise fail(grid[r][0], f"free cell at column {c + 1} is not reachable from the start")

    for lab in labels:
        neighbours = _neighbour_rooms(room_grid, lab.row, lab.col)
        line = grid[lab.row][0]
        if lab.kind == "door" and len(neighbours) != 2:
            raise fail(line, f"door {lab.name!r} must join exactly two rooms, it touches {len(neighbours)}")
        if lab.kind == "goal" and room_grid[lab.row, lab.col] == 0:
            raise fail(line, f"goal {lab.name!r} is not inside a room")
        if lab.kind == "goal" and _in_a_wall_gap(walls, lab.row, lab.col) and _splits_room(room_grid, lab.row, lab.col):
            raise fail(
                line,
                f"goal {lab.name!r} at column {lab.col + 1} is the only passage between two parts of room "
                f"{room_grid[lab.row, lab.col]}: a cell in a gap of a wall joins two rooms, make it a door",
            )
    return GridMap(name=name, walls=walls, start=start, labels=labels, room_grid=room_grid)


_MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))


def _reachable(blocked: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    """The free squares 4-connected to ``start`` (the border is wall, so no bounds checks)."""
    seen = np.zeros_like(blocked)
    seen[start] = True
    queue = deque([start])
    while queue:
        r, c = queue.popleft()
        for dr, dc in _MOVES:
            nr, nc = r + dr, c + dc
            if not blocked[nr, nc] and not seen[nr, nc]:
                seen[nr, nc] = True
                queue.append((nr, nc))
    return seen


def _rooms(walls: np.ndarray, door_cells: set[tuple[int, int]]) -> np.ndarray:
    """Room number of every free square once doors are removed, in row-major order of first square."""
    blocked = walls.copy()
    for cell in door_cells:
        blocked[cell] = True
    rooms = np.zeros(walls.shape, dtype=np.int64)
    for r, c in zip(*np.nonzero(~blocked)):
        if not rooms[r, c]:
            rooms[_reachable(blocked, (r, c))] = rooms.max() + 1
    return rooms


def _neighbour_rooms(room_grid: np.ndarray, row: int, col: int) -> set[int]:
    rooms = {int(room_grid[row + dr, col + dc]) for dr, dc in _MOVES}
    rooms.discard(0)
    return rooms


def _in_a_wall_gap(walls: np.ndarray, row: int, col: int) -> bool:
    """Whether (row, col) sits in a one-cell gap of a wall: walls on two opposite sides, and on the two
    other sides cells that open out (each has a free cell beside it across the passage). A cell of a
    one-wide corridor has walls on two sides too, but its neighbours along the corridor do not open out."""
    for (dr, dc), across in (((0, 1), (1, 0)), ((1, 0), (0, 1))):
        ar, ac = across
        if not (walls[row + ar, col + ac] and walls[row - ar, col - ac]):
            continue
        sides = [(row + dr, col + dc), (row - dr, col - dc)]
        if all(not walls[r, c] and (not walls[r + ar, c + ac] or not walls[r - ar, c - ac]) for r, c in sides):
            return True
    return False


def _splits_room(room_grid: np.ndarray, row: int, col: int) -> bool:
    """Whether the room of (row, col) falls apart without that cell: its neighbours in the room are not all
    connected around it. The search stops as soon as they are, so it rarely walks more than a few cells."""
    room = room_grid[row, col]
    targets = {(row + dr, col + dc) for dr, dc in _MOVES if room_grid[row + dr, col + dc] == room}
    if len(targets) < 2:
        return False
    first = targets.pop()
    seen = {first, (row, col)}
    queue = deque([first])
    while queue and targets:
        r, c = queue.popleft()
        for dr, dc in _MOVES:
            nxt = (r + dr, c + dc)
            if nxt not in seen and room_grid[nxt] == room:
                seen.add(nxt)
                targets.discard(nxt)
                queue.append(nxt)
    return bool(targets)
