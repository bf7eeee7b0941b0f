"""Analysis of exploration runs: the curves of the paper's Figure 4 and the numbers of its Table 1 (§5.2–5.3.1).

``hel-report`` (:mod:`hel_torch.report`) and ``notebooks/analysis.ipynb`` both call this module::

    runs = load_runs("runs/sweep")                      # every finished run below the directory
    bands = compute_bands(runs)                         # mean and 95% bootstrap band per step
    figure = plot_bands(bands)                          # Figure 4: loss, accuracy, visited states × domains
    rows = table1(runs)                                 # Table 1: Surprise-HEL against each baseline
    print(table1_markdown(rows))

A *run* is a directory written by ``hel-train``: ``config.yaml`` plus TensorBoard event files, and
``final_metrics.json`` once it finished. Runs are found recursively, so a sweep may nest them
(``root/<domain>/<explorer>/seed_3/``). A run's *explorer* is its config's ``agent`` and its *domain*
the world it ran on: the environment id without the namespace (``HouseholdExplore-10x10-v0``), or the
stem of its map file when it used one (``room5``), as its run directory is named, and the settings it
differs in from other runs of that world (``FourRooms-v0 [env.slip=0.1]``): runs with other settings, or on
another version of a map file, are another experiment, never averaged with the others. Runs of one explorer
on one domain are the seeds of one curve.

Where the paper leaves the statistics open, we read it as follows (each reading is repeated where it is coded):

* Curves are averaged over runs at the steps *every* run of the group logged (no interpolation).
* Bands and Table 1 intervals are percentile bootstrap intervals (``scipy.stats.bootstrap``), resampling
  whole runs (seeds), independently within each explorer; the random stream of each band and each Table 1
  cell is fixed by the analysis seed and the cell's name, so the same runs always give the same numbers.
* Table 1 compares the mean curves at the steps both explorers logged, including step 0; "Increase" is
  (mean_HEL − mean_b) / mean_b, maximised over the steps where mean_b > 0. Accuracy differences are in
  percentage points, as the paper reports them.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import os
import re
import warnings
import zlib
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import yaml
from scipy import stats

from hel_torch.envs import world_name
from hel_torch.runfiles import CONFIG as CONFIG_FILE
from hel_torch.runfiles import FINAL_METRICS as FINAL_METRICS_FILE
from hel_torch.runfiles import read_final_metrics, read_map_digest

EVENTS_GLOB = "events.out.tfevents.*"

HEL = "surprise_hel"
LOSS, ACCURACY, KL, VISITED, OPTIONS = (
    "model/loss",
    "model/accuracy",
    "model/kl",
    "explore/visited_states",
    "options/count",
)
FIGURE4_METRICS = (LOSS, ACCURACY, VISITED)  # the rows of Figure 4: (a, b) loss, (c, d) accuracy, (e, f) visits
EXTRA_METRICS = (KL, OPTIONS)  # measured too (SPEC "What is measured"), not in the paper's figure
TABLE1_METRICS = (ACCURACY, VISITED)  # Table 1: "model learning" and "skill learning"
METRIC_LABELS = {
    LOSS: "model loss",
    ACCURACY: "model accuracy",
    KL: "KL(Q‖P)",
    VISITED: "visited states",
    OPTIONS: "options discovered",
}
TABLE1_SECTIONS = {
    ACCURACY: ("The comparison in model learning", "model accuracy", "percentage points", 100.0),
    VISITED: ("The comparison in skill learning", "visited states", "states", 1.0),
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

CONFIDENCE = 0.95
RESAMPLES = 9999  # scipy's default number of bootstrap resamples
ANALYSIS_SEED = 0
# Bootstrap resamples are drawn in batches holding at most this many numbers, so that 100 seeds × many steps
# × 9999 resamples stay within memory.
_BATCH_ELEMENTS = 4_000_000

# Keep every scalar (0 = no limit): EventAccumulator's default guidance keeps only a reservoir sample of each
# tag's points. Images and tensors are not needed for curves; one of each is kept.
_SCALARS_IN_FULL = {"scalars": 0, "images": 1, "tensors": 1, "histograms": 1, "compressedHistograms": 1, "audio": 1}
_IMAGES_IN_FULL = {"scalars": 1, "images": 0, "tensors": 1, "histograms": 1, "compressedHistograms": 1, "audio": 1}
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


@dataclass(frozen=True)
class CurveGroup:
    """The runs of one explorer on one domain, one metric, aligned on the steps they all logged."""

    domain: str
    explorer: str
    metric: str
    steps: np.ndarray  # [T]
    values: np.ndarray  # [n_runs, T]
    seeds: tuple[int, ...]
    runs: tuple[Path, ...]
    dropped_steps: int  # steps logged by some runs of the group but not all, left out


@dataclass(frozen=True)
class Band:
    """Mean over runs per step with a bootstrap confidence band (NaN where it cannot be computed: one run)."""

    domain: str
    explorer: str
    metric: str
    steps: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    n_runs: int


@dataclass(frozen=True)
class Table1Cell:
    """One baseline on one domain for one metric: Table 1's Difference and Increase, with intervals.

    ``difference`` is max_t (mean_HEL(t) − mean_b(t)) in ``unit`` (percentage points for accuracy);
    ``increase_pct`` is max_t (mean_HEL(t) − mean_b(t)) / mean_b(t) in percent. ``*_step`` is the step
    where the maximum is reached; the intervals are NaN when either explorer has a single run.
    """

    metric: str
    domain: str
    baseline: str
    unit: str
    difference: float
    difference_low: float
    difference_high: float
    difference_step: int
    increase_pct: float
    increase_low: float
    increase_high: float
    increase_step: int
    n_hel: int
    n_baseline: int
    n_steps: int
    first_option_update: int  # T of Surprise-HEL's runs: a maximum before it owes nothing to the hierarchy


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
    accumulator.Reload()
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
        differing = [key for key in keys if len({repr(flat[key]) for flat in settings}) > 1]
        for run, flat in zip(group, settings):
            if differing:
                run = dataclasses.replace(run, domain=f"{domain} [{', '.join(f'{k}={flat[k]}' for k in differing)}]")
            split.append(run)
    return split


def _groups(runs: Iterable[Run]) -> dict[tuple[str, str], list[Run]]:
    groups: dict[tuple[str, str], list[Run]] = defaultdict(list)
    for run in runs:
        groups[run.domain, run.explorer].append(run)
    return dict(groups)


def group_sizes(runs: Iterable[Run]) -> dict[tuple[str, str], int]:
    """How many runs each (domain, explorer) has, in the order of ``runs``."""
    return {key: len(group) for key, group in _groups(runs).items()}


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
    for (domain, explorer), group in _groups(runs).items():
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


# -- curves and bands ----------------------------------------------------------------------------------------


def curve_groups(runs: Sequence[Run], metric: str, *, skip_missing: bool = False) -> dict[tuple[str, str], CurveGroup]:
    """The runs of each (domain, explorer), aligned on the steps all of them logged ``metric`` at.

    Reading: no interpolation; a step some run lacks is left out of the group's curve (counted in
    ``dropped_steps``). A run without the metric raises AnalysisError, unless ``skip_missing`` (for tags only
    some explorers log, like ``options/count``), which leaves it out.
    """
    groups = {}
    for (domain, explorer), group in _groups(runs).items():
        present = [run for run in group if metric in run.scalars]
        if len(present) < len(group) and not skip_missing:
            missing = next(run for run in group if metric not in run.scalars)
            raise AnalysisError(f"{missing.path}: no scalar '{metric}' in its event files")
        if not present:
            continue
        all_steps = [run.scalars[metric].steps for run in present]
        common = all_steps[0]
        for steps in all_steps[1:]:
            common = np.intersect1d(common, steps)
        if common.size == 0:
            raise AnalysisError(f"the runs of {explorer} on {domain} share no logged step of '{metric}'")
        values = np.stack(
            [run.scalars[metric].values[np.searchsorted(run.scalars[metric].steps, common)] for run in present]
        )
        union = np.unique(np.concatenate(all_steps))
        groups[domain, explorer] = CurveGroup(
            domain,
            explorer,
            metric,
            common,
            values,
            tuple(run.seed for run in present),
            tuple(run.path for run in present),
            int(union.size - common.size),
        )
    if not groups:
        raise AnalysisError(f"no run logged '{metric}'")
    return groups


def _stream(*names: object, seed: int) -> np.random.Generator:
    """A random stream fixed by the analysis seed and the name of what it resamples."""
    return np.random.default_rng([seed, zlib.crc32(repr(names).encode())])


def _batch(n_numbers_per_resample: int) -> int:
    return max(1, _BATCH_ELEMENTS // max(1, n_numbers_per_resample))


def mean_band(
    group: CurveGroup, *, confidence: float = CONFIDENCE, n_resamples: int = RESAMPLES, seed: int = ANALYSIS_SEED
) -> Band:
    """Mean over runs per step and its percentile bootstrap interval (runs resampled), vectorised over steps."""
    mean = group.values.mean(axis=0)
    if group.values.shape[0] < 2:  # one run: no spread to resample from
        low = high = np.full_like(mean, np.nan)
    else:
        result = stats.bootstrap(
            (group.values,),
            np.mean,
            axis=0,
            vectorized=True,
            n_resamples=n_resamples,
            batch=_batch(group.values.size),
            confidence_level=confidence,
            method="percentile",  # BCa is undefined where all runs agree (e.g. at step 0)
            rng=_stream("band", group.metric, group.domain, group.explorer, seed=seed),
        )
        low, high = result.confidence_interval.low, result.confidence_interval.high
    return Band(group.domain, group.explorer, group.metric, group.steps, mean, low, high, group.values.shape[0])


def compute_bands(
    runs: Sequence[Run],
    metrics: Sequence[str] = FIGURE4_METRICS,
    *,
    skip_missing: bool = False,
    confidence: float = CONFIDENCE,
    n_resamples: int = RESAMPLES,
    seed: int = ANALYSIS_SEED,
) -> dict[tuple[str, str, str], Band]:
    """Bands keyed by (metric, domain, explorer), for every metric, domain and explorer of ``runs``."""
    bands = {}
    for metric in metrics:
        for (domain, explorer), group in curve_groups(runs, metric, skip_missing=skip_missing).items():
            bands[metric, domain, explorer] = mean_band(
                group, confidence=confidence, n_resamples=n_resamples, seed=seed
            )
    return bands


BAND_FIELDS = ("metric", "domain", "explorer", "step", "n_runs", "mean", "low", "high")


def band_rows(bands: Mapping[tuple[str, str, str], Band]) -> list[tuple]:
    """The bands as rows of :data:`BAND_FIELDS`, one per step."""
    return [
        (band.metric, band.domain, band.explorer, int(step), band.n_runs, float(mean), float(low), float(high))
        for band in bands.values()
        for step, mean, low, high in zip(band.steps, band.mean, band.low, band.high)
    ]


# -- Table 1 -------------------------------------------------------------------------------------------------


def max_difference(hel: np.ndarray, baseline: np.ndarray) -> tuple[float, int]:
    """max_t (mean_HEL(t) − mean_b(t)) over the columns (steps) of ``[runs, steps]`` arrays, and its column."""
    gaps = hel.mean(axis=0) - baseline.mean(axis=0)
    return float(gaps.max()), int(gaps.argmax())


def max_increase(hel: np.ndarray, baseline: np.ndarray) -> tuple[float, int]:
    """max_t (mean_HEL(t) − mean_b(t)) / mean_b(t) over the steps where mean_b(t) > 0, and its column."""
    ratios = _ratios(hel.mean(axis=0), baseline.mean(axis=0))
    return float(ratios.max()), int(ratios.argmax())


def _ratios(mean_hel: np.ndarray, mean_baseline: np.ndarray) -> np.ndarray:
    # A step where the baseline's mean is 0 has no relative increase; -inf keeps it out of the maximum.
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(mean_baseline > 0, (mean_hel - mean_baseline) / mean_baseline, -np.inf)


def _max_gap_interval(
    hel: np.ndarray,
    baseline: np.ndarray,
    relative: bool,
    *,
    confidence: float,
    n_resamples: int,
    rng: np.random.Generator,
) -> tuple[float, float]:
    """Two-sample percentile bootstrap interval of the maximum (relative) gap between the mean curves.

    The samples given to ``scipy.stats.bootstrap`` are the run indices of each explorer, resampled
    independently (``paired=False``); the statistic looks the resampled runs' curves up, averages them per
    step and maximises over steps. This is scipy's two-sample bootstrap of whole curves: scipy's vectorised
    statistic may only reduce the sample axis, and the maximum over steps must reduce another one, which
    indices let us do without relying on how scipy lays out its batches.
    """

    def statistic(hel_index: np.ndarray, baseline_index: np.ndarray, axis: int = -1) -> np.ndarray:
        hel_curves = hel[np.moveaxis(hel_index, axis, -1).astype(np.intp)]  # [..., n_hel, T]
        baseline_curves = baseline[np.moveaxis(baseline_index, axis, -1).astype(np.intp)]
        mean_hel, mean_baseline = hel_curves.mean(axis=-2), baseline_curves.mean(axis=-2)  # [..., T]
        gaps = _ratios(mean_hel, mean_baseline) if relative else mean_hel - mean_baseline
        return gaps.max(axis=-1)

    result = stats.bootstrap(
        (np.arange(hel.shape[0]), np.arange(baseline.shape[0])),
        statistic,
        vectorized=True,
        paired=False,
        n_resamples=n_resamples,
        batch=_batch(hel.size + baseline.size),
        confidence_level=confidence,
        method="percentile",  # BCa's jackknife is undefined when all runs agree
        rng=rng,
    )
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def table1(
    runs: Sequence[Run],
    *,
    confidence: float = CONFIDENCE,
    n_resamples: int = RESAMPLES,
    seed: int = ANALYSIS_SEED,
) -> list[Table1Cell]:
    """Table 1: for each Table 1 metric, domain and baseline b ≠ surprise_hel, the paper's Difference and Increase.

    Difference = max_t (mean_HEL(t) − mean_b(t)), Increase = max_t (mean_HEL(t) − mean_b(t)) / mean_b(t), over the
    steps both explorers logged (step 0 included). Accuracy differences are scaled to percentage points. A domain
    without surprise_hel runs, or with no other explorer, has no cells. Raises AnalysisError when no domain has
    both.
    """
    cells = []
    for metric in TABLE1_METRICS:
        _, _, unit, scale = TABLE1_SECTIONS[metric]
        groups = curve_groups(runs, metric)
        for domain in domains_of(runs):
            hel_group = groups.get((domain, HEL))
            if hel_group is None:
                continue
            for baseline in explorers_of(r for r in runs if r.domain == domain):
                if baseline == HEL or baseline in NOT_BASELINES:
                    continue
                base_group = groups[domain, baseline]
                steps, hel_at, base_at = np.intersect1d(hel_group.steps, base_group.steps, return_indices=True)
                if steps.size == 0:
                    raise AnalysisError(f"{HEL} and {baseline} on {domain} share no logged step of '{metric}'")
                hel, base = hel_group.values[:, hel_at], base_group.values[:, base_at]
                difference, difference_at = max_difference(hel, base)
                increase, increase_at = max_increase(hel, base)
                intervals = []
                for relative in (False, True):
                    if min(hel.shape[0], base.shape[0]) < 2:  # a single run has no spread to resample from
                        intervals.append((np.nan, np.nan))
                        continue
                    rng = _stream("table1", metric, domain, baseline, relative, seed=seed)
                    intervals.append(
                        _max_gap_interval(hel, base, relative, confidence=confidence, n_resamples=n_resamples, rng=rng)
                    )
                (difference_low, difference_high), (increase_low, increase_high) = intervals
                cells.append(
                    Table1Cell(
                        metric=metric,
                        domain=domain,
                        baseline=baseline,
                        unit=unit,
                        difference=difference * scale,
                        difference_low=difference_low * scale,
                        difference_high=difference_high * scale,
                        difference_step=int(steps[difference_at]),
                        increase_pct=increase * 100,
                        increase_low=increase_low * 100,
                        increase_high=increase_high * 100,
                        increase_step=int(steps[increase_at]),
                        n_hel=hel.shape[0],
                        n_baseline=base.shape[0],
                        n_steps=int(steps.size),
                        first_option_update=first_option_update(runs, domain),
                    )
                )
    if not cells:
        have = ", ".join(f"{explorer} on {domain}" for domain, explorer in _groups(runs)) or "nothing"
        raise AnalysisError(f"Table 1 needs {HEL} runs and runs of a baseline on the same domain; found {have}")
    return cells


def first_option_update(runs: Sequence[Run], domain: str) -> int:
    """T (``options.every``) of the Surprise-HEL runs on ``domain``: the step of the first option update."""
    hel = [r for r in runs if r.domain == domain and r.explorer == HEL]
    return min(int(r.config.get("options", {}).get("every", 1000)) for r in hel)


TABLE1_FIELDS = (
    "metric",
    "domain",
    "baseline",
    "unit",
    "difference",
    "difference_low",
    "difference_high",
    "difference_step",
    "increase_pct",
    "increase_low",
    "increase_high",
    "increase_step",
    "n_hel",
    "n_baseline",
    "n_steps",
    "first_option_update",
)


def table1_rows(cells: Sequence[Table1Cell]) -> list[tuple]:
    """The cells as rows of :data:`TABLE1_FIELDS` (for table1.csv)."""
    return [tuple(getattr(cell, name) for name in TABLE1_FIELDS) for cell in cells]


def write_table1_csv(cells: Sequence[Table1Cell], path: str | Path) -> None:
    write_csv(path, TABLE1_FIELDS, table1_rows(cells))


def _interval(low: float, high: float, suffix: str = "") -> str:
    return "" if np.isnan(low) else f" [{low:.2f}{suffix}, {high:.2f}{suffix}]"


def table1_markdown(cells: Sequence[Table1Cell], *, confidence: float = CONFIDENCE) -> str:
    """Table 1 in the paper's layout: a section per metric, a row per baseline, Difference and Increase per domain."""
    domains = sorted({cell.domain for cell in cells}, key=domain_sort_key)
    baselines = sorted({cell.baseline for cell in cells}, key=explorer_sort_key)
    by_key = {(cell.metric, cell.domain, cell.baseline): cell for cell in cells}
    level = f"{confidence:.0%}"
    lines = [
        "# Table 1. The performance comparison of model learning and skill learning under the same steps",
        "",
        "Surprise-HEL against each baseline at the same number of steps: Difference = max over steps of "
        "(mean Surprise-HEL − mean baseline); Increase = max over steps of that difference / mean baseline. "
        f"{level} bootstrap intervals in brackets (runs resampled independently within each explorer).",
    ]
    for metric in TABLE1_METRICS:
        title, quantity, unit, _ = TABLE1_SECTIONS[metric]
        if not any(key[0] == metric for key in by_key):
            continue
        header = ["Algorithm"] + [
            f"{domain_label(d)} {column}" for d in domains for column in ("Difference", "Increase")
        ]
        lines += ["", f"## {title} ({quantity}; Difference in {unit})", "", "| " + " | ".join(header) + " |"]
        lines.append("|" + "---|" * len(header))
        for baseline in baselines:
            row = [explorer_label(baseline)]
            for domain in domains:
                cell = by_key.get((metric, domain, baseline))
                if cell is None:
                    row += ["—", "—"]
                    continue
                early = {step: " †" if step < cell.first_option_update else "" for step in (cell.difference_step,
                                                                                          cell.increase_step)}
                row.append(
                    f"{cell.difference:.2f}{_interval(cell.difference_low, cell.difference_high)}"
                    f" at {cell.difference_step:,}{early[cell.difference_step]}"
                )
                row.append(
                    f"{cell.increase_pct:.2f}%{_interval(cell.increase_low, cell.increase_high, '%')}"
                    f" at {cell.increase_step:,}{early[cell.increase_step]}"
                )
            lines.append("| " + " | ".join(row) + " |")
    counts: dict[str, dict[str, int]] = {}
    for cell in cells:
        counts.setdefault(cell.domain, {HEL: cell.n_hel})[cell.baseline] = cell.n_baseline
    summaries = []
    for domain in domains:
        explorers = sorted(counts[domain], key=explorer_sort_key)
        summaries.append(
            f"{domain_label(domain)}: " + ", ".join(f"{explorer_label(e)} {counts[domain][e]}" for e in explorers)
        )
    runs_line = "; ".join(summaries)
    lines += ["", f"Runs: {runs_line}."]
    if any(min(c.difference_step, c.increase_step) < c.first_option_update for c in cells):
        lines += [
            "",
            "† The maximum falls before Surprise-HEL's first option update (step "
            f"{min(c.first_option_update for c in cells):,}): it owes nothing to the hierarchy. The gains at "
            "equal steps (gains_at_equal_steps.md) show the rest of the run.",
        ]
    return "\n".join(lines) + "\n"


