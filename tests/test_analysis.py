"""Analysis of runs: every logged point read, Table 1 against a hand computation, hel-report, the notebook, errors."""

import contextlib
import csv
import io
import shutil
from collections import defaultdict
from pathlib import Path

import nbclient
import nbformat
import numpy as np
import pytest
import yaml
from PIL import Image
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
from tensorboard.util import tensor_util
from torch.utils.tensorboard import SummaryWriter

from hel_torch.config import OptionsConfig
from hel_torch.configtools import load_config
from hel_torch.experiments import analysis
from hel_torch.experiments import plan as plan_module
from hel_torch.experiments.report import main as hel_report
from hel_torch.experiments.report import platforms_note
from hel_torch.experiments.sweep import SweepConfig, run_sweep

ROOT = Path(__file__).resolve().parents[1]
SMOKE_SWEEP = ROOT / "configs" / "smoke_sweep.yaml"
NOTEBOOK = ROOT / "notebooks" / "analysis.ipynb"
DOMAINS = {"FourRooms-v0": "hel_torch/FourRooms-v0", "HouseholdExplore-10x10-v0": "hel_torch/HouseholdExplore-10x10-v0"}
EXPLORERS = ("surprise_hel", "random")
SEEDS = (0, 1)
STEPS = [0, 100, 200, 300]
PLAN = Path("plans") / "household_10x10__plan__0__1"
PLAN_RESULTS = ROOT / "docs" / "results" / "plan_10x10"  # a real hel-plan output: results.csv, summary.json, ...


@pytest.fixture(scope="module")
def sweep(tmp_path_factory) -> Path:
    """A smoke sweep made by hel-sweep: 2 domains × 2 explorers × 2 seeds of 300 real steps, nested as
    root/<domain>/<explorer>/seed_<k>, and a planning output beside them."""
    root = tmp_path_factory.mktemp("sweep")
    overrides = [
        f"sweep.domains=[{', '.join(DOMAINS.values())}]",
        f"sweep.explorers=[{', '.join(EXPLORERS)}]",
        f"sweep.seeds={len(SEEDS)}",
        f"sweep.out_dir={root}",
        "train.run.total_steps=300",
        "train.run.checkpoint_every=300",
        "train.eval.every=100",
        "train.options.every=100",
    ]
    assert run_sweep(load_config(SweepConfig, SMOKE_SWEEP, overrides), progress=False) == {}
    # A planning output among the runs, as hel-plan writes one (config.yaml, events, a results CSV); only the CSV's
    # planner column is relied on.
    shutil.copytree(PLAN_RESULTS, root / PLAN)
    with SummaryWriter(str(root / PLAN)) as writer:  # hel-plan logs its table to TensorBoard as well
        writer.add_scalar("plan/flat/return", -40.0, 8)
    return root


def load_sweep(sweep: Path) -> list[analysis.Run]:
    with pytest.warns(analysis.NotARunWarning, match="left out 1 directory whose config.yaml is not a hel-train"):
        return analysis.load_runs(sweep)


def raw_scalars(run_dir: Path) -> dict[str, dict[int, float]]:
    """Every scalar point of a run's event files, read event by event (not through EventAccumulator)."""
    points: dict[str, dict[int, float]] = defaultdict(dict)
    for events_file in sorted(run_dir.glob("events.out.tfevents.*")):
        for event in EventFileLoader(str(events_file)).Load():
            for value in event.summary.value:
                # The loader hands scalars over as 0-d tensors of the scalars plugin (older files: simple_value).
                if value.HasField("simple_value"):
                    points[value.tag][event.step] = value.simple_value
                elif value.metadata.plugin_data.plugin_name == "scalars":
                    points[value.tag][event.step] = float(tensor_util.make_ndarray(value.tensor))
    return points


def hand_curves(root: Path, metric: str) -> dict[tuple[str, str], np.ndarray]:
    """[seeds, steps] arrays of ``metric`` per (domain, explorer), from the raw events and each run's config."""
    curves = defaultdict(list)
    for config_file in sorted(root.rglob("config.yaml")):
        config = yaml.safe_load(config_file.read_text())
        if "agent" not in config:  # the planning output
            continue
        points = raw_scalars(config_file.parent)[metric]
        assert sorted(points) == STEPS
        curves[config["env"]["id"].split("/")[-1], config["agent"]].append([points[s] for s in STEPS])
    return {key: np.array(rows) for key, rows in curves.items()}


