"""hel-train end to end: event files, determinism, kill and resume, bad input, m(s, a) -> 1."""

import errno
import fnmatch
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from hel_torch.config import TrainConfig
from hel_torch.configtools import ConfigError, load_config
from hel_torch.envs import World
from hel_torch.experiments import preflight
from hel_torch.experiments.runfiles import RunFileError, atomic_write_text
from hel_torch.experiments.train import (
    Trainer,
    load_checkpoint,
    new_run_dir,
    platform_changes,
    run_platform,
    start_run,
    warn_if_platform_changed,
)

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
SCALAR_TAGS = {
    "model/loss",
    "model/accuracy",
    "model/kl",
    "model/kl_unseen",
    "explore/visited_states",
    "intrinsic/surprise",
    "intrinsic/reward_mean",
    "charts/SPS",
    "planning/residual",
}


def hel_train(*args, check=True):
    cmd = [sys.executable, "-m", "hel_torch.experiments.train", *map(str, args)]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    if check:
        assert out.returncode == 0, out.stderr
    return out


def only_run(out_dir: Path) -> Path:
    runs = [p for p in out_dir.iterdir() if p.is_dir()]
    assert len(runs) == 1, runs
    return runs[0]


def scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0, "images": 0, "tensors": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("smoke")
    hel_train("--config", SMOKE, f"run.out_dir={out}", "run.progress=false")
    return only_run(out)


def test_smoke_run_writes_events_config_checkpoint(smoke_run):
    assert smoke_run.name.startswith("FourRooms-v0__surprise__0__")
    assert {"config.yaml", "checkpoint.pt", "final_metrics.json"} <= {p.name for p in smoke_run.iterdir()}
    acc = EventAccumulator(str(smoke_run), size_guidance={"scalars": 0, "images": 0, "tensors": 0})
    acc.Reload()
    tags = acc.Tags()
    assert SCALAR_TAGS <= set(tags["scalars"])
    assert {"maps/visits", "maps/intrinsic_reward", "maps/surprise"} <= set(tags["images"])
    steps = [e.step for e in acc.Scalars("model/accuracy")]
    assert steps == [0, 200, 400, 600]
    image = acc.Images("maps/visits")[-1]
    assert image.width == 13 * 19 and image.height == 13 * 19  # 256 // 13 = 19 px per cell
    text = acc.Tensors("hyperparameters/text_summary")[0].tensor_proto.string_val[0].decode()
    assert "|model.lr|1.0|" in text and "|env.id|hel_torch/FourRooms-v0|" in text
    accuracy = [v for _, v in sorted((e.step, e.value) for e in acc.Scalars("model/accuracy"))]
    visited = [e.value for e in acc.Scalars("explore/visited_states")]
    assert accuracy[-1] > accuracy[0] and visited == sorted(visited) and visited[-1] > 40
    final = json.loads((smoke_run / "final_metrics.json").read_text())
    assert final["step"] == 600 and final["model/accuracy"] == pytest.approx(accuracy[-1], rel=1e-6)


def test_the_checkpoint_size_a_sweep_plans_for_is_that_of_a_real_checkpoint(smoke_run):
    """``preflight.checkpoint_bytes``, which hel-sweep checks the free disk against, from the run's own config: not
    below the real checkpoint (a sweep that fits by the estimate fits), and not far above it."""
    config = load_config(TrainConfig, smoke_run / "config.yaml")
    estimate = preflight.checkpoint_bytes(config, World.from_map("fourrooms", slip=config.env.slip))
    real = (smoke_run / "checkpoint.pt").stat().st_size
    assert real <= estimate <= 1.5 * real, (real, estimate)


