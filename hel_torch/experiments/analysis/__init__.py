"""Analysis of exploration runs: the curves of the paper's Figure 4 and the numbers of its Table 1 (§5.2–5.3.1).

``hel-report`` (:mod:`hel_torch.experiments.report`) and ``notebooks/analysis.ipynb`` both call this module::

    runs = load_runs("runs/sweep")                      # every finished run below the directory
    bands = compute_bands(runs)                         # mean and 95% bootstrap band per step
    figure = plot_bands(bands)                          # Figure 4: loss, accuracy, visited states × domains
    rows = table1(runs)                                 # Table 1: Surprise-HEL against each baseline
    print(table1_markdown(rows))

The package is split by concern; every name below is importable from it directly:

* :mod:`~hel_torch.experiments.analysis.runs`: finding and loading runs, their identity and groups, labels,
  the tidy table of every point, and the outputs of ``hel-plan``;
* :mod:`~hel_torch.experiments.analysis.stats`: curves aligned over seeds, means and bootstrap bands;
* :mod:`~hel_torch.experiments.analysis.table1`: Table 1 and the curves at chosen steps;
* :mod:`~hel_torch.experiments.analysis.figures`: Figure 4 and the map pictures of a run.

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

from hel_torch.experiments.analysis.figures import (
    figure4,
    plot_bands,
    plot_run_images,
    run_images,
)
from hel_torch.experiments.analysis.runs import (
    ACCURACY,
    EVENTS_GLOB,
    EXPLORER_COLORS,
    EXPLORER_LABELS,
    EXPLORER_ORDER,
    EXTRA_METRICS,
    FIGURE4_METRICS,
    HEL,
    KL,
    KL_UNSEEN,
    LOSS,
    MAP_TAGS,
    METRIC_LABELS,
    NOT_BASELINES,
    OPTION_POLICY_TAG,
    OPTIONS,
    SKILL_SETTINGS,
    TIDY_FIELDS,
    VISITED,
    AnalysisError,
    AnalysisWarning,
    NotARunWarning,
    Run,
    Series,
    UnfinishedRunsWarning,
    base_domain,
    describe_runs,
    domain_label,
    domain_of,
    domain_sort_key,
    domains_of,
    explorer_label,
    explorer_sort_key,
    explorers_of,
    find_plan_outputs,
    find_planning_results,
    find_run_dirs,
    group_sizes,
    load_run,
    load_runs,
    read_config,
    read_scalars,
    select_run,
    tidy_table,
    user_path,
    write_csv,
)
from hel_torch.experiments.analysis.stats import (
    ANALYSIS_SEED,
    BAND_FIELDS,
    CONFIDENCE,
    RESAMPLES,
    Band,
    CurveGroup,
    band_rows,
    compute_bands,
    curve_groups,
    mean_band,
    mean_interval,
    nearest_step,
)
from hel_torch.experiments.analysis.table1 import (
    TABLE1_FIELDS,
    TABLE1_METRICS,
    TABLE1_SECTIONS,
    Table1Cell,
    curves_at_steps_markdown,
    first_option_update,
    max_difference,
    max_increase,
    table1,
    table1_markdown,
    table1_rows,
    write_table1_csv,
)

__all__ = [
    "EVENTS_GLOB",
    "HEL",
    "LOSS",
    "ACCURACY",
    "KL",
    "KL_UNSEEN",
    "VISITED",
    "OPTIONS",
    "FIGURE4_METRICS",
    "EXTRA_METRICS",
    "METRIC_LABELS",
    "EXPLORER_LABELS",
    "EXPLORER_ORDER",
    "EXPLORER_COLORS",
    "NOT_BASELINES",
    "MAP_TAGS",
    "OPTION_POLICY_TAG",
    "SKILL_SETTINGS",
    "AnalysisError",
    "AnalysisWarning",
    "UnfinishedRunsWarning",
    "NotARunWarning",
    "Series",
    "Run",
    "user_path",
    "find_run_dirs",
    "read_config",
    "read_scalars",
    "domain_of",
    "load_run",
    "load_runs",
    "group_sizes",
    "explorer_sort_key",
    "domain_sort_key",
    "explorer_label",
    "base_domain",
    "domain_label",
    "explorers_of",
    "domains_of",
    "describe_runs",
    "select_run",
    "TIDY_FIELDS",
    "tidy_table",
    "write_csv",
    "find_plan_outputs",
    "find_planning_results",
    "CONFIDENCE",
    "RESAMPLES",
    "ANALYSIS_SEED",
    "CurveGroup",
    "Band",
    "curve_groups",
    "mean_band",
    "mean_interval",
    "nearest_step",
    "compute_bands",
    "BAND_FIELDS",
    "band_rows",
    "TABLE1_METRICS",
    "TABLE1_SECTIONS",
    "Table1Cell",
    "max_difference",
    "max_increase",
    "table1",
    "first_option_update",
    "TABLE1_FIELDS",
    "table1_rows",
    "write_table1_csv",
    "table1_markdown",
    "curves_at_steps_markdown",
    "plot_bands",
    "figure4",
    "run_images",
    "plot_run_images",
]