def test_runs_are_found_nested_and_every_logged_step_is_read(sweep):
    runs = load_sweep(sweep)
    assert [(r.domain, r.explorer, r.seed) for r in runs] == [
        (d, e, s) for d in DOMAINS for e in EXPLORERS for s in SEEDS
    ]
    assert all(run.finished for run in runs)
    for run in runs:
        raw = raw_scalars(run.path)
        assert set(run.scalars) == set(raw)
        for tag, series in run.scalars.items():
            assert series.steps.tolist() == sorted(raw[tag])
            assert series.values.tolist() == pytest.approx([raw[tag][s] for s in sorted(raw[tag])])
        assert run.scalars[analysis.ACCURACY].steps.tolist() == STEPS
    table = analysis.tidy_table(runs, analysis.FIGURE4_METRICS)
    assert len(table) == len(runs) * 3 * len(STEPS)
    one_run = (table["domain"] == "FourRooms-v0") & (table["explorer"] == "random") & (table["seed"] == 1)
    rows = table[one_run & (table["metric"] == analysis.VISITED)]
    assert rows["step"].tolist() == STEPS and rows["value"][0] == 1.0


def test_size_guidance_is_lifted(tmp_path):
    """More points than EventAccumulator keeps by default (a 10,000-point reservoir): all are read."""
    n_points = 10_500
    run_dir = tmp_path / "long_run"
    with SummaryWriter(str(run_dir)) as writer:
        for step in range(n_points):
            writer.add_scalar(analysis.LOSS, 1.0 / (step + 1), step)
    (run_dir / "config.yaml").write_text(yaml.safe_dump({"agent": "random", "seed": 0, "env": {"id": "x/Long-v0"}}))
    (run_dir / "final_metrics.json").write_text("{}")
    sampled = EventAccumulator(str(run_dir))
    sampled.Reload()
    assert len(sampled.Scalars(analysis.LOSS)) < n_points  # the default would have dropped points
    (run,) = analysis.load_runs(tmp_path)
    assert run.scalars[analysis.LOSS].steps.tolist() == list(range(n_points))
    assert run.scalars[analysis.LOSS].values[-1] == pytest.approx(1.0 / n_points)
    with pytest.raises(analysis.AnalysisError, match="no map pictures"):
        analysis.run_images(run)


@pytest.fixture(scope="module")
def report(sweep, tmp_path_factory):
    """hel-report on the sweep, its notes on stderr captured."""
    out = tmp_path_factory.mktemp("report")
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = hel_report([str(sweep), "--out", str(out)])
    return out, code, err.getvalue()


def test_report_writes_figures_and_table1(report):
    out, code, _ = report
    assert code == 0
    for name in ["figure4.png", "figure4_model_loss.png", "figure4_model_accuracy.png", "figure4_visited_states.png"]:
        with Image.open(out / name) as image:
            assert image.width > 300 and image.height > 200
    with Image.open(out / "figure4.png") as image:
        assert image.height > image.width  # three rows of panels over two domains
    assert (out / "extra_metrics.png").is_file()
    with open(out / "curves.csv") as handle:
        curves = list(csv.DictReader(handle))
    visited = [row for row in curves if row["metric"] == analysis.VISITED and row["explorer"] == "random"]
    assert [int(row["step"]) for row in visited] == STEPS * 2
    # Where the steps went: windows from step 0 to the steps nearest ¼ and ½ (both 100) and all (300) of the run, in
    # both domains; random draws options too, and has no override.
    trips = (out / "where_the_steps_went.md").read_text()
    for explorer in ("Surprise-HEL", "random"):
        assert trips.count(f"| {explorer} | 2 | 0–100 | ") == 2 and trips.count(f"| {explorer} | 2 | 100–300 | ") == 2
    assert all(line.split(" | ")[4] == "—" for line in trips.splitlines() if line.startswith("| random |"))


