"""Checks made before a run allocates anything: the env id names a world of this package, and the run fits in memory.

Without them a bad ``env.id`` (``CartPole-v1``) died in a 27-line traceback from deep inside gymnasium, and a run too
large for the machine died in an allocation traceback (the one-hot transition model of a 300×300 map is 126 GB) or,
worse, started and crawled while the machine swapped. Here the large allocations of a run are estimated from its
config and its world, each with the setting that scales it, and a run that would need more memory than is available
is refused in one line that says what takes the memory and what would fit.
"""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hel_torch.config import TrainConfig
from hel_torch.configtools import ConfigError
from hel_torch.envs import ENV_IDS, N_ACTIONS, World

# What a run holds whatever its size: the interpreter, torch, numpy, gymnasium, TensorBoard's writer.
BASELINE_BYTES = 300 * 2**20
FLOAT32, INT64 = 4, 8
# Bytes per evaluation sample while the set is drawn: the cells, actions, uniforms, outcomes, directions and
# next cells of every sample exist at once (numpy int64/float64), before only the next cells are kept.
EVAL_SAMPLE_BYTES = 6 * 8
# An evaluation pass works on 256 cells at a time: logits, log-softmax (float32) and their float64 copy.
EVAL_CHUNK, EVAL_ENTRY_BYTES = 256, FLOAT32 + FLOAT32 + 8
# The per-pair bookkeeping in Python dicts (the next states seen after each pair and their counts).
PAIR_BOOKKEEPING_BYTES = 300


def check_env_id(env_id: str, where: str = "env.id") -> None:
    """Refuse an id that is not one of this package's worlds (they take a map and a slip; others do not)."""
    if env_id not in ENV_IDS:
        raise ConfigError(f"{where}: {env_id!r} is not a hel_torch world; use one of {', '.join(ENV_IDS)}")


@dataclass(frozen=True)
class Part:
    """One large allocation of a run: what it is, its size, and what would make the run fit if it is the biggest."""

    what: str
    bytes: float
    fits: Callable[[float], str]  # bytes this part may take -> the setting that would keep it within them
    per_process: bool = False  # one for all the runs of a batch (the evaluation, shared), not one per run
    saved: float | None = None  # bytes of it in a checkpoint, if not all of it (None: all)


def run_parts(config: TrainConfig, world: World) -> list[Part]:
    """The large allocations of a run of ``config`` on ``world``, at their peak over the run."""
    from hel_torch.explorers.explorer import EXPLORERS
    from hel_torch.explorers.population import move_steps_dtype
    from hel_torch.skills.options import initiation_set

    n = world.n_cells
    rows, cols = world.map.shape
    onehot = config.model.features == "onehot"
    dim = n if onehot else rows + cols + world.n_rooms + 1
    # The compact SGD step builds a gradient of the weights' size and its scaled copy.
    model_copies = 1 if onehot else 3

    def model_bytes(cells: float) -> float:
        return (cells if onehot else dim) * N_ACTIONS * cells * FLOAT32 * model_copies

    def planning_bytes(cells: float) -> float:
        # Compact features plan with the dense rows P(.|s, a) of every replayed state (at most one per step), and
        # the softmax that makes them; one-hot features read only the trained support of each pair.
        return 0.0 if onehot else 2 * min(cells, config.run.total_steps + 1) * N_ACTIONS * cells * FLOAT32

    def eval_pass_bytes(cells: float) -> float:
        return min(EVAL_CHUNK, cells) * N_ACTIONS * cells * EVAL_ENTRY_BYTES

    explorer = EXPLORERS[config.agent]()
    walks = explorer.plans and config.planning.covered_plan == "nearest"

    def walk_bytes(cells: float) -> float:
        # The late walk's discounts γ^d (float32) and fewest moves d between every two cells, once every pair is tried
        # (never within run.total_steps where there are more pairs than steps).
        if not walks or cells * N_ACTIONS > config.run.total_steps:
            return 0.0
        return cells * cells * (FLOAT32 + np.dtype(move_steps_dtype(int(cells))).itemsize)

    def map_fits(budget: float) -> str:
        quadratic = [model_bytes, planning_bytes, eval_pass_bytes, walk_bytes]
        cells = _largest(lambda m: sum(f(m) for f in quadratic) <= budget, n)
        return f"a map of at most {cells:,} cells" + ("" if onehot else " or fewer run.total_steps")

    features = f"{n:,} cells, model.features={config.model.features}"
    eval_per_unit = n * N_ACTIONS * EVAL_SAMPLE_BYTES
    parts = [
        Part(f"transition model ({features})", model_bytes(n), map_fits, saved=model_bytes(n) / model_copies),
        Part(
            f"planning ({features}, run.total_steps={config.run.total_steps:,})", planning_bytes(n), map_fits, saved=0
        ),
        Part(f"evaluation pass ({n:,} cells)", eval_pass_bytes(n), map_fits, per_process=True, saved=0),
        Part(f"late walk's distances ({n:,} cells, planning.covered_plan=nearest)", walk_bytes(n), map_fits, saved=0),
        Part(
            f"evaluation set (eval.samples_per_pair={config.eval.samples_per_pair:,})",
            config.eval.samples_per_pair * eval_per_unit,
            lambda budget: f"eval.samples_per_pair at most {int(budget // eval_per_unit):,}",
            per_process=True,
            saved=0,
        ),
        Part(
            f"replay (replay.capacity={config.replay.capacity:,})",
            config.replay.capacity * 3 * INT64,
            lambda budget: f"replay.capacity at most {int(budget // (3 * INT64)):,}",
            saved=min(config.replay.capacity, config.run.total_steps) * 3 * INT64,  # the transitions it holds
        ),
        Part(
            f"per-pair tables ({n:,} cells)",
            n * N_ACTIONS * PAIR_BOOKKEEPING_BYTES,
            lambda budget: f"a map of at most {int(budget // (N_ACTIONS * PAIR_BOOKKEEPING_BYTES)):,} cells",
        ),
    ]
    if explorer.uses_options:
        # An option's models U and P are dense over its local cells: its initiation set and one step beyond.
        local = []
        for name in world.subgoals:
            inside = np.flatnonzero(initiation_set(world, name, config.options.radius))
            local.append(len(np.union1d(inside, world.move[inside].ravel())))
        parts.append(
            Part(
                f"option models ({len(local)} options, up to {max(local, default=0):,} local cells)",
                sum(2 * size * size * FLOAT32 for size in local),
                lambda budget: "agent=surprise (no options) or a map with smaller rooms",
            )
        )
    return parts