def test_a_run_that_keeps_no_checkpoint_deletes_it_once_it_has_ended(tmp_path):
    hel_train("--config", SMOKE, f"run.out_dir={tmp_path}", "run.progress=false", "run.keep_checkpoint=false",
              "run.total_steps=400", "run.checkpoint_every=200")  # fmt: skip
    run = only_run(tmp_path)
    assert {"config.yaml", "final_metrics.json"} <= {p.name for p in run.iterdir()}
    assert not (run / "checkpoint.pt").exists()
    assert json.loads((run / "final_metrics.json").read_text())["step"] == 400


def test_hparams_and_dashboard_layout_are_in_the_events(smoke_run):
    from tensorboard.plugins.custom_scalar import layout_pb2
    from tensorboard.plugins.hparams import plugin_data_pb2

    acc = EventAccumulator(str(smoke_run), size_guidance={"tensors": 0})
    acc.Reload()
    content = acc.PluginTagToContent("hparams")
    start = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/session_start_info"])
    assert start.session_start_info.hparams["model.lr"].number_value == 1.0
    assert start.session_start_info.hparams["env.id"].string_value == "hel_torch/FourRooms-v0"
    experiment = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/experiment"]).experiment
    assert {m.name.tag for m in experiment.metric_infos} >= {"model/accuracy", "explore/visited_states"}
    layout_tensor = acc.Tensors("custom_scalars__config__")[0].tensor_proto
    layout = layout_pb2.Layout.FromString(layout_tensor.string_val[0])
    figure4 = next(c for c in layout.category if c.title == "Figure 4")
    charts = {chart.title: list(chart.multiline.tag) for chart in figure4.chart}
    assert charts == {
        "model loss": ["^model/loss$"],
        "model accuracy": ["^model/accuracy$"],
        "visited states": ["^explore/visited_states$"],
    }
    exploration = next(c for c in layout.category if c.title == "Exploration")
    charts = {chart.title: list(chart.multiline.tag) for chart in exploration.chart}
    assert charts["untried state-action pairs"] == ["^explore/untried_pairs$"]
    assert charts["frontier plans that found the robot cut off"] == ["^explore/cut_off_plans$"]
    assert charts["steps in options stopped by the cap"] == ["^options/capped_steps$"]
    assert charts["executions re-planned as they overran"] == ["^options/replans$"]
    assert charts["steps in option executions (all, the override's)"] == ["^options/steps$", "^options/override_steps$"]
    assert "explore/untried_pairs" in {m.name.tag for m in experiment.metric_infos}