def test_report_pairs_the_runs_seed_by_seed(sweep, report):
    """paired_differences.csv: Surprise-HEL − random at every logged step, the mean over the seeds both ran of
    the two runs' values read back from their event files, by hand; the markdown has its row."""
    out, _, _ = report
    with open(out / "paired_differences.csv") as handle:
        rows = [r for r in csv.DictReader(handle) if r["metric"] == analysis.VISITED]
    runs = load_sweep(sweep)
    checked = 0
    for row in rows:
        assert (row["first_explorer"], row["second_explorer"]) == ("surprise_hel", "random")
        domain, step = row["first_domain"], int(row["step"])

        def value(explorer: str, seed: int, domain: str = domain, step: int = step) -> float:
            (run,) = [r for r in runs if (r.domain, r.explorer, r.seed) == (domain, explorer, seed)]
            series = run.scalars[analysis.VISITED]
            return float(series.values[series.steps.tolist().index(step)])

        seeds = sorted({r.seed for r in runs if r.domain == domain})
        differences = [value("surprise_hel", seed) - value("random", seed) for seed in seeds]
        assert int(row["n_pairs"]) == len(seeds) and float(row["mean_difference"]) == pytest.approx(
            np.mean(differences)
        )
        assert int(row["equal_pairs"]) == sum(d == 0 for d in differences)
        checked += 1
    assert checked == 2 * len(STEPS)  # two domains
    assert "| Surprise-HEL − random |" in (out / "paired_differences.md").read_text()


def test_curves_at_steps_are_the_mean_curves_read_at_those_steps(sweep, report):
    out, _, _ = report
    text = (out / "curves_at_steps.md").read_text()
    runs = load_sweep(sweep)
    for metric, scale in ((analysis.ACCURACY, 100.0), (analysis.VISITED, 1.0)):
        for (domain, explorer), group in analysis.curve_groups(runs, metric).items():
            mean = group.values.mean(axis=0) * scale
            # the run has steps 0, 100, 200, 300: 1/8 and 1/4 of 300 are nearest 0 and 100, 1/2 is 100 or 200
            expected = [f"{mean[list(group.steps).index(step)]:.1f} [" for step in (0, 100, 300)]
            rows = [line for line in text.split("## ")[1:] if analysis.domain_label(domain) in line.splitlines()[0]]
            section = next(r for r in rows if r.startswith(analysis.METRIC_LABELS[metric]))
            row = next(
                line for line in section.splitlines() if line.startswith(f"| {analysis.explorer_label(explorer)} |")
            )
            assert all(value in row for value in expected), (row, expected)
            assert row.split(" | ")[1] == str(len(SEEDS))


def test_figure4_has_six_panels_in_the_papers_order(sweep):
    runs = load_sweep(sweep)
    figure = analysis.figure4(runs, n_resamples=200)
    titles = [ax.get_title() for ax in figure.axes]
    assert len(titles) == 6
    assert titles[0].startswith("(a) model loss") and "FourRooms" in titles[0]
    assert titles[1].startswith("(b) model loss") and "Household 10 × 10" in titles[1]
    assert titles[3].startswith("(d) model accuracy") and titles[5].startswith("(f) visited states")
    for ax in figure.axes:
        assert [line.get_label() for line in ax.get_lines()] == ["Surprise-HEL (n=2)", "random (n=2)"]
        assert len(ax.collections) == 2  # one band per explorer


def test_table1_matches_a_hand_computation(sweep, report):
    out, _, _ = report
    with open(out / "table1.csv") as handle:
        rows = {(row["metric"], row["domain"], row["baseline"]): row for row in csv.DictReader(handle)}
    assert set(rows) == {(m, d, "random") for m in analysis.TABLE1_METRICS for d in DOMAINS}
    markdown = (out / "table1.md").read_text()
    for metric, scale in ((analysis.ACCURACY, 100.0), (analysis.VISITED, 1.0)):
        curves = hand_curves(sweep, metric)
        for domain in DOMAINS:
            hel, base = curves[domain, "surprise_hel"].mean(0), curves[domain, "random"].mean(0)
            row = rows[metric, domain, "random"]
            difference = np.max(hel - base) * scale  # percentage points for accuracy, as in the paper
            increase = np.max((hel - base) / base) * 100
            assert float(row["difference"]) == pytest.approx(difference, rel=1e-9, abs=1e-12)
            assert float(row["increase_pct"]) == pytest.approx(increase, rel=1e-9, abs=1e-12)
            assert int(row["difference_step"]) == STEPS[int(np.argmax(hel - base))]
            assert (int(row["n_hel"]), int(row["n_baseline"]), int(row["n_steps"])) == (2, 2, 4)
            low, high = float(row["difference_low"]), float(row["difference_high"])
            assert np.isfinite(low) and low <= high
            assert f"{difference:.2f} [" in markdown and f"{increase:.2f}% [" in markdown


