"""Finding and loading runs: a run directory's config, scalars and identity (explorer, domain, seed),
the groups of seeds, the labels, the tidy table of every point, and the outputs of hel-plan."""

from __future__ import annotations

import csv
import dataclasses
import functools
import inspect
import logging
import os
import re
import warnings
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import yaml

from hel_torch.envs import world_name
from hel_torch.experiments.runfiles import CONFIG as CONFIG_FILE
from hel_torch.experiments.runfiles import FINAL_METRICS as FINAL_METRICS_FILE
from hel_torch.experiments.runfiles import read_final_metrics, read_map_digest
from hel_torch.explorers.explorer import EXPLORERS
from hel_torch.skills.options import OptionSet

EVENTS_GLOB = "events.out.tfevents.*"

HEL = "surprise_hel"
LOSS, ACCURACY, KL, VISITED, OPTIONS = (
    "model/loss",
    "model/accuracy",
    "model/kl",
    "explore/visited_states",
    "options/count",
)
# The part of KL on next states a pair has never shown (one-hot models), where late in a run most of KL sits.
KL_UNSEEN = "model/kl_unseen"
FIGURE4_METRICS = (LOSS, ACCURACY, VISITED)  # the rows of Figure 4: (a, b) loss, (c, d) accuracy, (e, f) visits
EXTRA_METRICS = (KL, OPTIONS)  # measured too (SPEC "What is measured"), not in the paper's figure
METRIC_LABELS = {
    LOSS: "model loss",
    ACCURACY: "model accuracy",
    KL: "KL(Q‖P)",
    KL_UNSEEN: "KL(Q‖P) on next states never shown",
    VISITED: "visited states",
    OPTIONS: "options discovered",
}
EXPLORER_LABELS = {
    "surprise_hel": "Surprise-HEL",
    "ex2": "EX2",
    "random": "random",
    "count": "count",
    "surprise": "surprise (flat)",
    "surprise_options": "Surprise-HEL without override",
    "count_hel": "HEL driven by count",
    "oracle": "oracle (limit)",
}
# Surprise-HEL first, then the paper's baselines in its order (EX2, random), then ours, the ablations and the
# limit; others alphabetically.
EXPLORER_ORDER = ("surprise_hel", "ex2", "random", "count", "surprise", "surprise_options", "count_hel", "oracle")
EXPLORER_COLORS = {
    "surprise_hel": "tab:red",
    "ex2": "tab:blue",
    "random": "tab:gray",
    "count": "tab:green",
    "surprise": "tab:orange",
    "surprise_options": "tab:purple",
    "count_hel": "tab:olive",
    "oracle": "black",
}
# Explorers that are no baseline for Table 1: the oracle is the limit every explorer is drawn against.
NOT_BASELINES = ("oracle",)
MAP_TAGS = ("maps/visits", "maps/intrinsic_reward", "maps/surprise")
OPTION_POLICY_TAG = re.compile(r"options/(?P<name>[^/]+)/policy")

# Keep every scalar (0 = no limit): EventAccumulator's default guidance keeps only a reservoir sample of each
# tag's points. Images and tensors are not needed for curves; one of each is kept.
_SCALARS_IN_FULL = {"scalars": 0, "images": 1, "tensors": 1, "histograms": 1, "compressedHistograms": 1, "audio": 1}
# Config keys that may differ between the seeds of one curve without making them different experiments (the
# explorer and the domain are the curve's own; the map is compared by its content, not its path).
_BOOKKEEPING_KEYS = (
    "agent",
    "env.id",
    "env.map_file",
    "seed",
    "run.out_dir",
    "run.progress",
    "run.threads",
    "run.checkpoint_every",
    "run.keep_checkpoint",
    "eval.images",
    "eval.image_every",
)


class AnalysisError(Exception):
    """Runs cannot be analysed as asked; the message is one line saying why (and where)."""


class AnalysisWarning(UserWarning):
    """Something about the runs a reader of the results should know; the analysis goes on."""


class UnfinishedRunsWarning(AnalysisWarning):
    """Some runs found have no final_metrics.json yet and were left out."""


class NotARunWarning(AnalysisWarning):
    """Directories with a config.yaml and events that hel-train did not write (e.g. hel-plan's) were left out."""


class Series(NamedTuple):
    """One scalar tag of one run: logged steps (increasing, unique) and their values."""

    steps: np.ndarray
    values: np.ndarray