def test_surprise_hel_logs_options(tmp_path):
    hel_train(
        "--config", SMOKE, "agent=surprise_hel", "options.every=100", f"run.out_dir={tmp_path}", "run.progress=false"
    )
    acc = EventAccumulator(str(only_run(tmp_path)), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    scalar_tags, image_tags = set(acc.Tags()["scalars"]), set(acc.Tags()["images"])
    counts = [e.value for e in acc.Scalars("options/count")]
    assert counts == sorted(counts) and counts[-1] >= 1
    totals = {"options/count", "options/capped_steps", "options/replans", "options/steps", "options/first_tries"}
    totals |= {"options/override_steps", "options/override_first_tries"}
    assert totals <= scalar_tags and {"explore/untried_pairs", "explore/cut_off_plans"} <= scalar_tags
    steps = [e.value for e in acc.Scalars("options/steps")]
    override = [e.value for e in acc.Scalars("options/override_steps")]
    assert steps == sorted(steps) and 0 < steps[-1] <= acc.Scalars("options/steps")[-1].step
    assert all(o <= s for o, s in zip(override, steps))
    names = {tag.split("/")[1] for tag in scalar_tags if tag.startswith("options/") and tag not in totals}
    assert names <= {"H1", "H2", "H3", "H4"} and len(names) == counts[-1]
    assert any(f"options/{n}/policy" in image_tags for n in names)
    assert any(f"options/{n}/success_rate" in scalar_tags for n in names)


def test_a_run_records_its_platform(smoke_run):
    """platform.json: the library versions and the CPU kernels torch dispatches to, which a run's bits depend on."""
    import torch

    recorded = json.loads((smoke_run / "platform.json").read_text())
    assert recorded == run_platform()
    assert recorded["torch"] == torch.__version__ and recorded["numpy"] == np.__version__
    assert recorded["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert platform_changes(smoke_run) is None


def another_capability(here: str) -> str:
    """CPU kernels of another machine than this one, whichever this one's are (AVX2, AVX512, ...)."""
    return "AVX2" if here != "AVX2" else "AVX512"


def test_a_run_resumed_on_another_platform_says_so(tmp_path, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    assert platform_changes(run_dir) is None  # a run from before the record: nothing to compare
    now = run_platform()
    elsewhere = another_capability(now["cpu_capability"])
    other = {**now, "cpu_capability": elsewhere, "numpy": "1.26.4"}
    (run_dir / "platform.json").write_text(json.dumps(other))
    change = platform_changes(run_dir)
    assert change == f"numpy 1.26.4 → {now['numpy']}, cpu_capability {elsewhere} → {now['cpu_capability']}"
    warn_if_platform_changed([run_dir, run_dir], "hel-sweep")
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith(f"hel-sweep: warning: {run_dir} (and 1 more runs) resumes on another platform")
    assert change in line and "bit-identical" in line


def test_resume_warns_when_the_platform_changed(tmp_path):
    args = ["--config", SMOKE, "run.total_steps=1000", "run.checkpoint_every=500", "run.progress=false"]
    hel_train(*args, f"run.out_dir={tmp_path}")
    run_dir = only_run(tmp_path)
    (run_dir / "final_metrics.json").unlink()  # as if killed after its last checkpoint
    recorded = json.loads((run_dir / "platform.json").read_text())
    elsewhere = another_capability(recorded["cpu_capability"])
    (run_dir / "platform.json").write_text(json.dumps({**recorded, "cpu_capability": elsewhere}))
    out = hel_train("--resume", run_dir)
    assert "hel-train: warning:" in out.stderr and f"cpu_capability {elsewhere} →" in out.stderr
    assert (run_dir / "final_metrics.json").exists()


def test_same_seed_same_scalars(smoke_run, tmp_path):
    hel_train("--config", SMOKE, f"run.out_dir={tmp_path}", "run.progress=false")
    first, second = scalars(smoke_run), scalars(only_run(tmp_path))
    first.pop("charts/SPS"), second.pop("charts/SPS")
    assert first == second
    hel_train("--config", SMOKE, f"run.out_dir={tmp_path / 'other'}", "run.progress=false", "seed=1")
    assert scalars(only_run(tmp_path / "other"))["model/loss"] != first["model/loss"]


@pytest.mark.parametrize("agent", ["surprise", "surprise_hel"])
def test_killed_run_resumes_to_the_same_result(tmp_path, agent):
    """SIGKILL after the checkpoint of step >= 2000, resume: the same final metrics (options'
    counts, executions and success rates included) and the same curves as a run never killed."""
    args = [
        "--config",
        SMOKE,
        f"agent={agent}",
        "options.every=250",
        "run.total_steps=8000",
        "run.checkpoint_every=1000",
        "eval.every=500",
        "run.progress=false",
    ]
    hel_train(*args, f"run.out_dir={tmp_path / 'whole'}")
    whole = only_run(tmp_path / "whole")

    cmd = [sys.executable, "-m", "hel_torch.experiments.train", *map(str, args), f"run.out_dir={tmp_path / 'killed'}"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    checkpoint = None
    while time.time() < deadline and proc.poll() is None:
        runs = list((tmp_path / "killed").glob("*/checkpoint.pt")) if (tmp_path / "killed").exists() else []
        if runs and load_checkpoint(runs[0])["agent"]["steps"] >= 2000:
            checkpoint = runs[0]
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    killed = checkpoint.parent
    assert not (killed / "final_metrics.json").exists()

    hel_train("--resume", killed)
    final_whole = json.loads((whole / "final_metrics.json").read_text())
    final_resumed = json.loads((killed / "final_metrics.json").read_text())
    assert final_resumed == final_whole
    if agent == "surprise_hel":
        assert final_whole["options/count"] == 4 and sum(v for k, v in final_whole.items() if k.endswith("executions"))
    resumed_scalars, whole_scalars = scalars(killed), scalars(whole)
    for tag in ("model/loss", "explore/visited_states"):
        assert dict(resumed_scalars[tag]) == dict(whole_scalars[tag])


BAD = {
    "unknown key": (["model.lrr=0.5"], "hel-train: override: unknown key 'model.lrr' (did you mean 'model.lr'?)"),
    "wrong type": (["model.lr=fast"], "hel-train: override: model.lr must be a number, got 'fast'"),
    "out of range": (["env.slip=1.5"], "hel-train: override: env.slip must be <= 1.0, got 1.5"),
    "overflowing step": (["model.lr=1e39"], "hel-train: override: model.lr must be <= 1000.0, got 1e+39"),
    "bad choice": (
        ["agent=greedy"],
        "hel-train: override: agent must be one of 'surprise_hel', 'surprise_options', 'surprise', 'count_hel', "
        "'ex2', 'count', 'random', 'oracle', got 'greedy'",
    ),
    "syntax": (["model.lr"], "hel-train: override 'model.lr': expected KEY=VALUE"),
    "unknown env": (["env.id=hel_torch/Nope-v0"], "hel-train: env.id: 'hel_torch/Nope-v0' is not a hel_torch world"),
    "not a hel_torch world": (
        ["env.id=CartPole-v1"],
        "hel-train: env.id: 'CartPole-v1' is not a hel_torch world; use one of hel_torch/HouseholdExplore-10x10-v0, ",
    ),
    "infinite float": (["model.lr=.inf"], "hel-train: override: model.lr must be a finite number, got inf"),
    "NaN float": (["intrinsic.alpha=.nan"], "hel-train: override: intrinsic.alpha must be a finite number, got nan"),
    "override before --config": (
        ["model.lrr=0.5", "--config", SMOKE],
        "hel-train: override: unknown key 'model.lrr' (did you mean 'model.lr'?)",
    ),
    "replay that cannot fit": (["replay.capacity=1000000000000"], "hel-train: the run would need about 21.8 TiB"),
    "evaluation set that cannot fit": (
        ["eval.samples_per_pair=10000000000"],
        "hel-train: the run would need about 181.6 TiB",
    ),
    "missing map": (["env.map_file=/no/such/map.txt"], "hel-train: /no/such/map.txt: cannot read map file"),
    "missing config": (["--config", "/no/such.yaml"], "hel-train: cannot read config '/no/such.yaml'"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_is_one_line_and_exit_2(case, tmp_path):
    args, message = BAD[case]
    if "--config" not in args:
        args = ["--config", SMOKE, *args]
    out = hel_train(*args, f"run.out_dir={tmp_path}", check=False)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(message), lines
    assert not list(tmp_path.iterdir()), "a refused run must not leave a directory"


@pytest.mark.parametrize(
    ("override", "fits"),
    [("replay.capacity=1000000000000", "replay.capacity at most "), ("eval.samples_per_pair=10000000000", "eval.")],
)
def test_a_run_that_cannot_fit_names_what_takes_the_memory_and_what_fits(override, fits):
    key = override.split("=")[0]
    with pytest.raises(ConfigError) as info:
        Trainer(load_config(TrainConfig, SMOKE, [override]))
    message = str(info.value)
    assert f"most of it is the {key.split('.')[0].replace('eval', 'evaluation set')}" in message, message
    assert f"({key}=" in message and f"what fits: {fits}" in message and "\n" not in message


def test_the_late_walks_distances_are_in_the_memory_estimate_at_their_real_size():
    """planning.covered_plan=nearest: once every pair is tried a member holds γ^d and d between every two cells
    (Population.move_discounts); the estimate counts what they really take, and nothing where no walk is made (an
    explorer that does not plan, or a run with fewer steps than pairs)."""
    world = World.from_map("fourrooms", slip=0.1)

    def walk(*overrides: str) -> float:
        config = load_config(TrainConfig, SMOKE, list(overrides))
        parts = {part.what.split(" (")[0]: part.bytes for part in preflight.run_parts(config, world)}
        return parts["late walk's distances"]

    trainer = Trainer(load_config(TrainConfig, SMOKE, ["agent=surprise_hel", "env.slip=0.1"]))
    population = trainer.agent.population
    assert population.world.n_cells == world.n_cells
    held = population.move_discounts(0).nbytes + population.move_steps[0].nbytes
    assert walk("agent=surprise_hel") == held == walk("agent=count") == world.n_cells**2 * (4 + 2)
    assert walk("agent=surprise_hel", "planning.covered_plan=values") == 0
    assert walk("agent=random") == 0 == walk("agent=oracle")
    assert walk("agent=surprise_hel", f"run.total_steps={world.n_cells * 4 - 1}") == 0  # fewer steps than pairs


def test_a_map_too_large_for_memory_is_refused_before_allocating(tmp_path):
    """300x300 free cells: the one-hot transition model alone is 126 GB (it died allocating it, in a traceback)."""
    side = 300
    rows = ["#" * side, "#S" + "." * (side - 3) + "#", *["#" + "." * (side - 2) + "#"] * (side - 3), "#" * side]
    big = tmp_path / "big.txt"
    big.write_text("\n".join(rows) + "\n")
    available = preflight.available_memory()
    if available is not None and available > 120 * 2**30:
        pytest.skip("this machine has the memory for it")
    out = hel_train("--config", SMOKE, f"env.map_file={big}", f"run.out_dir={tmp_path / 'runs'}", check=False)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    (line,) = out.stderr.strip().splitlines()
    assert "most of it is the transition model (88,804 cells, model.features=onehot): 117.5 GiB" in line, line
    assert "what fits: a map of at most " in line
    assert not (tmp_path / "runs").exists()
    # Compact features keep the model small, but plan with the dense rows of every state visited: by 20k steps
    # that is 20k x 4 x 88,804 floats (the run crawled at 3 GB and growing).
    with pytest.raises(ConfigError, match=r"most of it is the planning \(88,804 cells, model.features=compact, run"):
        Trainer(load_config(TrainConfig, None, [f"env.map_file={big}", "model.features=compact"]))


def test_a_diverging_run_stops_in_one_line_at_the_evaluation(tmp_path):
    """EX2's discriminator with an absurd (finite) step: its bonus turns NaN, and the run must not go on to write
    NaN curves and final metrics that look like a finished run."""
    args = ["--config", SMOKE, "agent=ex2", "ex2.lr=1e30", "run.total_steps=400", "eval.every=100"]
    out = hel_train(*args, f"run.out_dir={tmp_path}", "run.progress=false", check=False)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    run_dir = only_run(tmp_path)
    assert out.stderr.strip().splitlines()[-1] == (
        f"hel-train: {run_dir}: intrinsic/reward_mean is nan at step 100: the run diverged and was stopped there"
    )
    assert not (run_dir / "final_metrics.json").exists()


def test_a_run_on_a_map_file_is_named_after_the_map(tmp_path):
    room = tmp_path / "room5.txt"
    room.write_text("#######\n#S....#\n#.....#\n#...1.#\n#######\n\n1 goal g1\n")
    overrides = ["env.id=hel_torch/HouseholdExplore-10x10-v0", f"env.map_file={room}", f"run.out_dir={tmp_path}"]
    config = load_config(TrainConfig, None, overrides)
    assert start_run(config).run_dir.name.startswith("room5__surprise__0__")


def test_bad_yaml_file_names_the_line(tmp_path):
    config = tmp_path / "bad.yaml"
    config.write_text("model:\n  lr: 0.5\n  batch_size: [\n")
    out = hel_train("--config", config, check=False)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.strip().startswith(f"hel-train: {config}:")


def test_resume_refuses_a_non_run(tmp_path):
    out = hel_train("--resume", tmp_path, check=False)
    assert (
        out.returncode == 2
        and out.stderr.strip() == f"hel-train: --resume {tmp_path}: not a run directory (no config.yaml)"
    )


def test_runs_never_share_a_directory(tmp_path):
    config = load_config(TrainConfig, SMOKE, [f"run.out_dir={tmp_path}"])
    dirs = {new_run_dir(config) for _ in range(5)}
    assert len(dirs) == 5 and all(d.is_dir() for d in dirs)


def test_seen_mass_tends_to_one_as_the_model_learns():
    """m(s, a) = Σ_{s' seen} P(s'|s, a) → 1 for pairs the agent has visited often."""
    config = load_config(TrainConfig, SMOKE, ["run.progress=false"])
    trainer = Trainer(config)
    trainer.take_steps(6000)
    agent = trainer.agent
    often = np.argwhere(agent.tries >= 15).tolist()  # the visits rule spreads the tries evenly
    assert len(often) > 20
    masses = [math.exp(agent.model.log_mass(c, a, list(agent.seen_next[(c, a)]))) for c, a in often]
    assert min(masses) > 0.8 and sum(masses) / len(masses) > 0.95


def test_train_without_a_run_directory_says_so_and_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    trainer = Trainer(load_config(TrainConfig, SMOKE, ["run.total_steps=10", "run.progress=false"]))
    with pytest.raises(ValueError, match="give Trainer a run_dir, or use start_run"):
        trainer.train()
    assert list(tmp_path.iterdir()) == []


# -- nothing lost, nothing silently wrong -------------------------------------------------------------------------


def copy_run(run_dir: Path, to: Path) -> Path:
    return Path(shutil.copytree(run_dir, to / run_dir.name))


def contents(run_dir: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(run_dir.iterdir())}


def one_line(out: subprocess.CompletedProcess) -> str:
    assert "Traceback" not in out.stderr, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


def test_resuming_a_finished_run_leaves_it_untouched(smoke_run, tmp_path):
    run = copy_run(smoke_run, tmp_path)
    before = contents(run)
    out = hel_train("--resume", run)
    assert one_line(out) == f"hel-train: {run} is finished (final_metrics.json); left as it is"
    assert contents(run) == before  # final_metrics.json not rewritten, no new event file


@pytest.mark.parametrize("final", ["missing", "empty", "garbage"])
def test_a_run_killed_before_its_final_metrics_ends_with_the_same_numbers(smoke_run, tmp_path, final):
    """Killed (or the disk full) after the last checkpoint but before final_metrics.json, or that file left empty
    by an older version: the run is not finished, and resuming it writes the metrics of the uninterrupted run
    (intrinsic/surprise included: its window was spent by the last evaluation, the checkpoint keeps the result)."""
    run = copy_run(smoke_run, tmp_path)
    path = run / "final_metrics.json"
    expected = json.loads(path.read_text())
    assert expected["intrinsic/surprise"] > 0
    {"missing": path.unlink, "empty": lambda: path.write_bytes(b""), "garbage": lambda: path.write_text('{"st')}[
        final
    ]()
    hel_train("--resume", run)
    assert json.loads(path.read_text()) == expected


def damage(path: Path, how: str) -> None:
    data = bytearray(path.read_bytes())
    if how == "flipped":  # 200 bytes in the middle of the tensors, as a bad disk or a bad copy would
        middle = len(data) // 2
        data[middle : middle + 200] = bytes(b ^ 0xFF for b in data[middle : middle + 200])
    elif how == "truncated":
        data = data[: len(data) // 2]
    elif how == "empty":
        data = bytearray()
    else:
        data = bytearray(os.urandom(len(data)))
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("how", ["flipped", "truncated", "empty", "garbage"])
def test_a_damaged_checkpoint_is_refused_in_one_line(smoke_run, tmp_path, how):
    run = copy_run(smoke_run, tmp_path)
    (run / "final_metrics.json").unlink()
    damage(run / "checkpoint.pt", how)
    out = hel_train("--resume", run, check=False)
    assert out.returncode == 2
    line = one_line(out)
    assert line.startswith(f"hel-train: {run / 'checkpoint.pt'}: ") and "remove it" in line, line
    assert not (run / "final_metrics.json").exists()


def test_a_run_killed_before_its_first_checkpoint_logs_each_step_once(smoke_run, tmp_path):
    """Config and events but no checkpoint is what a run killed before its first checkpoint leaves: resumed, it
    starts over, and its old events are dropped instead of logging steps 0.. twice."""
    run = copy_run(smoke_run, tmp_path)
    (run / "checkpoint.pt").unlink()
    (run / "final_metrics.json").unlink()
    hel_train("--resume", run)
    resumed, whole = scalars(run), scalars(smoke_run)
    resumed.pop("charts/SPS"), whole.pop("charts/SPS")
    assert resumed == whole  # each step once (lists of (step, value), duplicates included), the same values


def test_a_full_disk_is_one_line_naming_the_file_and_leaves_no_tmp(tmp_path):
    """/dev/full answers every write with ENOSPC, as a full disk does: the checkpoint's temporary file is made
    to land there."""
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full on this system")
    trainer = start_run(load_config(TrainConfig, SMOKE, [f"run.out_dir={tmp_path}", "run.progress=false"]))
    run = trainer.run_dir
    (run / "checkpoint.pt.tmp").symlink_to("/dev/full")
    out = hel_train("--resume", run, check=False)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.strip().splitlines()[-1] == (
        f"hel-train: cannot write {run / 'checkpoint.pt'}: {os.strerror(errno.ENOSPC)}"
    )
    assert not (run / "checkpoint.pt.tmp").exists() and not (run / "checkpoint.pt.tmp").is_symlink()
    assert not (run / "checkpoint.pt").exists() and not (run / "final_metrics.json").exists()


@pytest.mark.parametrize("keep", [False, True])
def test_a_disk_too_full_for_the_final_checkpoint_costs_no_result(tmp_path, keep):
    """The disk fills up before the end of a run whose first checkpoint is its last step (/dev/full takes the
    checkpoint's temporary file). Without run.keep_checkpoint no final checkpoint is written (it would be deleted at
    once), so the run ends as usual; with it the final metrics are written first, and the checkpoint that cannot be
    written is one line after them."""
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full on this system")
    overrides = [f"run.out_dir={tmp_path}", "run.progress=false", "run.total_steps=400", "run.checkpoint_every=400"]
    trainer = start_run(load_config(TrainConfig, SMOKE, [*overrides, f"run.keep_checkpoint={keep}"]))
    run = trainer.run_dir
    (run / "checkpoint.pt.tmp").symlink_to("/dev/full")
    out = hel_train("--resume", run, check=False)
    assert json.loads((run / "final_metrics.json").read_text())["step"] == 400
    assert not (run / "checkpoint.pt").exists() and "Traceback" not in out.stderr
    if keep:
        assert out.returncode == 2
        assert out.stderr.strip().splitlines()[-1] == (
            f"hel-train: cannot write {run / 'checkpoint.pt'}: {os.strerror(errno.ENOSPC)}"
        )
    else:
        assert out.returncode == 0, out.stderr


def in_tmpfs(mount_options: str, mount_point: Path, command: str) -> str:
    """``command`` run with a fresh tmpfs at ``mount_point`` (a mount namespace of its own: no root needed where
    user namespaces are allowed); returns its output. Skips the test where tmpfs cannot be mounted."""
    mount_point.mkdir()
    mount = f"mount -t tmpfs -o {mount_options} tmpfs {mount_point}"
    probe = subprocess.run(["unshare", "-rm", "sh", "-c", mount], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {probe.stderr.strip()}")
    script = f"{mount} && {command}"
    return subprocess.run(["unshare", "-rm", "sh", "-c", script], capture_output=True, text=True, cwd=ROOT).stdout


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ("size=128k", "hel-train: cannot write {runs}/FourRooms-v0__surprise__0__*/checkpoint.pt: {ENOSPC}"),
        ("ro", "hel-train: cannot create a run directory in {runs}: {EROFS}"),
    ],
)
def test_a_full_or_read_only_output_directory_is_one_line(tmp_path, options, message):
    """A real full (128 KiB: the first checkpoint does not fit) or read-only file system under run.out_dir."""
    disk = tmp_path / "disk"
    train = f"{sys.executable} -m hel_torch.experiments.train --config {SMOKE}"
    train += f" run.out_dir={disk}/runs run.progress=false"
    output = in_tmpfs(options, disk, f"{train} 2>&1; echo rc=$?; find {disk} -name '*.tmp'")
    lines = output.strip().splitlines()
    assert lines[-1] == "rc=2" and "Traceback" not in output, output  # and find listed no .tmp file
    expected = message.format(runs=disk / "runs", ENOSPC=os.strerror(errno.ENOSPC), EROFS=os.strerror(errno.EROFS))
    assert fnmatch.fnmatchcase(lines[-2], expected), output


def test_an_output_directory_under_a_file_is_one_line(tmp_path):
    (tmp_path / "file").write_text("")
    out = hel_train("--config", SMOKE, f"run.out_dir={tmp_path / 'file' / 'runs'}", check=False)
    assert out.returncode == 2
    assert one_line(out) == (
        f"hel-train: cannot create a run directory in {tmp_path / 'file' / 'runs'}: {os.strerror(errno.ENOTDIR)}"
    )


def test_atomic_write_keeps_the_old_file_when_the_new_one_cannot_be_written(tmp_path):
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full on this system")
    path = tmp_path / "final_metrics.json"
    atomic_write_text(path, "old\n")
    (tmp_path / "final_metrics.json.tmp").symlink_to("/dev/full")
    with pytest.raises(RunFileError, match=f"^cannot write {path}: {os.strerror(errno.ENOSPC)}$"):
        atomic_write_text(path, "new\n" * 100_000)
    assert path.read_text() == "old\n" and [p.name for p in tmp_path.iterdir()] == ["final_metrics.json"]


def test_resuming_a_run_whose_map_was_edited_is_refused(tmp_path):
    map_file = tmp_path / "rooms.txt"
    map_file.write_text((ROOT / "hel_torch" / "envs" / "maps" / "fourrooms.txt").read_text())
    config = load_config(TrainConfig, SMOKE, [f"run.out_dir={tmp_path / 'runs'}", f"env.map_file={map_file}"])
    run = start_run(config).run_dir
    map_file.write_text(map_file.read_text().replace("#S....#", "#.S...#"))  # the start moved one cell
    out = hel_train("--resume", run, check=False)
    assert out.returncode == 2
    changed = f"the map of {map_file} changed since the run started (map.sha256); start a new run"
    assert one_line(out) == f"hel-train: {run}: {changed}"
    assert not list(run.glob("events.out.tfevents.*"))


def test_resuming_a_run_with_an_empty_config_is_refused(smoke_run, tmp_path):
    """An empty config.yaml (written by an older version on a full disk) is not a run of all the defaults."""
    run = copy_run(smoke_run, tmp_path)
    (run / "final_metrics.json").unlink()
    (run / "config.yaml").write_bytes(b"")
    out = hel_train("--resume", run, check=False)
    assert out.returncode == 2
    damaged = "empty (damaged: a run's config never is); start a new run"
    assert one_line(out) == f"hel-train: {run / 'config.yaml'}: {damaged}"
