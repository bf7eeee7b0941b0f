"""Map files: the built-in maps load, a user's map works, malformed maps get one-line errors."""

import subprocess
import sys
import textwrap

import gymnasium as gym
import pytest

import hel_torch  # noqa: F401
from hel_torch.envs import MapError, load_map, parse_map

GOOD = """\
; a tiny two-room map
#######
#S.#..#
#..A.1#
#######

A door D1
1 goal g1
"""


def test_builtin_maps_load():
    for name in ("household_10x10", "household_20x20", "fourrooms"):
        grid_map = load_map(name)
        assert grid_map.walls.any() and grid_map.start == (1, 1)


def test_user_map_file_in_gymnasium_make(tmp_path):
    path = tmp_path / "two_rooms.txt"
    path.write_text(GOOD)
    env = gym.make("hel_torch/HouseholdExplore-10x10-v0", map_file=str(path))
    world = env.unwrapped.world
    assert world.n_cells == 9 and world.n_rooms == 2
    assert world.doors == {"D1": (1, 2)}
    assert world.rc(world.subgoals["g1"]) == (2, 5)
    obs, _ = env.reset(seed=0)
    assert obs == world.start_cell


def replace_line(text, number, new):
    lines = text.splitlines()
    lines[number - 1] = new
    return "\n".join(lines) + "\n"


POCKET = """\
; the bottom-right cell is walled off
#######
#S.#..#
#..A.1#
##.####
#####.#
#######

A door D1
1 goal g1
"""

MALFORMED = {
    "ragged": (replace_line(GOOD, 4, "#..A.1##"), "two.txt:4: ragged grid: row has 8 characters, expected 7"),
    "unknown character": (replace_line(GOOD, 4, "#..Ax1#"), "two.txt:4: unknown character 'x' at column 5"),
    "missing start": (replace_line(GOOD, 3, "#..#..#"), "two.txt:5: the map has no start 'S'"),
    "second start": (replace_line(GOOD, 4, "#.SA.1#"), "two.txt:4: second start 'S' at column 3 (one start only)"),
    "duplicate label": (GOOD + "2 goal g1\n", "two.txt:9: duplicate label 'g1' (first on line 8)"),
    "marker twice": (
        replace_line(GOOD, 3, "#S1#..#"),
        "two.txt:4: duplicate label 'g1': marker '1' at column 6 also appears on line 3",
    ),
    "unreachable subgoal": (
        replace_line(GOOD, 4, "#..#.1#").replace("A door D1\n", ""),
        "two.txt:4: goal 'g1' at column 6 is not reachable from the start",  # 1-based, as everywhere
    ),
    "unreachable cell": (POCKET, "two.txt:6: free cell at column 6 is not reachable from the start"),
    "open border": (replace_line(GOOD, 4, "...A.1#"), "two.txt:4: the border must be wall '#', found '.' at column 1"),
    "bad legend": (GOOD + "7 goal\n", "two.txt:9: legend entry must be '<char> <kind> <label>', got '7 goal'"),
    "bad kind": (GOOD.replace("1 goal g1", "1 gaol g1"), "two.txt:8: unknown kind 'gaol'; use one of goal, door"),
    "undeclared marker": (GOOD + "2 goal g2\n", "two.txt:9: label 'g2': marker '2' does not appear in the grid"),
    "legend without a blank line": (
        GOOD.replace("\n\nA door", "\nA door"),
        "two.txt:6: legend line 'A door D1' was read as grid: put a blank line between the grid and the legend",
    ),
    "goal in a gap of a wall": (
        replace_line(GOOD, 4, "#..1.A#").replace("A door D1", "A goal g2"),
        "two.txt:4: goal 'g1' at column 4 is the only passage between two parts of room 1: a cell in a gap of a "
        "wall joins two rooms, make it a door",
    ),
    "door into one room": (
        replace_line(replace_line(GOOD, 3, "#S....#"), 4, "#..#A1#"),
        "two.txt:4: door 'D1' must join exactly two rooms, it touches 1",
    ),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_map_is_refused_with_one_line(case):
    text, message = MALFORMED[case]
    with pytest.raises(MapError) as info:
        parse_map(text, name="two.txt")
    assert str(info.value) == message
    assert "\n" not in str(info.value)


def test_missing_file_is_one_line(tmp_path):
    with pytest.raises(MapError, match=r"cannot read map file"):
        load_map(tmp_path / "nope.txt")


def test_malformed_map_through_gymnasium_make(tmp_path):
    path = tmp_path / "bad.txt"
    path.write_text(MALFORMED["ragged"][0])
    script = textwrap.dedent(
        f"""
        import gymnasium as gym, hel_torch
        from hel_torch.envs import MapError
        try:
            gym.make("hel_torch/FourRooms-v0", map_file={str(path)!r})
        except MapError as err:
            print(err)
        """
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "bad.txt:4: ragged grid: row has 8 characters, expected 7"