@dataclass(frozen=True)
class Run:
    """One run directory, its identity and all its scalars."""

    path: Path
    explorer: str
    domain: str
    seed: int
    finished: bool
    config: dict
    scalars: dict[str, Series]
    image_tags: tuple[str, ...]

    @property
    def name(self) -> str:
        return self.path.name


# -- finding and loading runs --------------------------------------------------------------------------------


def user_path(path: str | Path) -> Path:
    """A path the user gave (e.g. in ``HEL_RUNS_DIR``), a relative one read from where they ran the command.

    A notebook's kernel runs in the notebook's folder, not where ``jupyter execute`` or ``jupyter lab`` was typed,
    so ``HEL_RUNS_DIR=runs/paper_10x10`` would be looked for in ``notebooks/runs/paper_10x10``. The shell's ``PWD``
    variable, which the kernel inherits, still names the directory the command was typed in; without it (no shell),
    the path is read from the current directory.
    """
    path = Path(path).expanduser()
    if path.is_absolute():
        return path
    typed_in = os.environ.get("PWD")
    return (Path(typed_in) if typed_in and Path(typed_in).is_dir() else Path.cwd()) / path


def find_run_dirs(root: str | Path) -> list[Path]:
    """Every hel-train run directory at or below ``root``, sorted.

    A run directory holds ``config.yaml`` with an ``agent`` (a hel-train config) and a TensorBoard events file.
    Directories with both files but another kind of config (``hel-plan``'s output) are left out with an
    AnalysisWarning naming them. Raises AnalysisError for a missing path, a file, an empty directory, a directory
    with no run in it, or a config.yaml that cannot be read.
    """
    root = Path(root)
    if not root.exists():
        raise AnalysisError(f"{root}: no such directory")
    if not root.is_dir():
        raise AnalysisError(f"{root}: not a directory")
    if not any(root.iterdir()):
        raise AnalysisError(f"{root}: empty directory, no runs to analyse")
    candidates = sorted({p.parent for p in root.rglob(CONFIG_FILE) if any(p.parent.glob(EVENTS_GLOB))})
    dirs = [d for d in candidates if "agent" in read_config(d)]
    others = [d for d in candidates if d not in dirs]
    if others:
        names = ", ".join(str(d) for d in others[:3]) + (", ..." if len(others) > 3 else "")
        warnings.warn(
            f"left out {len(others)} director{'y' if len(others) == 1 else 'ies'} whose {CONFIG_FILE} is not a "
            f"hel-train run's (no agent): {names}",
            NotARunWarning,
            stacklevel=2,
        )
    if not dirs:
        raise AnalysisError(f"{root}: no runs (no directory at or below it holds {CONFIG_FILE} and an events file)")
    return dirs


def read_config(run_dir: Path) -> dict:
    """The run's ``config.yaml`` as plain data; raises AnalysisError if it cannot be read or is not a mapping.

    Plain YAML rather than TrainConfig: old runs stay readable when the config schema gains or loses keys.
    """
    path = run_dir / CONFIG_FILE
    try:
        config = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as err:
        raise AnalysisError(f"{path}: cannot read: {err}".splitlines()[0]) from err
    if not isinstance(config, dict):
        raise AnalysisError(f"{path}: not a mapping")
    return config


def read_scalars(run_dir: str | Path) -> tuple[dict[str, Series], tuple[str, ...]]:
    """All scalar points of a run directory (every point: the size guidance is lifted) and its image tags.

    EventAccumulator reads every event file of the directory in order and drops the points a killed run wrote
    after its last checkpoint, as TensorBoard does (``purge_step``), so a resumed run has each step once. Should
    a step still occur twice, the point written last is kept.
    """
    # Imported here: the TensorBoard loader is only needed when event files are read.
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    accumulator = EventAccumulator(str(run_dir), size_guidance=_SCALARS_IN_FULL)
    # That purge is what a resumed run asks for, not news: TensorBoard's warning of it (a line per tag group, for
    # every resumed run of a report) is kept quiet while these files are read.
    tensorboard_log = logging.getLogger("tensorboard")
    level = tensorboard_log.level
    tensorboard_log.setLevel(logging.ERROR)
    try:
        accumulator.Reload()
    finally:
        tensorboard_log.setLevel(level)
    tags = accumulator.Tags()
    scalars = {}
    for tag in tags["scalars"]:
        last_by_step = {event.step: event.value for event in accumulator.Scalars(tag)}
        steps = np.array(sorted(last_by_step), dtype=np.int64)
        scalars[tag] = Series(steps, np.array([last_by_step[s] for s in steps], dtype=np.float64))
    return scalars, tuple(tags["images"])