def test_table1_intervals_by_hand():
    """Runs that agree within each explorer leave the bootstrap nothing to vary: the interval is the point."""
    steps = np.array(STEPS)

    def run(explorer: str, seed: int, accuracy: list[float], visited: list[float]) -> analysis.Run:
        scalars = {
            analysis.ACCURACY: analysis.Series(steps, np.array(accuracy)),
            analysis.VISITED: analysis.Series(steps, np.array(visited)),
        }
        return analysis.Run(Path(f"{explorer}{seed}"), explorer, "D", seed, True, {}, scalars, ())

    hel = [run("surprise_hel", s, [0.1, 0.3, 0.5, 0.6], [1, 20, 40, 50]) for s in (0, 1, 2)]
    ex2 = [run("ex2", s, [0.1, 0.2, 0.4, 0.55], [1, 10, 30, 45]) for s in (0, 1)]
    cells = {cell.metric: cell for cell in analysis.table1(hel + ex2, n_resamples=500)}
    accuracy, visited = cells[analysis.ACCURACY], cells[analysis.VISITED]
    assert accuracy.difference == pytest.approx(10.0) and accuracy.difference_step == 100  # 0.3 - 0.2, in pp
    assert accuracy.increase_pct == pytest.approx(50.0) and accuracy.increase_step == 100  # 0.1 / 0.2
    assert (accuracy.difference_low, accuracy.difference_high) == pytest.approx((10.0, 10.0))
    assert visited.difference == 10 and visited.increase_pct == pytest.approx(100.0)  # 10 / 10 at step 100
    assert (visited.increase_low, visited.increase_high) == pytest.approx((100.0, 100.0))
    spread = [run("ex2", 0, [0.1, 0.1, 0.4, 0.5], [1, 5, 30, 45]), *ex2[1:]]
    wide = {cell.metric: cell for cell in analysis.table1(hel + spread, n_resamples=500)}[analysis.VISITED]
    assert wide.difference_low < wide.difference < wide.difference_high
    single = {cell.metric: cell for cell in analysis.table1(hel + ex2[:1], n_resamples=500)}[analysis.VISITED]
    assert np.isnan(single.difference_low) and single.difference == 10  # one baseline run: no interval


def test_report_draws_figure5_of_planning_outputs(sweep, report):
    out, code, err = report
    assert code == 0
    plan = sweep / PLAN
    rows, optimal, title = plan_module.read_results(plan)
    assert len(rows) == 22 and {row["planner"] for row in rows} == {"options", "flat"}
    assert optimal == pytest.approx(-55.75, abs=0.01) and title == "household_10x10: object g5 -> g9"
    for key in "ab":
        with Image.open(out / f"figure5{key}_{plan.name}.png") as image:
            assert image.width > 300 and image.height > 200
    assert "skipping" not in err
    assert (
        f"hel-report: note: left out 1 directory whose config.yaml is not a hel-train run's (no agent): {plan}" in err
    )
    assert "hel-report: 8 runs: Surprise-HEL on FourRooms-v0 ×2, random on FourRooms-v0 ×2" in err
    assert "Traceback" not in err


