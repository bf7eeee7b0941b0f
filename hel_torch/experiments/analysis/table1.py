"""Table 1 (§5.3.1): Surprise-HEL against each baseline, the maximum difference and relative increase over
the curve with bootstrap intervals, and the curves at chosen steps."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats

from hel_torch.experiments.analysis.runs import (
    ACCURACY,
    HEL,
    METRIC_LABELS,
    NOT_BASELINES,
    VISITED,
    AnalysisError,
    Run,
    domain_label,
    domain_sort_key,
    domains_of,
    explorer_label,
    explorer_sort_key,
    explorers_of,
    runs_by_curve,
    write_csv,
)
from hel_torch.experiments.analysis.stats import (
    ANALYSIS_SEED,
    CONFIDENCE,
    RESAMPLES,
    Band,
    curve_groups,
    nearest_step,
    random_stream,
    resample_batch,
)

TABLE1_METRICS = (ACCURACY, VISITED)  # Table 1: "model learning" and "skill learning"
TABLE1_SECTIONS = {
    ACCURACY: ("The comparison in model learning", "model accuracy", "percentage points", 100.0),
    VISITED: ("The comparison in skill learning", "visited states", "states", 1.0),
}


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
        batch=resample_batch(hel.size + baseline.size),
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
                    rng = random_stream("table1", metric, domain, baseline, relative, seed=seed)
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
        have = ", ".join(f"{explorer} on {domain}" for domain, explorer in runs_by_curve(runs)) or "nothing"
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
                early = {
                    step: " †" if step < cell.first_option_update else ""
                    for step in (cell.difference_step, cell.increase_step)
                }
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
            targets = sorted({common[nearest_step(common, f)] for f in fractions})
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
