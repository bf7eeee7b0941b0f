"""``hel-report``: the runs of a sweep turned into the paper's Figure 4 and Table 1 (§5.3.1).

    hel-report runs/sweep --out reports/sweep
    hel-report runs/sweep --out reports/sweep --include-unfinished --resamples 2000

Finds every run below RUNS_DIR (directories with ``config.yaml`` and TensorBoard events, nested at any
depth), groups them by explorer and domain (runs of a domain with other settings, or on another version of its
map, are another domain: ``FourRooms-v0 [env.slip=0.1]``, never averaged together), and writes into ``--out``:

* ``figure4.png`` — Figure 4: model loss, model accuracy and visited states (rows) per domain (columns),
  each explorer's mean over runs with its 95% bootstrap band; panels (a)–(f) as in the paper;
* ``figure4_<metric>.png`` — one row of it each (``model_loss``, ``model_accuracy``, ``visited_states``);
* ``extra_metrics.png`` — the exact KL(Q‖P) and, for explorers with options, the options discovered;
* ``curves.csv`` — every plotted point: metric, domain, explorer, step, runs, mean, band;
* ``curves_at_steps.md`` — model accuracy and visited states of each explorer at 1/8, 1/4, 1/2 and all of the run;
* ``table1.md`` and ``table1.csv`` — Table 1: Surprise-HEL against each baseline (see
  :mod:`hel_torch.experiments.analysis`), a † where a maximum falls before the first option update;
* ``gains_at_equal_steps.md`` — Surprise-HEL − each explorer at 1/4, 1/2 and all of the run, in accuracy,
  visited states and KL(Q‖P), with intervals; ``against_the_limit.md`` — the steps each explorer needs to reach
  95% of the ceiling accuracy and a KL level, as multiples of the oracle's
  (see :mod:`hel_torch.experiments.comparison`);
* ``paired_differences.md`` and ``.csv`` — the same differences seed by seed at every logged step: Surprise-HEL −
  each explorer, and each setting of an explorer against its others (the runs of a world that differ in a setting),
  over the seeds both ran, with intervals and the steps at which the difference is clear of 0 (for one-hot runs
  also in ``model/kl_unseen``, the part of KL on next states a pair never showed: where a KL gap sits);
* ``where_the_steps_went.md`` — for explorers with options (runs that log ``options/steps``): the share of the steps
  their executions took, the override's part, and the pairs first tried per 1,000 steps inside them and outside.

Only finished runs count unless ``--include-unfinished``. A missing, empty or run-less RUNS_DIR is one line on
stderr and exit code 2, and so is an ``--out`` that already holds report files, unless ``--force`` (a report is
often committed, e.g. under ``docs/results/``, and a new one must not replace it by accident). For each ``hel-plan``
output directory found below RUNS_DIR, Figure 5 (a) and (b) are drawn again as ``figure5a_<name>.png`` and
``figure5b_<name>.png``.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from collections import Counter
from pathlib import Path

from hel_torch.experiments import analysis, comparison
from hel_torch.experiments.runfiles import read_platform

FIGURE4 = "figure4.png"
EXTRA = "extra_metrics.png"
CURVES = "curves.csv"
AT_STEPS = "curves_at_steps.md"
TABLE1_MD = "table1.md"
GAINS = "gains_at_equal_steps.md"
LIMITS = "against_the_limit.md"
PAIRED_MD = "paired_differences.md"
PAIRED_CSV = "paired_differences.csv"
TRIPS = "where_the_steps_went.md"
TABLE1_CSV = "table1.csv"


def _note(message: object) -> None:
    print(f"hel-report: note: {message}", file=sys.stderr)


def platforms_note(run_dirs: list[Path]) -> str | None:
    """A note when the runs of a report started on more than one platform (``platform.json``): the same seed gives
    the same bits on one platform only, so such runs are not reruns of each other (None otherwise)."""
    seen = Counter(
        "not recorded"
        if (p := read_platform(d)) is None
        else f"{p.get('cpu_capability')} kernels, torch {p.get('torch')}"
        for d in run_dirs
    )
    if len(seen) < 2:
        return None
    kinds = ", ".join(f"{kind} ×{count}" for kind, count in seen.most_common())
    return f"the runs started on {len(seen)} platforms ({kinds}): a seed gives the same bits on one platform only"


def _row_file(metric: str) -> str:
    return f"figure4_{analysis.METRIC_LABELS[metric].replace(' ', '_')}.png"


def write_report(
    runs: list[analysis.Run],
    out: Path,
    *,
    confidence: float = analysis.CONFIDENCE,
    n_resamples: int = analysis.RESAMPLES,
    seed: int = analysis.ANALYSIS_SEED,
    dpi: int = 120,
) -> list[Path]:
    """Write the figures, curves and Table 1 of ``runs`` into ``out``; returns the files written.

    If Table 1 cannot be made (no surprise_hel runs, or no baseline beside them), says so on stderr and removes a
    Table 1 left in ``out`` by an earlier report, so that no stale table stands next to new figures.
    """
    out.mkdir(parents=True, exist_ok=True)
    bootstrap = {"confidence": confidence, "n_resamples": n_resamples, "seed": seed}
    written = []

    bands = analysis.compute_bands(runs, analysis.FIGURE4_METRICS, **bootstrap)
    analysis.plot_bands(bands, analysis.FIGURE4_METRICS).savefig(out / FIGURE4, dpi=dpi)
    written.append(out / FIGURE4)
    for metric in analysis.FIGURE4_METRICS:
        analysis.plot_bands(bands, [metric], panel_letters=False).savefig(out / _row_file(metric), dpi=dpi)
        written.append(out / _row_file(metric))

    extra_metrics = [m for m in analysis.EXTRA_METRICS if any(m in run.scalars for run in runs)]
    extra = analysis.compute_bands(runs, extra_metrics, skip_missing=True, **bootstrap) if extra_metrics else {}
    if extra:
        analysis.plot_bands(extra, extra_metrics, panel_letters=False).savefig(out / EXTRA, dpi=dpi)
        written.append(out / EXTRA)

    analysis.write_csv(out / CURVES, analysis.BAND_FIELDS, analysis.band_rows({**bands, **extra}))
    (out / AT_STEPS).write_text(analysis.curves_at_steps_markdown(bands, confidence=confidence))
    written += [out / CURVES, out / AT_STEPS]

    gains = comparison.equal_step_gains(runs, **bootstrap)
    if gains:
        (out / GAINS).write_text(comparison.gains_markdown(gains, confidence=confidence))
        written.append(out / GAINS)
    paired = comparison.paired_differences(runs, **bootstrap)
    if paired:
        (out / PAIRED_MD).write_text(comparison.paired_markdown(paired, confidence=confidence))
        analysis.write_csv(out / PAIRED_CSV, comparison.PAIRED_FIELDS, comparison.paired_rows(paired))
        written += [out / PAIRED_MD, out / PAIRED_CSV]
    else:  # no pair of curves shares a seed: no stale comparison beside the new figures
        for name in (PAIRED_MD, PAIRED_CSV):
            (out / name).unlink(missing_ok=True)
    trips = comparison.trip_windows(runs)
    if trips:
        (out / TRIPS).write_text(comparison.trips_markdown(trips))
        written.append(out / TRIPS)
    else:  # runs from before the counts, or without options: no stale table
        (out / TRIPS).unlink(missing_ok=True)
    limits = comparison.steps_to_limit(runs)
    if limits:
        (out / LIMITS).write_text(comparison.limits_markdown(limits, runs))
        written.append(out / LIMITS)

    try:
        cells = analysis.table1(runs, **bootstrap)
    except analysis.AnalysisError as err:
        _note(f"no Table 1: {err}")
        for name in (TABLE1_MD, TABLE1_CSV):
            (out / name).unlink(missing_ok=True)
    else:
        (out / TABLE1_MD).write_text(analysis.table1_markdown(cells, confidence=confidence))
        analysis.write_table1_csv(cells, out / TABLE1_CSV)
        written += [out / TABLE1_MD, out / TABLE1_CSV]
    return written


def existing_report_files(out: Path, plan_outputs: list[Path]) -> list[Path]:
    """The files in ``out`` that a report (with Figure 5 of ``plan_outputs``) would overwrite."""
    names = [FIGURE4, *map(_row_file, analysis.FIGURE4_METRICS), EXTRA, CURVES, AT_STEPS, TABLE1_MD, TABLE1_CSV]
    names += [GAINS, LIMITS, PAIRED_MD, PAIRED_CSV, TRIPS]
    existing = [out / name for name in names if (out / name).exists()]
    for plan_dir in plan_outputs:
        existing += sorted(out.glob(f"figure5*_{plan_dir.name}.png"))
    return existing


def write_figure5(plan_outputs: list[Path], out: Path, *, dpi: int = 120) -> list[Path]:
    """Figure 5 (a) and (b) of each ``hel-plan`` output found, as ``figure5<a|b>_<output name>.png``."""
    if not plan_outputs:
        return []
    import matplotlib.pyplot as plt

    from hel_torch.experiments.plan import (  # torch is imported only when planning outputs exist
        draw_figures,
        read_results,
    )

    written = []
    for plan_dir in plan_outputs:
        rows, optimal, title = read_results(plan_dir)
        for key, figure in draw_figures(rows, optimal, title).items():
            path = out / f"figure5{key}_{plan_dir.name}.png"
            figure.savefig(path, dpi=dpi)
            plt.close(figure)
            written.append(path)
    return written


def _load(runs_dir: Path, include_unfinished: bool) -> list[analysis.Run]:
    """load_runs, with the analysis' warnings (unfinished runs, directories that are not runs) as notes on stderr."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", analysis.AnalysisWarning)
        runs = analysis.load_runs(runs_dir, include_unfinished=include_unfinished)
    for warning in caught:
        if issubclass(warning.category, analysis.AnalysisWarning):
            _note(warning.message)
        else:
            warnings.showwarning(warning.message, warning.category, warning.filename, warning.lineno)
    return runs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="hel-report", description="Figure 4 and Table 1 of the paper from the runs below a directory."
    )
    parser.add_argument("runs_dir", type=Path, metavar="RUNS_DIR", help="directory holding the runs (at any depth)")
    parser.add_argument("--out", type=Path, metavar="DIR", help="where to write the report (default RUNS_DIR/report)")
    parser.add_argument("--include-unfinished", action="store_true", help="also analyse runs without final metrics")
    parser.add_argument("--resamples", type=int, default=analysis.RESAMPLES, help="bootstrap resamples (9999)")
    parser.add_argument("--confidence", type=float, default=analysis.CONFIDENCE, help="confidence level (0.95)")
    parser.add_argument("--seed", type=int, default=analysis.ANALYSIS_SEED, help="seed of the bootstrap (0)")
    parser.add_argument("--dpi", type=int, default=120, help="resolution of the PNG files")
    parser.add_argument("--force", action="store_true", help="overwrite the report files already in --out")
    args = parser.parse_args(argv)
    if args.resamples < 1:
        parser.error("--resamples must be >= 1")
    if not 0 < args.confidence < 1:
        parser.error("--confidence must be between 0 and 1")
    out = args.out if args.out is not None else args.runs_dir / "report"
    try:
        plan_outputs = analysis.find_plan_outputs(args.runs_dir)
        existing = existing_report_files(out, plan_outputs)  # before the runs are read: that can take minutes
        if existing and not args.force:
            names = ", ".join(path.name for path in existing[:3]) + (", ..." if len(existing) > 3 else "")
            raise analysis.AnalysisError(
                f"{out} already holds a report ({names}); pass --force to overwrite it, or choose another --out"
            )
        runs = _load(args.runs_dir, args.include_unfinished)
        for path in analysis.find_planning_results(args.runs_dir, exclude=[out, *plan_outputs]):
            _note(f"skipping {path}: a planning table that is not a hel-plan output directory")
        groups = ", ".join(
            f"{analysis.explorer_label(explorer)} on {analysis.domain_label(domain)} ×{count}"
            for (domain, explorer), count in analysis.group_sizes(runs).items()
        )
        print(f"hel-report: {len(runs)} runs: {groups}", file=sys.stderr)
        if (note := platforms_note([run.path for run in runs])) is not None:
            _note(note)
        written = write_report(
            runs, out, confidence=args.confidence, n_resamples=args.resamples, seed=args.seed, dpi=args.dpi
        )
        written += write_figure5(plan_outputs, out, dpi=args.dpi)
    except analysis.AnalysisError as err:
        print(f"hel-report: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"hel-report: cannot write the report: {err}", file=sys.stderr)
        return 2
    print(f"hel-report: wrote {', '.join(str(path) for path in written)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