def curves_at_steps_markdown(
    bands: Mapping[tuple[str, str, str], Band],
    metrics: Sequence[str] = TABLE1_METRICS,
    *,
    fractions: Sequence[float] = (0.125, 0.25, 0.5, 1.0),
    confidence: float = CONFIDENCE,
) -> str:
    """Each explorer's mean curve read at a few steps (``fractions`` of the domain's last common step), with
    its bootstrap band: the numbers behind Figure 4 at a glance, which Table 1's maxima alone do not show
    (a baseline ahead of Surprise-HEL everywhere still has a Difference ≥ 0, from step 0)."""
    lines = [
        "# The curves at equal steps",
        "",
        f"Mean over runs at the logged step nearest 1/8, 1/4, 1/2 and all of the run, {confidence:.0%} bootstrap band "
        "in brackets.",
    ]
    for metric in metrics:
        for domain in sorted({d for m, d, _ in bands if m == metric}, key=domain_sort_key):
            group = [band for (m, d, _), band in bands.items() if m == metric and d == domain]
            group.sort(key=lambda band: explorer_sort_key(band.explorer))
            common = sorted(set.intersection(*(set(band.steps.tolist()) for band in group)))
            if not common:
                continue
            # the logged step nearest each fraction of the last common step (no interpolation)
            targets = sorted({min(common, key=lambda step: abs(step - f * common[-1])) for f in fractions})
            scale = 100.0 if metric == ACCURACY else 1.0  # accuracy in percent, as in Table 1
            unit = " (%)" if metric == ACCURACY else ""
            lines += ["", f"## {METRIC_LABELS[metric]}{unit}, {domain_label(domain)}", ""]
            lines.append("| explorer | runs | " + " | ".join(f"step {t:,}" for t in targets) + " |")
            lines.append("|---|---|" + "---|" * len(targets))
            for band in group:
                row = [explorer_label(band.explorer), str(band.n_runs)]
                for target in targets:
                    i = int(np.flatnonzero(band.steps == target)[0])
                    mean, low, high = (scale * float(x[i]) for x in (band.mean, band.low, band.high))
                    row.append(f"{mean:.1f}" + ("" if np.isnan(low) else f" [{low:.1f}, {high:.1f}]"))
                lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


