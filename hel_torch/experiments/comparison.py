"""Explorers against each other at equal steps, and against the limit (the ``oracle``).

Table 1's statistic (the maximum over steps of a gain) can be won early and lost for the rest of a
run, and accuracy rewards over-confidence; what is read here instead:

* :func:`equal_step_gains`: Surprise-HEL − baseline at a few equal steps, for model accuracy,
  visited states and the exact mean KL(Q‖P) (lower is better), each with a two-sample bootstrap
  interval of the difference of means (seeds resampled within each explorer);
* :func:`paired_differences`: the same differences seed by seed, at every logged step: Surprise-HEL − each
  explorer over the seeds both ran, and each setting of an explorer against its others (runs of one world that
  differ in a setting are its variants, ``FourRooms-v0 [model.lr=0.5]``), with the bootstrap interval of the
  mean difference (pairs resampled) and the steps at which it is clear of 0; in ``model/kl_unseen`` too where the runs
  log it (one-hot models), so a KL gap reads as next states never shown or as the error on the ones shown. Pairs
  share a seed, so they share the world's draws until their paths part; a variant's runs are often the base's to the
  bit for thousands of steps, and a pair's difference is then exactly 0 (counted: ``equal``), which the two-sample
  interval cannot see;
* :func:`steps_to_limit`: for each explorer the first logged step at which its mean curve reaches
  95% of the ceiling accuracy (the true model's accuracy on the evaluation set,
  ``model/accuracy_ceiling``) and the step at which its mean KL falls to a level, each as a ratio to
  the oracle's. The ``oracle`` explorer feeds the same learner from a generative model that samples
  every pair in turn: no explorer that has to walk can feed it better, so a ratio says how many
  times the oracle's steps an explorer needs. The KL level is the oracle's mean KL at a quarter of
  the run, a level every good explorer reaches within the run;
* :func:`trip_windows`: where the steps went — the share of them taken by option executions (and by the ones
  the override sent), and the pairs tried for the first time per 1,000 steps inside executions and outside, from
  the runs' ``options/steps``, ``options/first_tries`` and ``explore/untried_pairs``.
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
    KL_UNSEEN,
    METRIC_LABELS,
    RESAMPLES,
    VISITED,
    CurveGroup,
    Run,
    base_domain,
    curve_groups,
    domain_label,
    domain_sort_key,
    domains_of,
    explorer_label,
    explorer_sort_key,
    explorers_of,
    mean_interval,
    nearest_step,
)
from hel_torch.experiments.analysis.stats import random_stream  # the bands' random streams, one per named cell

ORACLE = "oracle"
CEILING = "model/accuracy_ceiling"
GAIN_METRICS = (ACCURACY, VISITED, KL)
# Seed by seed also where the KL sits: on next states never shown (late in a run nearly all of it) or on the rest.
PAIRED_METRICS = (*GAIN_METRICS, KL_UNSEEN)
NATS = (KL, KL_UNSEEN)  # the metrics in nats, where lower is better (3 decimals in the tables)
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
                targets = sorted({int(common[nearest_step(common, f)]) for f in fractions})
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
            level = float(mean[nearest_step(oracle_kl.steps, KL_LEVEL_AT)])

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
            digits = 3 if metric in NATS else 1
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


@dataclass(frozen=True)
class PairedDifference:
    """``first`` − ``second`` (each a curve: (domain, explorer)) seed by seed, at every step both logged: the mean
    over the seeds both ran, its bootstrap interval (pairs resampled) and how many pairs are equal to the bit."""

    metric: str
    first: tuple[str, str]
    second: tuple[str, str]
    seeds: tuple[int, ...]
    steps: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    equal: np.ndarray  # [T] pairs whose two values are the same number

    def clear_steps(self, better: bool) -> np.ndarray:
        """The steps at which ``first`` is clearly better (``better``) or clearly worse than ``second``: the interval
        excludes 0 on that side (KL: lower is better)."""
        lower_is_better = self.metric in NATS
        ahead = self.high < 0 if lower_is_better == better else self.low > 0
        return self.steps[ahead]


def _values_at(group: CurveGroup, seeds: Sequence[int], steps: np.ndarray) -> np.ndarray:
    """``group``'s values of ``seeds`` (rows) at ``steps`` (columns), both of which it logged."""
    return group.values[np.ix_([group.seeds.index(s) for s in seeds], np.searchsorted(group.steps, steps))]


def _paired(
    metric: str, first: CurveGroup, second: CurveGroup, confidence: float, n_resamples: int, seed: int
) -> PairedDifference | None:
    seeds = sorted(set(first.seeds) & set(second.seeds))
    steps = np.intersect1d(first.steps, second.steps)
    if not seeds or not steps.size:
        return None
    a, b = _values_at(first, seeds, steps), _values_at(second, seeds, steps)
    rng = random_stream("paired", metric, first.domain, first.explorer, second.domain, second.explorer, seed=seed)
    low, high = mean_interval(a - b, confidence=confidence, n_resamples=n_resamples, rng=rng)
    return PairedDifference(
        metric, (first.domain, first.explorer), (second.domain, second.explorer), tuple(seeds), steps,
        (a - b).mean(0), low, high, (a == b).sum(0),
    )  # fmt: skip