@pytest.mark.parametrize("case", ["missing", "file", "empty", "no runs"])
def test_bad_directories_are_one_line_and_exit_2(case, tmp_path, capsys):
    target = {"missing": tmp_path / "nope", "file": tmp_path / "a.txt", "empty": tmp_path / "e", "no runs": tmp_path}
    (tmp_path / "a.txt").write_text("not runs")
    (tmp_path / "e").mkdir()
    (tmp_path / "stray" / "deeper").mkdir(parents=True)
    (tmp_path / "stray" / "config.yaml").write_text("agent: random\n")  # no events: not a run
    message = {
        "missing": "no such directory",
        "file": "not a directory",
        "empty": "empty directory, no runs to analyse",
        "no runs": "no runs (no directory at or below it holds config.yaml and an events file)",
    }[case]
    assert hel_report([str(target[case]), "--out", str(tmp_path / "out")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == [f"hel-report: {target[case]}: {message}"]
    with pytest.raises(analysis.AnalysisError, match=message.split(" (")[0]):
        analysis.load_runs(target[case])


def edit_config(run_dir: Path, changes: dict[str, object]) -> None:
    """Set keys of a run's config.yaml, dotted (``options.hope_visits``) or top-level (``agent``)."""
    path = run_dir / "config.yaml"
    config = yaml.safe_load(path.read_text())
    for key, value in changes.items():
        *sections, name = key.split(".")
        node = config
        for section in sections:
            node = node[section]
        node[name] = value
    path.write_text(yaml.safe_dump(config, sort_keys=False))


def copy_run(sweep: Path, domain: str, explorer: str, seed: int, to: Path) -> Path:
    source = sweep / domain / explorer / f"seed_{seed}"
    return Path(shutil.copytree(source, to / source.name, ignore=shutil.ignore_patterns("checkpoint.pt")))


def test_unfinished_runs_are_left_out_unless_asked(sweep, tmp_path):
    finished = copy_run(sweep, "FourRooms-v0", "random", 0, tmp_path)
    unfinished = copy_run(sweep, "FourRooms-v0", "random", 1, tmp_path)
    (unfinished / "final_metrics.json").unlink()
    with pytest.warns(analysis.UnfinishedRunsWarning, match="left out 1 unfinished run"):
        runs = analysis.load_runs(tmp_path)
    assert [run.seed for run in runs] == [0]
    runs = analysis.load_runs(tmp_path, include_unfinished=True)
    assert [(run.seed, run.finished) for run in runs] == [(0, True), (1, False)]
    (finished / "final_metrics.json").unlink()
    with pytest.raises(analysis.AnalysisError, match="none finished"):
        analysis.load_runs(tmp_path)


def test_the_same_seed_twice_is_refused(sweep, tmp_path):
    copy_run(sweep, "FourRooms-v0", "random", 0, tmp_path / "a")
    copy_run(sweep, "FourRooms-v0", "random", 0, tmp_path / "b")
    with pytest.raises(analysis.AnalysisError, match="two runs of random on FourRooms-v0 with seed 0"):
        analysis.load_runs(tmp_path)


def test_no_table1_without_a_baseline(sweep, tmp_path, capsys):
    copy_run(sweep, "FourRooms-v0", "surprise_hel", 0, tmp_path / "runs")
    copy_run(sweep, "FourRooms-v0", "surprise_hel", 1, tmp_path / "runs")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "table1.md").write_text("stale")
    args = [str(tmp_path / "runs"), "--out", str(tmp_path / "out"), "--resamples", "100", "--force"]
    assert hel_report(args) == 0
    assert "no Table 1: Table 1 needs surprise_hel runs and runs of a baseline" in capsys.readouterr().err
    assert (tmp_path / "out" / "figure4.png").is_file() and not (tmp_path / "out" / "table1.md").exists()


def test_a_run_on_a_map_file_has_the_map_as_its_domain():
    env = {"id": "hel_torch/HouseholdExplore-10x10-v0", "map_file": "/maps/room5.txt"}
    assert analysis.domain_of({"env": env}) == "room5"  # not HouseholdExplore-10x10-v0:room5, cut in titles
    assert analysis.domain_of({"env": {**env, "map_file": None}}) == "HouseholdExplore-10x10-v0"


def test_report_files_are_not_overwritten_without_force(sweep, report, capsys):
    """README's example once wrote into docs/results/paper_10x10 and replaced the committed report."""
    out = report[0]
    before = {path.name: path.read_bytes() for path in out.iterdir()}
    assert hel_report([str(sweep), "--out", str(out)]) == 2
    assert capsys.readouterr().err == (
        f"hel-report: {out} already holds a report (figure4.png, figure4_model_loss.png, figure4_model_accuracy.png, "
        "...); pass --force to overwrite it, or choose another --out\n"
    )
    assert {path.name: path.read_bytes() for path in out.iterdir()} == before


def test_map_pictures_of_a_run(sweep):
    runs = load_sweep(sweep)
    run = analysis.select_run(runs, explorer="surprise_hel", domain="FourRooms-v0", seed=1)
    images = analysis.run_images(run)
    assert list(images)[:3] == list(analysis.MAP_TAGS)
    assert all(step == 300 and picture.shape == (13 * 19, 13 * 19, 3) for step, picture in images.values())
    assert any(analysis.OPTION_POLICY_TAG.fullmatch(tag) for tag in images)
    assert set(analysis.run_images(run, step=0)) == set(analysis.MAP_TAGS)  # no option is learned at step 0
    with pytest.raises(analysis.AnalysisError, match=r"no map pictures at step 7; pictures were logged at \[0, "):
        analysis.run_images(run, step=7)
    figure = analysis.plot_run_images(run)
    assert sum(ax.has_data() for ax in figure.axes) == len(images)
    with pytest.raises(analysis.AnalysisError, match="no run matches explorer=ex2"):
        analysis.select_run(runs, explorer="ex2")


def execute_notebook(runs_dir: Path, monkeypatch, typed_in: Path | None = None) -> nbformat.NotebookNode:
    """Run the notebook as ``HEL_RUNS_DIR=<runs_dir> jupyter execute notebooks/analysis.ipynb`` does: the kernel in the
    notebook's folder. With ``typed_in``, as if typed in that directory, ``runs_dir`` given relative to it (the shell
    sets PWD there, and the kernel inherits it), as README writes the command."""
    if typed_in is not None:
        monkeypatch.chdir(typed_in)
        monkeypatch.setenv("PWD", str(typed_in))
        runs_dir = runs_dir.relative_to(typed_in)
    monkeypatch.setenv("HEL_RUNS_DIR", str(runs_dir))
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(
        notebook, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOK.parent)}}
    )
    client.execute()
    return notebook


