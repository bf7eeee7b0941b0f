"""Explorers at equal steps and against the oracle (hel_torch.experiments.comparison), on hand-made curves."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from hel_torch.experiments import comparison
from hel_torch.experiments.analysis import ACCURACY, KL, KL_UNSEEN, VISITED, Run, Series

STEPS = np.array([0, 1000, 2000, 3000, 4000])
CEILING = 0.6


def run(explorer: str, seed: int, accuracy, kl, visited) -> Run:
    scalars = {
        ACCURACY: Series(STEPS, np.array(accuracy, dtype=float)),
        KL: Series(STEPS, np.array(kl, dtype=float)),
        VISITED: Series(STEPS, np.array(visited, dtype=float)),
        comparison.CEILING: Series(STEPS, np.full(len(STEPS), CEILING)),
    }
    config = {"agent": explorer, "seed": seed, "env": {"id": "hel_torch/FourRooms-v0"}, "options": {"every": 1000}}
    return Run(Path(f"/runs/{explorer}/{seed}"), explorer, "FourRooms-v0", seed, True, config, scalars, ())


@pytest.fixture
def runs():
    return [
        # Surprise-HEL: accuracy reaches 0.95 · 0.6 = 0.57 at 3000 (mean of the seeds), KL 1.0 at 3000
        run("surprise_hel", 0, [0, 0.2, 0.5, 0.56, 0.6], [5, 3, 2, 1.1, 0.8], [10, 50, 80, 90, 100]),
        run("surprise_hel", 1, [0, 0.2, 0.5, 0.58, 0.6], [5, 3, 2, 0.9, 0.8], [10, 50, 80, 90, 100]),
        # count: behind, reaches neither limit
        run("count", 0, [0, 0.1, 0.3, 0.4, 0.5], [5, 4, 3, 2, 1.5], [10, 30, 50, 70, 90]),
        run("count", 1, [0, 0.1, 0.3, 0.4, 0.5], [5, 4, 3, 2, 1.5], [10, 30, 50, 70, 90]),
        # the oracle: accuracy 0.57 at 1000, KL 1.0 at 1000 = its value at a quarter of the run
        run("oracle", 0, [0, 0.57, 0.6, 0.6, 0.6], [5, 1.0, 0.5, 0.3, 0.2], [10, 100, 100, 100, 100]),
        run("oracle", 1, [0, 0.57, 0.6, 0.6, 0.6], [5, 1.0, 0.5, 0.3, 0.2], [10, 100, 100, 100, 100]),
    ]


def test_steps_to_the_limit_as_multiples_of_the_oracles(runs):
    rows = {row.explorer: row for row in comparison.steps_to_limit(runs)}
    assert rows["oracle"].accuracy_step == 1000 and rows["oracle"].accuracy_ratio == 1.0
    assert rows["oracle"].kl_level == pytest.approx(1.0)  # the oracle's mean KL at 1/4 of 4000 steps
    assert rows["surprise_hel"].accuracy_step == 3000 and rows["surprise_hel"].accuracy_ratio == 3.0
    assert rows["surprise_hel"].kl_step == 3000 and rows["surprise_hel"].kl_ratio == 3.0  # mean 1.0 <= 1.0
    assert rows["count"].accuracy_step is None and rows["count"].kl_step is None
    text = comparison.limits_markdown(list(rows.values()), runs)
    assert "| Surprise-HEL | 2 | 3,000 (3.00×) | 3,000 (3.00×) |" in text
    assert "| count | 2 | not within 4,000 steps | not within 4,000 steps |" in text


def test_gains_at_equal_steps_with_intervals(runs):
    gains = comparison.equal_step_gains(runs, n_resamples=999)
    by = {(g.metric, g.baseline, g.step): g for g in gains}
    assert {g.step for g in gains} == {1000, 2000, 4000}  # nearest logged steps to 1/4, 1/2 and all of 4000
    g = by[KL, "count", 4000]
    assert g.difference == pytest.approx(0.8 - 1.5) and g.n_hel == g.n_other == 2
    assert g.low <= g.difference <= g.high
    assert by[ACCURACY, "count", 2000].difference == pytest.approx(0.2)
    assert by[VISITED, "oracle", 1000].difference == pytest.approx(-50)
    text = comparison.gains_markdown(gains)
    assert "## KL(Q‖P), FourRooms-v0" in text and "| count | " in text


def test_no_limit_rows_for_runs_without_the_ceiling(runs):
    for r in runs:
        del r.scalars[comparison.CEILING]
    assert comparison.steps_to_limit(runs) == []


def test_paired_differences_seed_by_seed(runs):
    """Surprise-HEL − each explorer over the seeds both ran, by hand: the mean of the pairs' differences, pairs equal
    to the bit counted, the steps where the interval is clear of 0 on each side (KL: lower is better)."""
    hel = [r for r in runs if r.explorer == "surprise_hel"]
    for r, kl_at_3000 in zip(hel, (2.5, 1.5)):  # one pair 0.5 above count's 2.0 at step 3000, one 0.5 below
        r.scalars[KL].values[3] = kl_at_3000
    runs = runs + [run("count", 7, [0, 0.9, 0.9, 0.9, 0.9], [5, 0, 0, 0, 0], [10, 99, 99, 99, 99])]  # no pair: left out
    paired = {(d.metric, d.second[1]): d for d in comparison.paired_differences(runs, n_resamples=999)}
    assert {second for _, second in paired} == {"count", "oracle"}
    kl = paired[KL, "count"]
    assert kl.seeds == (0, 1) and kl.first == ("FourRooms-v0", "surprise_hel")
    np.testing.assert_allclose(kl.mean, [0, -1, -1, 0, -0.7])  # (3 − 4) in both pairs at step 1000, ...
    np.testing.assert_array_equal(kl.equal, [2, 0, 0, 0, 0])  # every run starts at KL 5
    assert kl.clear_steps(better=True).tolist() == [1000, 2000, 4000]  # at 3000 the pairs differ by +0.5 and −0.5
    assert kl.clear_steps(better=False).size == 0
    accuracy = paired[ACCURACY, "oracle"]
    assert accuracy.clear_steps(better=False).tolist() == [1000, 2000, 3000]  # 0.2 − 0.57, ..., 0.56 − 0.6, 0.58 − 0.6
    assert accuracy.clear_steps(better=True).size == 0 and accuracy.equal[-1] == 2  # both at 0.6 at the end
    text = comparison.paired_markdown(list(paired.values()))
    assert "| Surprise-HEL − count | 2 | 0 | -1.000 [-1.000, -1.000] (1,000) |" in text
    assert "| 1,000–2,000, 4,000 | — |" in text
    assert KL_UNSEEN not in {metric for metric, _ in paired}  # these runs do not log it: no comparison


def test_paired_differences_split_the_kl_where_runs_log_its_unseen_part(runs):
    """model/kl_unseen (one-hot models) is paired too, by default, beside KL itself: where the KL sits."""
    for r in runs:
        r.scalars[KL_UNSEEN] = Series(STEPS, 0.9 * r.scalars[KL].values)
    paired = {(d.metric, d.second[1]): d for d in comparison.paired_differences(runs, n_resamples=999)}
    unseen = paired[KL_UNSEEN, "count"]
    np.testing.assert_allclose(unseen.mean, 0.9 * paired[KL, "count"].mean)
    assert unseen.clear_steps(better=True).tolist() == [1000, 2000, 3000, 4000]  # lower is better, as for KL
    assert "## KL(Q‖P) on next states never shown, FourRooms-v0" in comparison.paired_markdown([unseen])


def test_paired_differences_of_an_explorers_settings(runs):
    """Runs of one world that differ in a setting are variants: each variant of an explorer is paired with its
    others (and Surprise-HEL of each variant with the other explorers of that variant only)."""
    variants = []
    for r in runs:
        if r.explorer == "surprise_hel":
            slow = run("surprise_hel", r.seed, r.scalars[ACCURACY].values - 0.1, r.scalars[KL].values,
                       r.scalars[VISITED].values)  # fmt: skip
            variants += [
                dataclasses.replace(r, domain="FourRooms-v0 [model.lr=0.5]"),
                dataclasses.replace(slow, domain="FourRooms-v0 [model.lr=0.1]"),
            ]
    paired = comparison.paired_differences(variants, [ACCURACY], n_resamples=999)
    assert len(paired) == 1
    (d,) = paired
    assert {d.first[0], d.second[0]} == {"FourRooms-v0 [model.lr=0.5]", "FourRooms-v0 [model.lr=0.1]"}
    sign = 1 if d.first[0].endswith("0.5]") else -1
    np.testing.assert_allclose(d.mean, sign * 0.1)
    assert d.equal.tolist() == [0] * 5 and d.clear_steps(better=sign > 0).size == 5
    text = comparison.paired_markdown(paired)
    assert "Surprise-HEL [model.lr=0.1]" in text and "## model accuracy, FourRooms-v0" in text


def trip_run(explorer: str, seed: int, steps, first, untried, override=None) -> Run:
    scalars = {
        comparison.TRIP_STEPS: Series(STEPS, np.array(steps, dtype=float)),
        comparison.TRIP_FIRST: Series(STEPS, np.array(first, dtype=float)),
        comparison.UNTRIED: Series(STEPS, np.array(untried, dtype=float)),
    }
    if override is not None:
        scalars[comparison.OVERRIDE_STEPS] = Series(STEPS, np.array(override, dtype=float))
    config = {"agent": explorer, "seed": seed, "env": {"id": "hel_torch/FourRooms-v0"}}
    return Run(Path(f"/runs/{explorer}/{seed}"), explorer, "FourRooms-v0", seed, True, config, scalars, ())


def test_where_the_steps_went_pooled_over_runs_by_hand():
    """Windows from the first logged step to the ones nearest ¼, ½ and all of the run (1,000, 2,000, 4,000), then
    between them: the shares and rates pooled over the runs, each computed here by hand; an explorer without
    the override has no override share, one without executions no rate inside them, one without the tags no row."""
    runs = [
        trip_run("surprise_hel", 0, [0, 100, 300, 400, 600], [0, 10, 10, 20, 20], [400, 200, 100, 60, 20],
                 override=[0, 50, 250, 300, 500]),
        trip_run("surprise_hel", 1, [0, 0, 100, 100, 300], [0, 0, 0, 0, 10], [400, 300, 200, 150, 100],
                 override=[0, 0, 100, 100, 200]),
        trip_run("count", 0, [0] * 5, [0] * 5, [400, 300, 200, 100, 0]),
        run("random", 0, [0] * 5, [5] * 5, [10] * 5),  # logs no trips
    ]  # fmt: skip
    windows = comparison.trip_windows(runs)
    hel = [w for w in windows if w.explorer == "surprise_hel"]
    assert [(w.start, w.end, w.n_runs) for w in hel] == [(0, 1000, 2), (1000, 2000, 2), (2000, 4000, 2)]
    assert [w.in_options for w in hel] == pytest.approx([100 / 2000, 300 / 2000, 500 / 4000])
    assert [w.by_override for w in hel] == pytest.approx([50 / 2000, 300 / 2000, 350 / 4000])
    assert [w.first_in_options for w in hel] == pytest.approx([1000 * 10 / 100, 0.0, 1000 * 20 / 500])
    assert [w.first_outside for w in hel] == pytest.approx([1000 * 290 / 1900, 1000 * 200 / 1700, 1000 * 160 / 3500])
    count = [w for w in windows if w.explorer == "count"]
    assert [(w.in_options, w.by_override, w.first_in_options) for w in count] == [(0.0, None, None)] * 3
    assert [w.first_outside for w in count] == pytest.approx([100.0, 100.0, 100.0])
    assert {w.explorer for w in windows} == {"surprise_hel", "count"}
    text = comparison.trips_markdown(windows)
    assert "| Surprise-HEL | 2 | 0–1,000 | 5.0% | 2.5% | 100.0 | 152.6 |" in text
    assert "| count | 1 | 2,000–4,000 | 0.0% | — | — | 100.0 |" in text
    done = [trip_run("count", 0, [0, 5, 5, 5, 5], [0] * 5, [0] * 5)]  # nothing left to try: no "-0.0"
    assert "| 0.0 | 0.0 |" in comparison.trips_markdown(comparison.trip_windows(done))
    assert comparison.trip_windows(runs[3:]) == []  # runs from before the counts: no table, no error