def paired_differences(
    runs: Sequence[Run],
    metrics: Sequence[str] = PAIRED_METRICS,
    *,
    confidence: float = CONFIDENCE,
    n_resamples: int = RESAMPLES,
    seed: int = ANALYSIS_SEED,
) -> list[PairedDifference]:
    """Surprise-HEL − each other explorer of its domain, and each variant of an explorer's settings − each of its
    later ones on the same world (in the report's order), seed by seed over the seeds both ran (see the module
    docstring); seeds with a run on one side only are left out, and a comparison without a shared seed too."""
    out = []
    for metric in metrics:
        if metric == KL_UNSEEN and not any(KL_UNSEEN in run.scalars for run in runs):
            continue  # only one-hot models log it
        groups = curve_groups(runs, metric, skip_missing=True)
        keys = sorted(groups, key=lambda key: (domain_sort_key(key[0]), explorer_sort_key(key[1])))
        pairs = [((d, HEL), (d, e)) for d, e in keys if e != HEL and (d, HEL) in groups]
        for i, (domain, explorer) in enumerate(keys):
            pairs += [
                ((domain, explorer), (other, explorer))
                for other, same in keys[i + 1 :]
                if same == explorer and other != domain and base_domain(other) == base_domain(domain)
            ]
        for first, second in pairs:
            paired = _paired(metric, groups[first], groups[second], confidence, n_resamples, seed)
            if paired is not None:
                out.append(paired)
    return out


PAIRED_FIELDS = (
    "metric", "first_domain", "first_explorer", "second_domain", "second_explorer", "step", "n_pairs",
    "equal_pairs", "mean_difference", "low", "high",
)  # fmt: skip


def paired_rows(differences: Sequence[PairedDifference]) -> list[tuple]:
    """The paired differences as rows of :data:`PAIRED_FIELDS`, one per step."""
    return [
        (d.metric, *d.first, *d.second, int(step), len(d.seeds), int(equal), float(mean), float(low), float(high))
        for d in differences
        for step, equal, mean, low, high in zip(d.steps, d.equal, d.mean, d.low, d.high)
    ]


def _step_ranges(steps: np.ndarray, logged: np.ndarray) -> str:
    """Steps as runs of consecutive logged steps: ``1,000–2,000, 5,000``; ``—`` for none."""
    if not steps.size:
        return "—"
    index = np.searchsorted(logged, steps)
    breaks = np.flatnonzero(np.diff(index) > 1) + 1
    parts = []
    for run in np.split(steps, breaks):
        parts.append(f"{run[0]:,}" if len(run) == 1 else f"{run[0]:,}–{run[-1]:,}")
    return ", ".join(parts)


def _curve_label(key: tuple[str, str], other: tuple[str, str]) -> str:
    """An explorer's name, with its domain's settings where the two sides differ in them."""
    domain, explorer = key
    settings = domain[len(base_domain(domain)) :].strip()
    return explorer_label(explorer) + (f" {settings}" if domain != other[0] and settings else "")


def paired_markdown(
    differences: Sequence[PairedDifference],
    *,
    fractions: Sequence[float] = (0.25, 0.5, 1.0),
    confidence: float = CONFIDENCE,
) -> str:
    """One table per metric and world: a row per comparison, its mean difference at the logged steps nearest
    ``fractions`` of the run, and the steps where the first is clearly better, or clearly worse."""
    lines = [
        "# Seed by seed",
        "",
        f"First − second over the seeds both ran, the mean of the differences of each pair of runs (same seed) and its "
        f"{confidence:.0%} bootstrap interval (pairs resampled). Accuracy in percentage points; KL(Q‖P) in nats, "
        "lower is better. *Clearly better* / *worse*: the logged steps at which the interval excludes 0 on that "
        "side. *Equal*: pairs whose values are the same number at the last step (a variant's runs are often the "
        "base's to the bit until the setting first matters).",
    ]
    for metric in dict.fromkeys(d.metric for d in differences):  # in the order asked
        mine = [d for d in differences if d.metric == metric]
        for world in sorted({base_domain(d.first[0]) for d in mine}, key=domain_sort_key):
            group = [d for d in mine if base_domain(d.first[0]) == world]
            scale, digits = (100.0, 1) if metric == ACCURACY else (1.0, 3 if metric in NATS else 1)
            lines += ["", f"## {METRIC_LABELS[metric]}, {domain_label(world)}", ""]
            lines += [
                "| first − second | seeds | equal | at ¼ | at ½ | at the end | clearly better | clearly worse |",
                "|---|---|---|---|---|---|---|---|",
            ]
            for d in group:
                cells = []
                for fraction in fractions:
                    i = nearest_step(d.steps, fraction)
                    text = f"{scale * d.mean[i]:+.{digits}f}"
                    if not np.isnan(d.low[i]):
                        text += f" [{scale * d.low[i]:+.{digits}f}, {scale * d.high[i]:+.{digits}f}]"
                    cells.append(f"{text} ({d.steps[i]:,})")
                label = f"{_curve_label(d.first, d.second)} − {_curve_label(d.second, d.first)}"
                better = _step_ranges(d.clear_steps(better=True), d.steps)
                worse = _step_ranges(d.clear_steps(better=False), d.steps)
                row = [label, str(len(d.seeds)), str(int(d.equal[-1])), *cells, better, worse]
                lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