def test_notebook_reproduces_the_report(sweep, report, monkeypatch):
    out = report[0]
    notebook = execute_notebook(sweep, monkeypatch, typed_in=sweep.parent)  # HEL_RUNS_DIR=sweepN, relative
    outputs = [output for cell in notebook.cells if cell.cell_type == "code" for output in cell.outputs]
    assert not [output for output in outputs if output.output_type == "error"]
    markdown = [output.data["text/markdown"] for output in outputs if "text/markdown" in output.get("data", {})]
    tables = [text for text in markdown if text.startswith("# Table 1.")]
    assert tables == [(out / "table1.md").read_text()]
    for name in ("paired_differences.md", "where_the_steps_went.md"):  # the report's own tables
        assert (out / name).read_text() in markdown
    # Figure 4, extra metrics, Figure 5 (a) and (b) of the planning output, the maps
    assert sum("image/png" in output.get("data", {}) for output in outputs) == 5
    assert any("1 hel-plan output(s) below" in output.get("text", "") for output in outputs)


def test_a_relative_user_path_is_read_from_where_the_command_was_typed(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT / "notebooks")  # where a kernel runs
    monkeypatch.setenv("PWD", str(tmp_path))  # where jupyter was typed
    assert analysis.user_path("runs/paper_10x10") == tmp_path / "runs" / "paper_10x10"
    assert analysis.user_path(tmp_path / "x") == tmp_path / "x"
    monkeypatch.delenv("PWD")
    assert analysis.user_path("runs") == ROOT / "notebooks" / "runs"


def test_notebook_fails_loudly_on_an_empty_directory(tmp_path, monkeypatch):
    with pytest.raises(nbclient.exceptions.CellExecutionError, match="AnalysisError.*empty directory"):
        execute_notebook(tmp_path, monkeypatch)