def domain_of(config: Mapping) -> str:
    """The domain of a run: its env id without the namespace, or its map file's stem if it used one (the id's own
    map was then not used)."""
    env = config.get("env") or {}
    env_id = env.get("id")
    if not isinstance(env_id, str):
        raise KeyError("env.id")
    return world_name(env_id, str(env["map_file"]) if env.get("map_file") else None)


def load_run(run_dir: str | Path) -> Run:
    """One run directory: identity from its ``config.yaml``, scalars from its event files."""
    run_dir = Path(run_dir)
    config = read_config(run_dir)
    try:
        explorer, seed, domain = str(config["agent"]), int(config["seed"]), domain_of(config)
    except KeyError as err:
        raise AnalysisError(f"{run_dir / CONFIG_FILE}: no {err.args[0]}") from err
    except (TypeError, ValueError) as err:
        raise AnalysisError(f"{run_dir / CONFIG_FILE}: seed is not an integer: {config.get('seed')!r}") from err
    scalars, image_tags = read_scalars(run_dir)
    finished = read_final_metrics(run_dir) is not None
    return Run(run_dir, explorer, domain, seed, finished, config, scalars, image_tags)


def load_runs(root: str | Path, *, include_unfinished: bool = False) -> list[Run]:
    """Every run below ``root``, sorted by domain, explorer (Table 1's order) and seed.

    By default only finished runs (with a readable ``final_metrics.json``) count; unfinished ones are left out
    with an UnfinishedRunsWarning naming how many. With ``include_unfinished=True`` they are analysed too, and
    since curves are aligned on the steps all runs of a group logged, a group is then cut at its shortest run.
    Runs of a domain that differ in their settings get them in their domain (:func:`_split_by_settings`).
    Raises AnalysisError when no run is left, or when two runs claim the same explorer, domain and seed
    (averaging both would count that seed twice).
    """
    dirs = find_run_dirs(root)
    finished = [d for d in dirs if read_final_metrics(d) is not None]
    unfinished = [d for d in dirs if d not in finished]
    if not include_unfinished:
        if not finished:
            raise AnalysisError(
                f"{root}: {len(dirs)} run(s), none finished (no {FINAL_METRICS_FILE}); "
                "include unfinished runs to analyse them anyway"
            )
        if unfinished:
            names = ", ".join(d.name for d in unfinished[:3]) + (", ..." if len(unfinished) > 3 else "")
            warnings.warn(
                f"{root}: left out {len(unfinished)} unfinished run(s) (no {FINAL_METRICS_FILE}): {names}",
                UnfinishedRunsWarning,
                stacklevel=2,
            )
        dirs = finished
    runs = _split_by_settings([load_run(d) for d in dirs])
    seen: dict[tuple[str, str, int], Path] = {}
    for run in runs:
        key = (run.domain, run.explorer, run.seed)
        if key in seen:
            raise AnalysisError(
                f"two runs of {run.explorer} on {run.domain} with seed {run.seed}: {seen[key]} and {run.path}; "
                "analyse them from separate directories"
            )
        seen[key] = run.path
    runs.sort(key=lambda r: (domain_sort_key(r.domain), explorer_sort_key(r.explorer), r.seed))
    return runs


def _flatten(tree: Mapping, prefix: str = "") -> dict[str, object]:
    flat: dict[str, object] = {}
    for key, value in tree.items():
        if isinstance(value, Mapping):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


# How the options learn and plan (the settings OptionSet is built from): read by an explorer that runs options
# only. Other ``options.*`` keys are not here: a flat explorer reads some of them (``stall_steps``, the areas').
SKILL_SETTINGS = frozenset(
    f"options.{name}"
    for name in inspect.signature(OptionSet.__init__).parameters
    if name not in ("self", "world", "gamma")
)


@functools.cache  # one explorer built per name, not one per run and setting
def _explorer(name: str):
    return EXPLORERS[name]()