TRIP_STEPS, TRIP_FIRST = "options/steps", "options/first_tries"
OVERRIDE_STEPS = "options/override_steps"
UNTRIED = "explore/untried_pairs"


@dataclass(frozen=True)
class TripWindow:
    """Where the steps of one explorer's runs went between two logged steps, pooled over its runs: the share taken
    by option executions (and by those the override sent), and the pairs tried for the first time per 1,000 steps
    inside them and outside (``options/steps``, ``options/first_tries``, ``explore/untried_pairs``)."""

    domain: str
    explorer: str
    start: int
    end: int
    n_runs: int
    in_options: float
    by_override: float | None  # None: the explorer has no override
    first_in_options: float | None  # None: no step in an execution
    first_outside: float | None  # None: every step in one


def trip_windows(runs: Sequence[Run], fractions: Sequence[float] = (0.25, 0.5, 1.0)) -> list[TripWindow]:
    """:class:`TripWindow` of each explorer whose runs log their option executions' steps, from the first logged step
    to the logged step nearest each of ``fractions`` of the run, then between those (the seeds and steps every tag
    was logged at)."""
    tags = [tag for tag in (TRIP_STEPS, TRIP_FIRST, UNTRIED, OVERRIDE_STEPS) if any(tag in r.scalars for r in runs)]
    groups = {tag: curve_groups(runs, tag, skip_missing=True) for tag in tags}
    out = []
    for key in groups.get(TRIP_STEPS, {}):
        parts = {tag: groups[tag][key] for tag in tags if key in groups[tag]}
        if TRIP_FIRST not in parts or UNTRIED not in parts:
            continue
        seeds = sorted(set.intersection(*(set(group.seeds) for group in parts.values())))
        steps = parts[TRIP_STEPS].steps
        for group in parts.values():
            steps = np.intersect1d(steps, group.steps)
        if not seeds or steps.size < 2:
            continue
        values = {tag: _values_at(group, seeds, steps) for tag, group in parts.items()}
        ends = sorted({nearest_step(steps, f) for f in fractions} - {0})
        for start, end in zip([0, *ends[:-1]], ends):
            change = {tag: float((v[:, end] - v[:, start]).sum()) for tag, v in values.items()}
            span = float(steps[end] - steps[start]) * len(seeds)
            in_options, first = change[TRIP_STEPS], change[TRIP_FIRST]
            first_all = 0.0 - change[UNTRIED]  # each pair tried for the first time leaves the untried (0.0: no -0.0)
            out.append(
                TripWindow(
                    key[0], key[1], int(steps[start]), int(steps[end]), len(seeds), in_options / span,
                    change[OVERRIDE_STEPS] / span if OVERRIDE_STEPS in change else None,
                    1000.0 * first / in_options if in_options > 0 else None,
                    1000.0 * (first_all - first) / (span - in_options) if span > in_options else None,
                )
            )  # fmt: skip
    return sorted(out, key=lambda w: (domain_sort_key(w.domain), explorer_sort_key(w.explorer), w.start))


def trips_markdown(windows: Sequence[TripWindow]) -> str:
    """The trip windows, one table per domain."""
    lines = [
        "# Where the steps went",
        "",
        "The share of the steps taken by option executions (and by those the override sent, Alg. 2 line 4) between "
        "two logged steps, and the pairs tried for the first time per 1,000 steps inside executions and outside "
        "them, pooled over the runs. An option's route crosses pairs it knows; what a trip buys is where it ends.",
    ]

    def show(value: float | None, form: str) -> str:
        return "—" if value is None else format(value, form)

    for domain in sorted({w.domain for w in windows}, key=domain_sort_key):
        lines += ["", f"## {domain_label(domain)}", ""]
        lines += [
            "| explorer | runs | steps | in executions | the override's | first tries / 1k in executions | outside |",
            "|---|---|---|---|---|---|---|",
        ]
        for w in (w for w in windows if w.domain == domain):
            row = [
                explorer_label(w.explorer), str(w.n_runs), f"{w.start:,}–{w.end:,}", f"{w.in_options:.1%}",
                show(w.by_override, ".1%"), show(w.first_in_options, ".1f"), show(w.first_outside, ".1f"),
            ]  # fmt: skip
            lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"