# -- figures -------------------------------------------------------------------------------------------------


def plot_bands(
    bands: Mapping[tuple[str, str, str], Band],
    metrics: Sequence[str] | None = None,
    domains: Sequence[str] | None = None,
    *,
    panel_letters: bool = True,
    panel_size: tuple[float, float] = (5.0, 3.4),
):
    """A grid of panels, one row per metric and one column per domain; each explorer a mean line and its band.

    With the default metrics (those of ``bands`` in :data:`FIGURE4_METRICS` order) and two domains this is
    the paper's Figure 4, its panels lettered (a)–(f) in the paper's order. Returns a matplotlib Figure that is
    not registered with pyplot (save it, or display it in a notebook).
    """
    from matplotlib.figure import Figure

    if not bands:
        raise AnalysisError("nothing to plot: no curves")
    present_metrics = {key[0] for key in bands}
    if metrics is None:
        order = [*FIGURE4_METRICS, *EXTRA_METRICS]
        metrics = [m for m in order if m in present_metrics] + sorted(present_metrics - set(order))
    if domains is None:
        domains = sorted({key[1] for key in bands}, key=domain_sort_key)
    for metric in metrics:
        if metric not in present_metrics:
            raise AnalysisError(f"nothing to plot for '{metric}'")
    explorers = sorted({key[2] for key in bands}, key=explorer_sort_key)
    figure = Figure(figsize=(panel_size[0] * len(domains), panel_size[1] * len(metrics)), layout="constrained")
    axes = figure.subplots(len(metrics), len(domains), squeeze=False)
    for row, metric in enumerate(metrics):
        for column, domain in enumerate(domains):
            ax = axes[row][column]
            for explorer in explorers:
                band = bands.get((metric, domain, explorer))
                if band is None:
                    continue
                color = EXPLORER_COLORS.get(explorer)
                label = f"{explorer_label(explorer)} (n={band.n_runs})"
                style = "--" if explorer in NOT_BASELINES else "-"
                ax.plot(band.steps, band.mean, style, color=color, label=label, linewidth=1.6)
                if not np.all(np.isnan(band.low)):
                    ax.fill_between(band.steps, band.low, band.high, color=color, alpha=0.25, linewidth=0)
            letter = f"({chr(ord('a') + row * len(domains) + column)}) " if panel_letters else ""
            ax.set_title(f"{letter}{METRIC_LABELS.get(metric, metric)} — {domain_label(domain)}", fontsize=10)
            ax.set_xlabel("steps")
            ax.set_ylabel(METRIC_LABELS.get(metric, metric))
            ax.grid(alpha=0.3)
            if ax.has_data():
                ax.legend(fontsize=8)
    return figure


