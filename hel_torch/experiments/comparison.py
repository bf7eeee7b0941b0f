"""Explorers against each other at equal steps, and against the limit (the ``oracle``).

Table 1's statistic (the maximum over steps of a gain) can be won early and lost for the rest of a
run, and accuracy rewards over-confidence; what is read here instead:

* :func:`equal_step_gains`: Surprise-HEL − baseline at a few equal steps, for model accuracy,
  visited states and the exact mean KL(Q‖P) (lower is better), each with a two-sample bootstrap
  interval of the difference of means (seeds resampled within each explorer);
* :func:`steps_to_limit`: for each explorer the first logged step at which its mean curve reaches
  95% of the ceiling accuracy (the true model's accuracy on the evaluation set,
  ``model/accuracy_ceiling``) and the step at which its mean KL falls to a level, each as a ratio to
  the oracle's. The ``oracle`` explorer feeds the same learner from a generative model that samples
  every pair in turn: no explorer that has to walk can feed it better, so a ratio says how many
  times the oracle's steps an explorer needs. The KL level is the oracle's mean KL at a quarter of
  the run, a level every good explorer reaches within the run.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

from hel_torch.experiments.analysis import (
    ACCURACY,
    ANALYSIS_SEED,
    CONFIDENCE,
    HEL,
    KL,
    METRIC_LABELS,
    RESAMPLES,
    VISITED,
    Run,
    curve_groups,
    domain_label,
    domain_sort_key,
    domains_of,
    explorer_label,
    explorer_sort_key,
    explorers_of,
)
from hel_torch.experiments.analysis.stats import random_stream  # the bands' random streams, one per named cell

ORACLE = "oracle"
CEILING = "model/accuracy_ceiling"
GAIN_METRICS = (ACCURACY, VISITED, KL)
CEILING_SHARE = 0.95  # "95% of the ceiling accuracy"
KL_LEVEL_AT = 0.25  # the KL level: the oracle's mean KL at this fraction of the run


@dataclass(frozen=True)
class Gain:
    """Surprise-HEL − ``baseline`` at one step: means, their difference and its bootstrap interval."""

    metric: str
    domain: str
    baseline: str
    step: int
    hel: float
    other: float
    difference: float
    low: float
    high: float
    n_hel: int
    n_other: int


def _difference_interval(a: np.ndarray, b: np.ndarray, confidence: float, n_resamples: int, rng) -> tuple:
    if min(len(a), len(b)) < 2:
        return np.nan, np.nan
    result = stats.bootstrap(
        (a, b),
        lambda x, y, axis=-1: x.mean(axis=axis) - y.mean(axis=axis),
        vectorized=True,
        paired=False,
        n_resamples=n_resamples,
        confidence_level=confidence,
        method="percentile",
        rng=rng,
    )
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def equal_step_gains(
    runs: Sequence[Run],
    metrics: Sequence[str] = GAIN_METRICS,
    *,
    fractions: Sequence[float] = (0.25, 0.5, 1.0),
    confidence: float = CONFIDENCE,
    n_resamples: int = RESAMPLES,
    seed: int = ANALYSIS_SEED,
) -> list[Gain]:
    """Surprise-HEL − each other explorer at the logged steps nearest ``fractions`` of the last common step
    (5k, 10k, 20k on a 20k-step run); KL is in nats (negative: Surprise-HEL's model is closer to Q)."""
    gains = []
    for metric in metrics:
        groups = curve_groups(runs, metric, skip_missing=True)
        for domain in domains_of(runs):
            hel = groups.get((domain, HEL))
            if hel is None:
                continue
            for other_name in explorers_of(r for r in runs if r.domain == domain):
                other = groups.get((domain, other_name))
                if other_name == HEL or other is None:
                    continue
                common = np.intersect1d(hel.steps, other.steps)
                if common.size == 0:
                    continue
                targets = sorted({int(common[np.abs(common - f * common[-1]).argmin()]) for f in fractions})
                for step in targets:
                    a = hel.values[:, int(np.flatnonzero(hel.steps == step)[0])]
                    b = other.values[:, int(np.flatnonzero(other.steps == step)[0])]
                    rng = random_stream("gain", metric, domain, other_name, step, seed=seed)
                    low, high = _difference_interval(a, b, confidence, n_resamples, rng)
                    gains.append(
                        Gain(metric, domain, other_name, step, float(a.mean()), float(b.mean()),
                             float(a.mean() - b.mean()), low, high, len(a), len(b))
                    )  # fmt: skip
    return gains


@dataclass(frozen=True)
class StepsToLimit:
    """When an explorer's mean curve reaches 95% of the ceiling accuracy and the KL level (None: not in
    the run), and those steps as multiples of the oracle's."""

    domain: str
    explorer: str
    n_runs: int
    ceiling: float
    accuracy_step: int | None
    accuracy_ratio: float | None
    kl_level: float | None
    kl_step: int | None
    kl_ratio: float | None


def _first_step(steps: np.ndarray, reached: np.ndarray) -> int | None:
    hits = np.flatnonzero(reached)
    return int(steps[hits[0]]) if hits.size else None


def _ratio(step: int | None, oracle_step: int | None) -> float | None:
    return None if step is None or not oracle_step else step / oracle_step


def steps_to_limit(runs: Sequence[Run]) -> list[StepsToLimit]:
    """See the module docstring; empty where runs have no ``model/accuracy_ceiling`` (older runs)."""
    if not any(CEILING in run.scalars for run in runs):
        return []
    accuracy = curve_groups(runs, ACCURACY, skip_missing=True)
    kl = curve_groups(runs, KL, skip_missing=True)
    ceilings = curve_groups(runs, CEILING, skip_missing=True)
    rows = []
    for domain in domains_of(runs):
        explorers = [e for e in explorers_of(r for r in runs if r.domain == domain) if (domain, e) in ceilings]
        if not explorers:
            continue
        ceiling = float(ceilings[domain, explorers[0]].values.mean())
        oracle_kl = kl.get((domain, ORACLE))
        level = None
        if oracle_kl is not None:
            mean = oracle_kl.values.mean(0)
            level = float(mean[np.abs(oracle_kl.steps - KL_LEVEL_AT * oracle_kl.steps[-1]).argmin()])

        def reach(explorer: str, domain: str = domain, ceiling: float = ceiling, level: float | None = level):
            """The first steps at which the explorer's mean curves reach the two limits (None: never)."""
            acc = accuracy[domain, explorer]
            acc_step = _first_step(acc.steps, acc.values.mean(0) >= CEILING_SHARE * ceiling)
            kl_step = None
            if level is not None and (domain, explorer) in kl:
                group = kl[domain, explorer]
                kl_step = _first_step(group.steps, group.values.mean(0) <= level)
            return acc_step, kl_step

        oracle_acc_step, oracle_kl_step = reach(ORACLE) if (domain, ORACLE) in accuracy else (None, None)
        for explorer in explorers:
            acc_step, kl_step = reach(explorer)
            rows.append(
                StepsToLimit(domain, explorer, accuracy[domain, explorer].values.shape[0], ceiling,
                             acc_step, _ratio(acc_step, oracle_acc_step), level, kl_step,
                             _ratio(kl_step, oracle_kl_step))
            )  # fmt: skip
    return rows


def _show_step(step: int | None, ratio: float | None, last: str) -> str:
    if step is None:
        return f"not within {last} steps"
    return f"{step:,}" + ("" if ratio is None else f" ({ratio:.2f}×)")


def limits_markdown(rows: Sequence[StepsToLimit], runs: Sequence[Run]) -> str:
    """The steps-to-limit table, one section per domain."""
    lines = [
        "# Against the limit",
        "",
        f"First logged step at which each explorer's mean curve reaches {CEILING_SHARE:.0%} of the ceiling accuracy "
        "(the true model's accuracy on the evaluation set), and at which its mean KL(Q‖P) falls to the level the "
        f"oracle reaches at {KL_LEVEL_AT:.0%} of the run; in brackets, as multiples of the oracle's steps. The "
        "oracle feeds the same learner from a generative model that samples every state–action pair in turn.",
    ]
    for domain in sorted({row.domain for row in rows}, key=domain_sort_key):
        group = sorted((r for r in rows if r.domain == domain), key=lambda r: explorer_sort_key(r.explorer))
        last = max(int(r.scalars[ACCURACY].steps[-1]) for r in runs if r.domain == domain and ACCURACY in r.scalars)
        level = group[0].kl_level
        lines += [
            "",
            f"## {domain_label(domain)} (ceiling accuracy {group[0].ceiling:.3f}"
            + ("" if level is None else f"; KL level {level:.3f} nats")
            + ")",
            "",
            f"| explorer | runs | steps to {CEILING_SHARE:.0%} of the ceiling accuracy | steps to the KL level |",
            "|---|---|---|---|",
        ]
        for row in group:
            accuracy = _show_step(row.accuracy_step, row.accuracy_ratio, f"{last:,}")
            kl = _show_step(row.kl_step, row.kl_ratio, f"{last:,}") if level is not None else "—"
            lines.append(f"| {explorer_label(row.explorer)} | {row.n_runs} | {accuracy} | {kl} |")
    return "\n".join(lines) + "\n"


def gains_markdown(gains: Sequence[Gain], *, confidence: float = CONFIDENCE) -> str:
    """The gains at equal steps, one table per metric and domain: a row per other explorer, a column per step."""
    lines = [
        "# Surprise-HEL against each explorer at equal steps",
        "",
        f"Mean Surprise-HEL − mean other explorer at the same step, {confidence:.0%} bootstrap interval in brackets "
        "(seeds resampled within each explorer). Accuracy in percentage points; KL(Q‖P) in nats, lower is better, "
        "so a negative KL difference means Surprise-HEL's model is closer to the truth.",
    ]
    for metric in GAIN_METRICS:
        for domain in sorted({g.domain for g in gains if g.metric == metric}, key=domain_sort_key):
            group = [g for g in gains if g.metric == metric and g.domain == domain]
            steps = sorted({g.step for g in group})
            scale = 100.0 if metric == ACCURACY else 1.0
            digits = 3 if metric == KL else 1
            lines += ["", f"## {METRIC_LABELS[metric]}, {domain_label(domain)}", ""]
            lines.append("| Surprise-HEL − | " + " | ".join(f"step {s:,}" for s in steps) + " |")
            lines.append("|---|" + "---|" * len(steps))
            for other in sorted({g.baseline for g in group}, key=explorer_sort_key):
                row = [explorer_label(other)]
                for step in steps:
                    g = next((g for g in group if g.baseline == other and g.step == step), None)
                    if g is None:
                        row.append("—")
                        continue
                    text = f"{scale * g.difference:+.{digits}f}"
                    if not np.isnan(g.low):
                        text += f" [{scale * g.low:+.{digits}f}, {scale * g.high:+.{digits}f}]"
                    row.append(text)
                lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"