def test_runs_with_other_settings_are_other_groups(sweep, tmp_path, capsys):
    """Seeds run with another slip, or on another version of the map file, are another experiment: a group of
    their own (labelled by the settings that differ), not averaged into the others' curves or Table 1."""
    runs_dir = tmp_path / "runs"
    for explorer in EXPLORERS:
        for seed in SEEDS:
            copy_run(sweep, "FourRooms-v0", explorer, seed, runs_dir / explorer)
    config_path = runs_dir / "random" / "seed_1" / "config.yaml"
    config = yaml.safe_load(config_path.read_text())
    config["env"]["slip"] = 0.1
    config_path.write_text(yaml.safe_dump(config, sort_keys=False))
    runs = analysis.load_runs(runs_dir)
    assert analysis.group_sizes(runs) == {
        ("FourRooms-v0 [env.slip=0.2]", "surprise_hel"): 2,
        ("FourRooms-v0 [env.slip=0.2]", "random"): 1,
        ("FourRooms-v0 [env.slip=0.1]", "random"): 1,
    }
    assert hel_report([str(runs_dir), "--out", str(tmp_path / "out"), "--resamples", "100"]) == 0
    err = capsys.readouterr().err
    assert "random on FourRooms-v0 [env.slip=0.1] ×1" in err and "random on FourRooms-v0 [env.slip=0.2] ×1" in err
    with open(tmp_path / "out" / "table1.csv") as file:
        assert {row["domain"] for row in csv.DictReader(file)} == {"FourRooms-v0 [env.slip=0.2]"}

    (runs_dir / "random" / "seed_1" / "map.sha256").write_text("0123456789abcdef" * 4 + "\n")  # the map edited
    config["env"]["slip"] = 0.2
    config_path.write_text(yaml.safe_dump(config, sort_keys=False))
    digest = (runs_dir / "random" / "seed_0" / "map.sha256").read_text()[:8]
    assert set(analysis.group_sizes(analysis.load_runs(runs_dir))) == {
        (f"FourRooms-v0 [map_sha256={digest}]", "surprise_hel"),
        (f"FourRooms-v0 [map_sha256={digest}]", "random"),
        ("FourRooms-v0 [map_sha256=01234567]", "random"),
    }


def test_a_setting_the_explorer_never_reads_makes_no_other_group(sweep, tmp_path):
    """r_int's settings (``intrinsic.*``) split the surprise-driven explorers' runs, not those of an explorer
    with another reward: a random run with an old decay is still one experiment with the others, as long as
    the surprise-driven runs agree on it; where they do not, every run is labelled by its own value."""
    runs_dir = tmp_path / "runs"
    for explorer in EXPLORERS:
        for seed in SEEDS:
            copy_run(sweep, "FourRooms-v0", explorer, seed, runs_dir / explorer)

    edit_config(runs_dir / "random" / "seed_1", {"intrinsic.decay": 0.03})
    assert analysis.group_sizes(analysis.load_runs(runs_dir)) == {
        ("FourRooms-v0", "surprise_hel"): 2,
        ("FourRooms-v0", "random"): 2,
    }
    edit_config(runs_dir / "surprise_hel" / "seed_1", {"intrinsic.decay": 0.03})
    assert set(analysis.group_sizes(analysis.load_runs(runs_dir))) == {
        ("FourRooms-v0 [intrinsic.decay=0.5]", "surprise_hel"),
        ("FourRooms-v0 [intrinsic.decay=0.03]", "surprise_hel"),
        ("FourRooms-v0 [intrinsic.decay=0.5]", "random"),
        ("FourRooms-v0 [intrinsic.decay=0.03]", "random"),
    }


def test_the_skills_settings_split_only_the_explorers_that_run_options(sweep, tmp_path):
    """How the options plan and learn (``analysis.SKILL_SETTINGS``, e.g. ``options.hope_visits``) splits the runs of
    the explorers that run options, not those of a flat one, which never builds a skill: flat surprise's runs from
    before a change of that default are still one experiment with the others. An ``options.*`` key a flat explorer
    does read (``stall_steps``, for its frontier plan) still splits them."""
    runs_dir = tmp_path / "runs"
    for explorer in EXPLORERS:
        for seed in SEEDS:
            copy_run(sweep, "FourRooms-v0", explorer, seed, runs_dir / explorer)

    def edit(explorer: str, seed: int, changes: dict[str, object]) -> None:
        edit_config(runs_dir / explorer / f"seed_{seed}", changes)

    for seed in SEEDS:  # the random runs relabelled as flat surprise's: only their identity is read here
        edit("random", seed, {"agent": "surprise"})
    assert "options.hope_visits" in analysis.SKILL_SETTINGS and "options.stall_steps" not in analysis.SKILL_SETTINGS
    edit("random", 1, {"options.hope_visits": 0.0})
    assert analysis.group_sizes(analysis.load_runs(runs_dir)) == {
        ("FourRooms-v0", "surprise_hel"): 2,
        ("FourRooms-v0", "surprise"): 2,
    }
    edit("surprise_hel", 1, {"options.hope_visits": 0.0})
    assert set(analysis.group_sizes(analysis.load_runs(runs_dir))) == {
        ("FourRooms-v0 [options.hope_visits=1.0]", "surprise_hel"),
        ("FourRooms-v0 [options.hope_visits=0.0]", "surprise_hel"),
        ("FourRooms-v0 [options.hope_visits=1.0]", "surprise"),
        ("FourRooms-v0 [options.hope_visits=0.0]", "surprise"),
    }
    edit("surprise_hel", 1, {"options.hope_visits": 1.0})
    edit("random", 1, {"options.hope_visits": 1.0, "options.stall_steps": 7})
    assert set(analysis.group_sizes(analysis.load_runs(runs_dir))) == {
        ("FourRooms-v0 [options.stall_steps=7]", "surprise"),
        (f"FourRooms-v0 [options.stall_steps={OptionsConfig.stall_steps}]", "surprise"),
        (f"FourRooms-v0 [options.stall_steps={OptionsConfig.stall_steps}]", "surprise_hel"),
    }


