"""Figure 4 (the bands of each metric by domain) and the map pictures a run logged."""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from hel_torch.experiments.analysis.runs import (
    EXPLORER_COLORS,
    EXTRA_METRICS,
    FIGURE4_METRICS,
    MAP_TAGS,
    METRIC_LABELS,
    NOT_BASELINES,
    OPTION_POLICY_TAG,
    AnalysisError,
    Run,
    domain_label,
    domain_sort_key,
    explorer_label,
    explorer_sort_key,
)
from hel_torch.experiments.analysis.stats import (
    Band,
    compute_bands,
)

# Keep every image (0 = no limit) and one of everything else: map pictures need no scalars.
_IMAGES_IN_FULL = {"scalars": 1, "images": 0, "tensors": 1, "histograms": 1, "compressedHistograms": 1, "audio": 1}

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