def figure4(runs: Sequence[Run], **bootstrap: object):
    """The paper's Figure 4 for ``runs`` (bootstrap: confidence, n_resamples, seed as for :func:`compute_bands`)."""
    return plot_bands(compute_bands(runs, FIGURE4_METRICS, **bootstrap), FIGURE4_METRICS)


# -- map pictures --------------------------------------------------------------------------------------------


def run_images(run: Run | str | Path, *, step: int | None = None) -> dict[str, tuple[int, np.ndarray]]:
    """The map pictures of a run: ``{tag: (step, RGB array [H, W, 3])}`` for the ``maps/*`` tags and every
    option's ``options/<name>/policy``.

    ``step=None`` takes each tag's last picture; otherwise the pictures logged at ``step`` (an option learned
    later has none then). Raises AnalysisError if the run has no such pictures, or none at ``step``.
    """
    from PIL import Image
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    path = run.path if isinstance(run, Run) else Path(run)
    accumulator = EventAccumulator(str(path), size_guidance=_IMAGES_IN_FULL)
    accumulator.Reload()
    tags = [tag for tag in accumulator.Tags()["images"] if tag in MAP_TAGS or OPTION_POLICY_TAG.fullmatch(tag)]
    if not tags:
        raise AnalysisError(f"{path}: no map pictures in its event files (was it run with eval.images=false?)")
    # The three maps in MAP_TAGS order, then the options in natural order (D2 before D10).
    tags.sort(key=lambda tag: (0, MAP_TAGS.index(tag), []) if tag in MAP_TAGS else (1, 0, domain_sort_key(tag)))
    images = {}
    logged_steps: set[int] = set()
    for tag in tags:
        events = accumulator.Images(tag)
        logged_steps.update(event.step for event in events)
        chosen = events[-1] if step is None else next((e for e in reversed(events) if e.step == step), None)
        if chosen is not None:
            picture = Image.open(io.BytesIO(chosen.encoded_image_string)).convert("RGB")
            images[tag] = (int(chosen.step), np.asarray(picture))
    if not images:
        raise AnalysisError(f"{path}: no map pictures at step {step}; pictures were logged at {sorted(logged_steps)}")
    return images