def _unread(run: Run, key: str) -> bool:
    """A setting the run's explorer never reads: r_int's (``intrinsic.*``) for an explorer with another reward than
    surprise (Eqs. 9–11), the skills' (:data:`SKILL_SETTINGS`) for one without options. An explorer this code does
    not know reads everything."""
    if run.explorer not in EXPLORERS or not (key.startswith("intrinsic.") or key in SKILL_SETTINGS):
        return False
    explorer = _explorer(run.explorer)
    return explorer.reward != "surprise" if key.startswith("intrinsic.") else not explorer.uses_options


def _settings(run: Run) -> dict[str, object]:
    """What makes a run the experiment it is: its config but the bookkeeping, and its map's content."""
    settings = {k: v for k, v in _flatten(run.config).items() if k not in _BOOKKEEPING_KEYS}
    digest = read_map_digest(run.path)
    if digest is not None:
        settings["map_sha256"] = digest[:8]
    return settings


def _split_by_settings(runs: Sequence[Run]) -> list[Run]:
    """Runs of one domain that differ in a setting (say slip, model.lr, total steps, features or the map file's
    content) are different experiments: each gets the settings its domain's runs differ in appended to its domain
    (``FourRooms-v0 [model.lr=0.5]``), so that they make separate curves and Table 1 rows, never one average.
    A setting differs only if it differs among the runs whose explorer reads it (count's runs may carry any
    r_int decay: they are one experiment with Surprise-HEL's as long as Surprise-HEL's runs agree on it).
    """
    by_domain: dict[str, list[Run]] = defaultdict(list)
    for run in runs:
        by_domain[run.domain].append(run)
    split = []
    for domain, group in by_domain.items():
        settings = [_settings(run) for run in group]
        # Only keys every run has: a key missing from older runs' configs came with a later version of the config,
        # not with a different experiment.
        keys = sorted(set.intersection(*(set(flat) for flat in settings)))
        differing = [
            key
            for key in keys
            if len({repr(flat[key]) for run, flat in zip(group, settings) if not _unread(run, key)}) > 1
        ]
        for run, flat in zip(group, settings):
            if differing:
                settings = ", ".join(f"{k}={flat[k]}" for k in differing)
                run = dataclasses.replace(run, domain=f"{domain}{_SETTINGS_OPEN}{settings}]")
            split.append(run)
    return split


_SETTINGS_OPEN = " ["  # a domain's settings, after its world (:func:`_split_by_settings`, :func:`base_domain`)


def base_domain(domain: str) -> str:
    """The world of a domain, without the settings its runs differ in: ``FourRooms-v0 [env.slip=0.1]`` ->
    ``FourRooms-v0`` (the domains of one world that :func:`_split_by_settings` tells apart)."""
    return domain.partition(_SETTINGS_OPEN)[0]


def runs_by_curve(runs: Iterable[Run]) -> dict[tuple[str, str], list[Run]]:
    groups: dict[tuple[str, str], list[Run]] = defaultdict(list)
    for run in runs:
        groups[run.domain, run.explorer].append(run)
    return dict(groups)


def group_sizes(runs: Iterable[Run]) -> dict[tuple[str, str], int]:
    """How many runs each (domain, explorer) has, in the order of ``runs``."""
    return {key: len(group) for key, group in runs_by_curve(runs).items()}


def explorer_sort_key(explorer: str) -> tuple[int, str]:
    return (EXPLORER_ORDER.index(explorer), "") if explorer in EXPLORER_ORDER else (len(EXPLORER_ORDER), explorer)


