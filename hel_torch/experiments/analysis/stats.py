"""Curves and bands: the runs of a group aligned on the steps they all logged, their mean and a percentile
bootstrap band that resamples whole runs (seeds)."""

from __future__ import annotations

import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats

from hel_torch.experiments.analysis.runs import (
    FIGURE4_METRICS,
    AnalysisError,
    Run,
    runs_by_curve,
)

CONFIDENCE = 0.95
RESAMPLES = 9999  # scipy's default number of bootstrap resamples
ANALYSIS_SEED = 0
# Bootstrap resamples are drawn in batches holding at most this many numbers, so that 100 seeds × many steps
# × 9999 resamples stay within memory.
_BATCH_ELEMENTS = 4_000_000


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


# -- curves and bands ----------------------------------------------------------------------------------------


def curve_groups(runs: Sequence[Run], metric: str, *, skip_missing: bool = False) -> dict[tuple[str, str], CurveGroup]:
    """The runs of each (domain, explorer), aligned on the steps all of them logged ``metric`` at.

    Reading: no interpolation; a step some run lacks is left out of the group's curve (counted in
    ``dropped_steps``). A run without the metric raises AnalysisError, unless ``skip_missing`` (for tags only
    some explorers log, like ``options/count``), which leaves it out.
    """
    groups = {}
    for (domain, explorer), group in runs_by_curve(runs).items():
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


def nearest_step(steps: np.ndarray | Sequence[int], fraction: float) -> int:
    """The index of the logged step nearest ``fraction`` of the last one (no interpolation; on a tie the earlier):
    where every table reads a run's ¼, ½ and end."""
    steps = np.asarray(steps)
    return int(np.abs(steps - fraction * steps[-1]).argmin())


def random_stream(*names: object, seed: int) -> np.random.Generator:
    """A random stream fixed by the analysis seed and the name of what it resamples."""
    return np.random.default_rng([seed, zlib.crc32(repr(names).encode())])


def resample_batch(n_numbers_per_resample: int) -> int:
    return max(1, _BATCH_ELEMENTS // max(1, n_numbers_per_resample))


def mean_band(
    group: CurveGroup, *, confidence: float = CONFIDENCE, n_resamples: int = RESAMPLES, seed: int = ANALYSIS_SEED
) -> Band:
    """Mean over runs per step and its percentile bootstrap interval (runs resampled), vectorised over steps."""
    rng = random_stream("band", group.metric, group.domain, group.explorer, seed=seed)
    low, high = mean_interval(group.values, confidence=confidence, n_resamples=n_resamples, rng=rng)
    mean = group.values.mean(axis=0)
    return Band(group.domain, group.explorer, group.metric, group.steps, mean, low, high, group.values.shape[0])


def mean_interval(
    values: np.ndarray, *, confidence: float, n_resamples: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The percentile bootstrap interval of the mean over rows (runs, or pairs of runs) of ``values`` ``[n, T]``,
    per column (step), rows resampled; NaN where there is one row (no spread to resample from)."""
    if values.shape[0] < 2:
        nothing = np.full(values.shape[1], np.nan)
        return nothing, nothing.copy()
    result = stats.bootstrap(
        (values,),
        np.mean,
        axis=0,
        vectorized=True,
        n_resamples=n_resamples,
        batch=resample_batch(values.size),
        confidence_level=confidence,
        method="percentile",  # BCa is undefined where all runs agree (e.g. at step 0)
        rng=rng,
    )
    return result.confidence_interval.low, result.confidence_interval.high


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