def test_bookkeeping_settings_make_no_other_group(sweep, tmp_path):
    """Where a run kept its files (its checkpoints, the progress bar, the pictures) says nothing of its science:
    seeds that differ only there are one experiment."""
    runs_dir = tmp_path / "runs"
    for seed in SEEDS:
        copy_run(sweep, "FourRooms-v0", "surprise_hel", seed, runs_dir)
    path = runs_dir / f"seed_{SEEDS[1]}" / "config.yaml"
    config = yaml.safe_load(path.read_text())
    config["run"].update(keep_checkpoint=not config["run"]["keep_checkpoint"], checkpoint_every=123, progress=True)
    config["eval"]["images"] = not config["eval"]["images"]
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    assert analysis.group_sizes(analysis.load_runs(runs_dir)) == {("FourRooms-v0", "surprise_hel"): len(SEEDS)}


def test_a_damaged_final_metrics_is_an_unfinished_run(sweep, tmp_path):
    copy_run(sweep, "FourRooms-v0", "random", 0, tmp_path)
    damaged = copy_run(sweep, "FourRooms-v0", "random", 1, tmp_path)
    (damaged / "final_metrics.json").write_bytes(b"")
    with pytest.warns(analysis.UnfinishedRunsWarning, match="left out 1 unfinished run"):
        assert [run.seed for run in analysis.load_runs(tmp_path)] == [0]
    assert not analysis.load_run(damaged).finished


def test_a_resumed_runs_repeated_steps_are_read_once_and_quietly(tmp_path, caplog):
    """A run killed after its checkpoint at step 2 logged steps 3 and 4 again once resumed (purge_step=3, as
    hel-train resumes): each step is read once, with the values written last, and TensorBoard's warning of the
    purge (a line per resumed run in a report of hundreds) is not shown."""
    first = SummaryWriter(str(tmp_path))
    for step in range(5):
        first.add_scalar("model/kl", float(step), step)
    first.close()
    resumed = SummaryWriter(str(tmp_path), purge_step=3)
    for step in (3, 4):
        resumed.add_scalar("model/kl", 10.0 + step, step)
    resumed.close()
    with caplog.at_level("WARNING"):
        scalars, _ = analysis.read_scalars(tmp_path)
    assert scalars["model/kl"].steps.tolist() == [0, 1, 2, 3, 4]
    assert scalars["model/kl"].values.tolist() == [0.0, 1.0, 2.0, 13.0, 14.0]
    assert not [record for record in caplog.records if "out of order" in record.getMessage()]


def test_a_report_notes_runs_from_more_than_one_platform(tmp_path):
    dirs = []
    for name, capability in [("a", "AVX2"), ("b", "AVX2"), ("c", "AVX512"), ("d", None)]:
        (tmp_path / name).mkdir()
        if capability is not None:
            (tmp_path / name / "platform.json").write_text(f'{{"cpu_capability": "{capability}", "torch": "2.13.0"}}')
        dirs.append(tmp_path / name)
    assert platforms_note(dirs[:2]) is None
    assert platforms_note(dirs) == (
        "the runs started on 3 platforms (AVX2 kernels, torch 2.13.0 ×2, AVX512 kernels, torch 2.13.0 ×1, "
        "not recorded ×1): a seed gives the same bits on one platform only"
    )