def check_fits(config: TrainConfig, world: World, copies: int = 1, who: str = "the run", members: int = 1) -> None:
    """Refuse (ConfigError, one line) a run whose estimated peak memory, times ``copies`` processes running at once,
    each a batch of ``members`` runs (which share one evaluation), exceeds the memory available now. Does nothing
    where the available memory cannot be read."""
    available = available_memory()
    if available is None:
        return
    parts = run_parts(config, world)

    def size(part: Part) -> float:
        return part.bytes if part.per_process else members * part.bytes

    per_process = BASELINE_BYTES + sum(size(part) for part in parts)
    need = copies * per_process
    if need <= available:
        return
    biggest = max(parts, key=size)
    budget = (available / copies - (per_process - size(biggest))) / (1 if biggest.per_process else members)
    times = f" ({copies} at once)" if copies > 1 else ""
    batch = f" in batches of {members}" if members > 1 else ""
    raise ConfigError(
        f"{who} would need about {_size(need)} of memory{times}{batch}, more than the {_size(available)} available; "
        f"most of it is the {biggest.what}: {_size(size(biggest))}; what fits: {biggest.fits(max(budget, 0.0))}"
    )


def checkpoint_bytes(config: TrainConfig, world: World) -> float:
    """About the size of a checkpoint.pt of a run of ``config`` on ``world`` once it has discovered its options: what
    of :func:`run_parts` it saves (the model's weights, the transitions replayed, the per-pair tables, the option
    models). Against real Surprise-HEL checkpoints of session 16: 27.8 MB for 27.2 (household 10x10, 20k steps), 412
    for 388 (20x20, 40k), 29.8 for 29.2 (DeadEnds, 20k)."""
    return sum(part.bytes if part.saved is None else part.saved for part in run_parts(config, world))


def check_disk(need: float, where: Path, what: str, fix: str) -> None:
    """Refuse (ConfigError, one line, ending with ``fix``) to start ``what``, which would need ``need`` bytes on the
    file system of ``where`` (or its nearest existing parent), with less free there; does nothing where the free
    space cannot be read."""
    where = Path(where).absolute()
    while not where.exists() and where != where.parent:
        where = where.parent
    try:
        free = shutil.disk_usage(where).free
    except OSError:
        return
    if need > free:
        raise ConfigError(f"{what} would need about {_size(need)} on {where}, but {_size(free)} is free: {fix}")


def available_memory() -> int | None:
    """Bytes of memory a new run can use now: MemAvailable (free plus reclaimable cache), capped by the cgroup's
    limit when it sets one (a container); None where neither can be read."""
    sizes = []
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                sizes.append(int(line.split()[1]) * 1024)
    except (OSError, ValueError, IndexError):
        try:
            sizes.append(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
        except (OSError, ValueError, AttributeError):
            pass
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit != "max":
            used = int(Path("/sys/fs/cgroup/memory.current").read_text())
            sizes.append(max(int(limit) - used, 0))
    except (OSError, ValueError):
        pass
    return min(sizes) if sizes else None


def _largest(fits: Callable[[int], bool], upper: int) -> int:
    """The largest m in 0..upper with fits(m) (fits is monotone), by bisection."""
    low, high = 0, upper
    while low < high:
        middle = (low + high + 1) // 2
        low, high = (middle, high) if fits(middle) else (low, middle - 1)
    return low


def _size(n_bytes: float) -> str:
    units = ["B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"]
    power = min(int(math.log(max(n_bytes, 1), 1024)), len(units) - 1)
    return f"{n_bytes / 1024**power:.1f} {units[power]}"
