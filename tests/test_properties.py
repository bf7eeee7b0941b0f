"""Property-based: whatever a user types as overrides or writes in a map file, the answer is a loaded config or map,
or a one-line ConfigError / MapError; never another exception (a traceback) and never a message over several lines."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import string
import tempfile
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hel_torch.config import TrainConfig
from hel_torch.configtools import ConfigError, load_config, to_flat_dict
from hel_torch.envs import MapError, World, load_map, parse_map
from hel_torch.envs.render import ansi_map
from hel_torch.experiments.sweep import SweepConfig
from hel_torch.experiments.train import main as hel_train

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
MANY = settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
TRAIN_DEFAULTS = to_flat_dict(TrainConfig())
DEFAULTS = {
    **TRAIN_DEFAULTS,
    **{f"train.{key}": value for key, value in TRAIN_DEFAULTS.items()},
    **{f"sweep.{key}": value for key, value in dataclasses.asdict(SweepConfig().sweep).items()},
}
KEYS = sorted(TRAIN_DEFAULTS)
SWEEP_KEYS = sorted(key for key in DEFAULTS if key.startswith(("sweep.", "train.")))

# -- config overrides ----------------------------------------------------------------------------------------------

# YAML's special spellings and junk, as one might type them.
ODD_TEXTS = [
    "true", "false", "null", "~", ".inf", "-.inf", ".nan", "1e-3", "1e999", "1.0e+400", "0", "-1", "0.5",
    "onehot", "compact", "surprise_hel", "random", "kl", "recent", "[]", "[1, 2]", "[surprise, random]",
    "{}", "{a: 1}", "[1", "{a: [", "'", '"', "!!python/object:os.system", "&a [*a]", "2020-01-01", "0x1F",
    "1_000", "yes", "no", "hel_torch/FourRooms-v0", "CartPole-v1", "", " ", "\t", "a: b", "- 1", "%", "@",
]  # fmt: skip
# Values as typed on a command line: what each field wants, its neighbours, YAML's special spellings, and junk.
VALUE_TEXTS = st.one_of(
    st.integers(-(10**20), 10**20).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(ODD_TEXTS),
    st.text(max_size=12),
)


def misspelled(key: str) -> st.SearchStrategy[str]:
    """A real key with one character dropped, doubled or replaced, or a section swapped."""
    return st.one_of(
        st.integers(0, len(key) - 1).map(lambda i: key[:i] + key[i + 1 :]),
        st.integers(0, len(key) - 1).map(lambda i: key[:i] + key[i] + key[i:]),
        st.tuples(st.integers(0, len(key) - 1), st.sampled_from(string.ascii_lowercase + "._-")).map(
            lambda t: key[: t[0]] + t[1] + key[t[0] + 1 :]
        ),
        st.just(key.upper()),
        st.just(key + "."),
        st.just("." + key),
    )


def good_value(key: str) -> st.SearchStrategy[str]:
    """A value of the field's own type (often in range, sometimes not)."""
    default = DEFAULTS[key]
    if isinstance(default, bool):
        return st.sampled_from(["true", "false"])
    if isinstance(default, int):
        return st.integers(-2, 10**6).map(str)
    if isinstance(default, float):
        return st.floats(-0.5, 2.0, allow_nan=False).map(repr)
    if isinstance(default, list):
        return st.sampled_from(["[surprise_hel]", "[random, count]", "[hel_torch/FourRooms-v0]", "[]"])
    return st.sampled_from([str(default), "onehot", "compact", "random", "kl", "surprise", "null", "runs/x"])


def override_items(keys: list[str]) -> st.SearchStrategy[str]:
    real = st.sampled_from(keys)
    return st.one_of(
        real.flatmap(lambda key: good_value(key).map(lambda value: f"{key}={value}")),  # a real key, a typed value
        st.tuples(real, VALUE_TEXTS).map(lambda kv: f"{kv[0]}={kv[1]}"),  # a real key, any value
        st.tuples(real.flatmap(misspelled), VALUE_TEXTS).map(lambda kv: f"{kv[0]}={kv[1]}"),  # a misspelled key
        st.text(max_size=20),  # anything at all
    )


def one_line(err: Exception) -> bool:
    message = str(err)
    return bool(message) and "\n" not in message and "\r" not in message


def finite_floats(obj: object) -> bool:
    return all(math.isfinite(value) for value in _leaves(dataclasses.asdict(obj)) if isinstance(value, float))


def _leaves(tree: object):
    if isinstance(tree, dict):
        for value in tree.values():
            yield from _leaves(value)
    elif isinstance(tree, list):
        yield from tree
    else:
        yield tree


@MANY
@given(st.lists(override_items(KEYS), max_size=4))
def test_any_train_overrides_load_or_fail_in_one_line(items):
    try:
        config = load_config(TrainConfig, None, items)
    except ConfigError as err:
        assert one_line(err), str(err)
    else:
        assert finite_floats(config)


@MANY
@given(st.lists(override_items(SWEEP_KEYS), max_size=4))
def test_any_sweep_overrides_load_or_fail_in_one_line(items):
    try:
        config = load_config(SweepConfig, None, items)
    except ConfigError as err:
        assert one_line(err), str(err)
    else:
        assert finite_floats(config) and config.sweep.explorers and config.sweep.domains


YAML_KEYS = st.sampled_from(["model", "run", "env", "agent", "seed", "  lr", "  total_steps", "- x"])
YAML_TEXTS = st.lists(
    st.one_of(st.tuples(YAML_KEYS, VALUE_TEXTS).map(lambda kv: f"{kv[0]}: {kv[1]}"), st.text(max_size=20)),
    max_size=6,
).map("\n".join)  # a config file: YAML lines, some of them junk


