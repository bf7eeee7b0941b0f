"""Pictures of a world: the map as an RGB array, optionally with a value per cell drawn on it.

Used by the envs' ``rgb_array`` render mode and by TensorBoard images (visit counts, intrinsic
reward, surprise). numpy only, so rendering never pulls in a plotting library.
"""

from __future__ import annotations

import textwrap

import numpy as np

from hel_torch.envs.world import World

WALL_RGB = (60, 60, 60)
FLOOR_RGB = (245, 245, 245)
DOOR_RGB = (230, 160, 60)
GOAL_RGB = (90, 180, 90)
ROBOT_RGB = (40, 90, 220)
OBJECT_RGB = (200, 50, 50)
DESTINATION_RGB = (150, 60, 180)

# A few anchor colours of a perceptually ordered dark-to-bright ramp (viridis-like).
_RAMP = np.array([(68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (253, 231, 37)], dtype=np.float64)


def default_cell_px(world: World, target: int = 256) -> int:
    """Pixels per cell so that the picture is about ``target`` pixels wide (at least 2)."""
    return max(2, target // max(world.map.shape))


def _ramp(x: np.ndarray) -> np.ndarray:
    """Map values in [0, 1] to RGB along the ramp."""
    pos = np.clip(x, 0.0, 1.0) * (len(_RAMP) - 1)
    lo = np.floor(pos).astype(np.int64).clip(0, len(_RAMP) - 2)
    frac = (pos - lo)[..., None]
    return (_RAMP[lo] * (1 - frac) + _RAMP[lo + 1] * frac).round().astype(np.uint8)


def draw_world(
    world: World,
    cell_px: int | None = None,
    cell_values: np.ndarray | None = None,
    log_scale: bool = False,
) -> np.ndarray:
    """The map as ``uint8 [H, W, 3]``: walls, floor, doorways and goals.

    With ``cell_values`` (one number per cell), free cells are coloured by value on a
    dark-to-bright ramp normalised to the values' range (``log_scale`` uses log1p first, which
    suits visit counts); doorways and goals are then outlined rather than filled.
    """
    px = cell_px or default_cell_px(world)
    rows, cols = world.map.shape
    grid = np.empty((rows, cols, 3), dtype=np.uint8)
    grid[:] = WALL_RGB
    cr, cc = world.cell_rc[:, 0], world.cell_rc[:, 1]
    if cell_values is None:
        grid[cr, cc] = FLOOR_RGB
    else:
        values = np.asarray(cell_values, dtype=np.float64).reshape(world.n_cells)
        values = np.nan_to_num(values, nan=0.0, posinf=0.0, neginf=0.0)
        if log_scale:
            values = np.log1p(np.maximum(values, 0.0))
        span = values.max() - values.min()
        grid[cr, cc] = _ramp((values - values.min()) / span if span > 0 else np.zeros_like(values))
    image = grid.repeat(px, axis=0).repeat(px, axis=1)
    for name, cell in world.subgoals.items():
        colour = DOOR_RGB if name in world.doors else GOAL_RGB
        if cell_values is None:
            fill_cell(image, world, cell, colour, px)
        else:
            outline_cell(image, world, cell, colour, px)
    return image


def fill_cell(image: np.ndarray, world: World, cell: int, rgb: tuple, px: int, inset: int = 0) -> None:
    """Paint one cell (shrunk by ``inset`` pixels on each side) in place."""
    r, c = world.rc(cell)
    inset = min(inset, (px - 1) // 2)
    image[r * px + inset : (r + 1) * px - inset, c * px + inset : (c + 1) * px - inset] = rgb


def outline_cell(image: np.ndarray, world: World, cell: int, rgb: tuple, px: int) -> None:
    """Draw a one-pixel frame around one cell in place."""
    r, c = world.rc(cell)
    top, left = r * px, c * px
    image[top, left : left + px] = rgb
    image[top + px - 1, left : left + px] = rgb
    image[top : top + px, left] = rgb
    image[top : top + px, left + px - 1] = rgb


def ansi_map(world: World, marks: dict[int, str], key: dict[str, str] | None = None) -> str:
    """The map as text: ``#`` wall, ``.`` free, ``S`` start, each goal and door by its own marker
    of the map file, then ``marks`` (cell -> char, e.g. the robot) drawn on top.

    Under the grid, what the markers are (``goals: 1=g1 2=g2 ...``, ``doors: A=D1 ...``) and what
    the marks are (``key``: char -> meaning, e.g. ``R=robot``), wrapped to the grid's width: one
    ``g`` for every goal would not say which goal is which.
    """
    rows, cols = world.map.shape
    chars = np.where(world.map.walls, "#", ".").astype("<U1")
    for label in world.map.labels:
        chars[label.row, label.col] = label.char or ("D" if label.kind == "door" else "g")
    r0, c0 = world.map.start
    chars[r0, c0] = "S"
    for cell, char in marks.items():
        r, c = world.rc(cell)
        chars[r, c] = char
    lines = ["".join(row) for row in chars]
    width = max(cols, 72)
    for kind in ("goal", "door"):
        entries = [f"{label.char}={label.name}" for label in world.map.labels if label.kind == kind and label.char]
        if entries:
            lines += textwrap.wrap(f"{kind}s: " + " ".join(entries), width, break_long_words=False)
    shown = set(marks.values())
    entries = [f"{char}={meaning}" for char, meaning in (key or {}).items() if char in shown]
    if entries:
        lines += textwrap.wrap(" ".join(entries), width, break_long_words=False)
    return "\n".join(lines) + "\n"


ARROW_RGB = (20, 20, 20)
OUTSIDE_RGB = (200, 200, 200)
CALL_RGB = DOOR_RGB
# Cells of a policy picture are at least this many pixels wide, so that an arrow's head can be told from its tail.
POLICY_MIN_CELL_PX = 9


def arrow_mask(px: int, action: int) -> np.ndarray:
    """``bool [px, px]``: an arrow across one cell pointing in the direction of ``action`` (0 up, 1
    down, 2 left, 3 right): a one-pixel shaft from near one side to a filled triangular head at
    the other, so that its direction reads at a glance (a bare tick does not)."""
    right = np.zeros((px, px), dtype=bool)
    margin, middle = max(1, px // 8), px // 2
    tip = px - 1 - margin
    head = max(2, px // 3)  # the head's length; it is twice as wide, less one pixel
    right[middle, margin : tip + 1] = True
    for k in range(head):
        right[max(0, middle - k) : middle + k + 1, tip - k] = True
    turns = {0: 1, 1: -1, 2: 2, 3: 0}  # counter-clockwise quarter turns from "right"
    return np.rot90(right, turns[action])


def draw_policy(
    world: World,
    initiation: np.ndarray,
    goal: int,
    choices: dict[int, int],
    cell_px: int | None = None,
) -> np.ndarray:
    """An option's policy on the map: an arrow per primitive choice, a filled square where it
    calls an inner option (``choices[cell] >= 4``); cells outside ``initiation`` are greyed and
    the goal is outlined. Cells are at least :data:`POLICY_MIN_CELL_PX` pixels wide."""
    px = cell_px or max(default_cell_px(world), POLICY_MIN_CELL_PX)
    image = draw_world(world, px)
    for cell in np.flatnonzero(~initiation):
        fill_cell(image, world, int(cell), OUTSIDE_RGB, px)
    masks = [arrow_mask(px, action) for action in range(4)]
    for cell, choice in choices.items():
        if choice >= 4:
            fill_cell(image, world, cell, CALL_RGB, px, inset=px // 4)
            continue
        r, c = world.rc(cell)
        image[r * px : (r + 1) * px, c * px : (c + 1) * px][masks[choice]] = ARROW_RGB
    outline_cell(image, world, goal, (220, 30, 30), px)
    return image