def domain_sort_key(domain: str) -> list[object]:
    """Natural order, so that 10x10 comes before 20x20."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", domain)]


def explorer_label(explorer: str) -> str:
    return EXPLORER_LABELS.get(explorer, explorer)


def domain_label(domain: str) -> str:
    """``HouseholdExplore-10x10-v0`` → ``Household 10 × 10`` (settings in brackets kept); others keep their id."""
    name, bracket, settings = domain.partition(" [")
    match = re.fullmatch(r"Household\w*-(\d+)x(\d+)-v\d+", name)
    return f"Household {match[1]} × {match[2]}{bracket}{settings}" if match else domain


def explorers_of(runs: Iterable[Run]) -> list[str]:
    return sorted({run.explorer for run in runs}, key=explorer_sort_key)


def domains_of(runs: Iterable[Run]) -> list[str]:
    return sorted({run.domain for run in runs}, key=domain_sort_key)


def describe_runs(runs: Sequence[Run]) -> str:
    """A Markdown table: per domain and explorer, how many runs, their seeds and the last step of all of them."""
    lines = ["| domain | explorer | runs | seeds | steps (common to all) |", "|---|---|---|---|---|"]
    for (domain, explorer), group in runs_by_curve(runs).items():
        seeds = ", ".join(str(run.seed) for run in group)
        last = min(int(run.scalars[LOSS].steps[-1]) if LOSS in run.scalars else 0 for run in group)
        finished = sum(run.finished for run in group)
        count = f"{len(group)}" if finished == len(group) else f"{len(group)} ({len(group) - finished} unfinished)"
        lines.append(f"| {domain_label(domain)} | {explorer_label(explorer)} | {count} | {seeds} | {last} |")
    return "\n".join(lines)


def select_run(
    runs: Sequence[Run],
    *,
    explorer: str | None = None,
    domain: str | None = None,
    seed: int | None = None,
    with_images: bool = True,
) -> Run:
    """The first run (in load order) matching the given explorer, domain and seed; raises AnalysisError if none.

    With ``with_images`` only runs that logged map pictures qualify (runs made with ``eval.images=false`` have none).
    """
    wanted = {"explorer": explorer, "domain": domain, "seed": seed}
    for run in runs:
        if all(value is None or getattr(run, key) == value for key, value in wanted.items()):
            if not with_images or any(tag in MAP_TAGS for tag in run.image_tags):
                return run
    asked = ", ".join(f"{key}={value}" for key, value in wanted.items() if value is not None) or "any run"
    extra = " with map images (runs made with eval.images=false have none)" if with_images else ""
    raise AnalysisError(f"no run matches {asked}{extra}")


# -- the tidy table ------------------------------------------------------------------------------------------

TIDY_FIELDS = ("explorer", "domain", "seed", "run", "step", "metric", "value")


def tidy_table(runs: Sequence[Run], metrics: Iterable[str] | None = None) -> np.ndarray:
    """One row per (run, metric, step): a numpy structured array with fields :data:`TIDY_FIELDS`.

    ``metrics`` limits the tags (default: every scalar tag of every run). ``run`` is the run directory's name.
    """
    wanted = None if metrics is None else set(metrics)
    rows = []
    for run in runs:
        for metric, series in run.scalars.items():
            if wanted is not None and metric not in wanted:
                continue
            rows.extend(
                (run.explorer, run.domain, run.seed, run.name, int(step), metric, float(value))
                for step, value in zip(series.steps, series.values)
            )

    def width(column: int) -> int:
        return max((len(row[column]) for row in rows), default=1)

    dtype = [
        ("explorer", f"U{width(0)}"),
        ("domain", f"U{width(1)}"),
        ("seed", np.int64),
        ("run", f"U{width(3)}"),
        ("step", np.int64),
        ("metric", f"U{width(5)}"),
        ("value", np.float64),
    ]
    return np.array(rows, dtype=dtype)


def write_csv(path: str | Path, header: Sequence[str], rows: Iterable[Sequence[object]]) -> None:
    """A CSV file with a header line; floats written with repr precision."""
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        writer.writerows(rows)


# -- planning results ----------------------------------------------------------------------------------------


def find_plan_outputs(root: str | Path) -> list[Path]:
    """The ``hel-plan`` output directories below ``root``: those holding ``results.csv`` and ``summary.json``
    (read back with :func:`hel_torch.experiments.plan.read_results`)."""
    return sorted(p.parent for p in Path(root).rglob("summary.json") if (p.parent / "results.csv").is_file())


def find_planning_results(root: str | Path, *, exclude: Iterable[str | Path] = ()) -> list[Path]:
    """CSV files below ``root`` that look like ``hel-plan`` results (a header naming a planner or a budget).

    Their format is not fixed yet: hel-report names them and leaves them out rather than guess at them.
    """
    excluded = [Path(p).resolve() for p in exclude]
    found = []
    for path in sorted(Path(root).rglob("*.csv")):
        if any(path.resolve().is_relative_to(e) for e in excluded):
            continue
        try:
            with open(path, newline="") as handle:
                header = next(csv.reader(handle), [])
        except (OSError, UnicodeDecodeError, csv.Error):
            continue
        names = {column.strip().lower() for column in header}
        if names & {"planner", "budget", "simulations"}:
            found.append(path)
    return found