@settings(max_examples=300, deadline=None)
@given(st.one_of(YAML_TEXTS.map(str.encode), st.binary(max_size=100)))
def test_any_config_file_loads_or_fails_in_one_line(data):
    with tempfile.TemporaryDirectory() as directory:
        path = Path(directory) / "run.yaml"
        path.write_bytes(data)
        try:
            load_config(TrainConfig, path)
        except ConfigError as err:
            assert one_line(err), str(err)


# Through main(): exit code 2 and one stderr line. The last override is always wrong, so that no example trains.
@settings(max_examples=5, deadline=None)
@given(st.lists(override_items(KEYS).filter(lambda item: not item.startswith("-")), max_size=3))
def test_hel_train_answers_bad_overrides_with_one_line_and_exit_2(items):
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = hel_train([*items, "--config", str(SMOKE), "no.such.key=1"])
    assert code == 2
    lines = err.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hel-train: "), lines


# -- map files -----------------------------------------------------------------------------------------------------

MARKERS = "0123456789ABCDEFGH"
ODD_CHARS = "#.S xé\t;" + MARKERS


@st.composite
def map_texts(draw) -> str:
    """A well-formed house (wall border, interior walls with gaps, a start, markers with their legend), then a few
    random mistakes: cells changed to any character, a ragged row, a missing start, a forgotten blank line, legend
    lines broken, duplicated or added, comments, Windows line ends."""
    rows, cols = draw(st.integers(3, 10)), draw(st.integers(3, 13))
    grid = [["#" if r in (0, rows - 1) or c in (0, cols - 1) else "." for c in range(cols)] for r in range(rows)]
    for _ in range(draw(st.integers(0, 2))):  # a wall across the house, with one gap
        if draw(st.booleans()) and cols > 4:
            c = draw(st.integers(2, cols - 3))
            gap = draw(st.integers(1, rows - 2))
            for r in range(1, rows - 1):
                grid[r][c] = "." if r == gap else "#"
        elif rows > 4:
            r = draw(st.integers(2, rows - 3))
            gap = draw(st.integers(1, cols - 2))
            for c in range(1, cols - 1):
                grid[r][c] = "." if c == gap else "#"
    free = [(r, c) for r in range(rows) for c in range(cols) if grid[r][c] == "."]
    if not free:
        return "\n".join("".join(row) for row in grid) + "\n"
    cells = draw(st.lists(st.sampled_from(free), min_size=1, max_size=min(6, len(free)), unique=True))
    start, marked = cells[0], cells[1:]
    grid[start[0]][start[1]] = "S"
    legend = []
    for index, (r, c) in enumerate(marked):
        kind = draw(st.sampled_from(["goal", "door"]))
        grid[r][c] = MARKERS[index]
        legend.append(f"{MARKERS[index]} {kind} {'g' if kind == 'goal' else 'D'}{index + 1}")
    for _ in range(draw(st.integers(0, 2))):  # any cell to any character
        r, c = draw(st.integers(0, rows - 1)), draw(st.integers(0, cols - 1))
        grid[r][c] = draw(st.sampled_from(ODD_CHARS))
    lines = ["".join(row) for row in grid]
    if draw(st.integers(0, 9)) == 0:
        index = draw(st.integers(0, rows - 1))
        lines[index] += draw(st.text(max_size=3))
    if legend and draw(st.integers(0, 5)) == 0:
        legend[draw(st.integers(0, len(legend) - 1))] = draw(
            st.sampled_from(["", "A", "A goal", "A gaol g9", "# goal g9", "AB goal g9", "A goal g1 x", "Z goal g9"])
        )
    if legend and draw(st.integers(0, 7)) == 0:
        legend.append(draw(st.sampled_from(legend)))
    if draw(st.integers(0, 9)) == 0:
        legend.append(draw(st.text(max_size=15)))
    parts = ["; a comment"] if draw(st.booleans()) else []
    parts += lines
    if draw(st.integers(0, 7)):  # usually the blank line before the legend; sometimes it is forgotten
        parts.append("")
    parts += legend
    newline = draw(st.sampled_from(["\n", "\r\n"]))
    return newline.join(parts) + draw(st.sampled_from(["", newline]))


def check_map(text: str) -> None:
    try:
        grid_map = parse_map(text, name="m.txt")
    except MapError as err:
        assert one_line(err) and str(err).startswith("m.txt:"), str(err)
        return
    world = World(grid_map)  # what a loaded map must support: the dynamics and the pictures
    assert len(world.doors) == len(world.door_names) and all(len(rooms) == 2 for rooms in world.doors.values())
    assert world.n_cells == int((~grid_map.walls).sum()) and world.cell_room[world.start_cell] >= 0
    assert ansi_map(world, {world.start_cell: "R"}).count("\n") >= grid_map.shape[0]


@MANY
@given(map_texts())
def test_any_map_parses_or_fails_in_one_line(text):
    check_map(text)


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=120))
def test_any_text_as_a_map_parses_or_fails_in_one_line(text):
    check_map(text)


@settings(max_examples=50, deadline=None)
@given(st.binary(max_size=80))
def test_any_bytes_as_a_map_file_load_or_fail_in_one_line(data):
    with tempfile.TemporaryDirectory() as directory:
        path = Path(directory) / "m.txt"
        path.write_bytes(data)
        try:
            load_map(path)
        except MapError as err:
            assert one_line(err), str(err)