def plot_run_images(run: Run | str | Path, *, step: int | None = None, columns: int = 4, panel: float = 3.2):
    """The map pictures of a run (visits, intrinsic reward, surprise, then option policies) as a Figure."""
    from matplotlib.figure import Figure

    images = run_images(run, step=step)
    rows = -(-len(images) // columns)
    figure = Figure(figsize=(panel * columns, panel * rows + 0.4), layout="constrained")
    axes = figure.subplots(rows, columns, squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, (tag, (at, picture)) in zip(axes.flat, images.items()):
        ax.imshow(picture)
        option = OPTION_POLICY_TAG.fullmatch(tag)
        ax.set_title(
            f"option {option['name']} policy" if option else tag.split("/", 1)[1].replace("_", " "), fontsize=9
        )
        ax.text(0.0, -0.02, f"step {at}", transform=ax.transAxes, va="top", fontsize=7)
    name = run.name if isinstance(run, Run) else Path(run).name
    figure.suptitle(name, fontsize=10)
    return figure


# -- planning results ----------------------------------------------------------------------------------------


def find_plan_outputs(root: str | Path) -> list[Path]:
    """The ``hel-plan`` output directories below ``root``: those holding ``results.csv`` and ``summary.json``
    (read back with :func:`hel_torch.plan.read_results`)."""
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
