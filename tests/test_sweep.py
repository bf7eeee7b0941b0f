"""hel-sweep: every explorer runs, a killed sweep resumes without redoing finished runs, Ray, bad input."""

import contextlib
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from filelock import FileLock

from hel_torch.config import TrainConfig
from hel_torch.configtools import ConfigError, from_dict, load_config
from hel_torch.envs import ENV_IDS, env_world
from hel_torch.experiments import preflight
from hel_torch.experiments.sweep import (
    EXPLORER_NAMES,
    SweepConfig,
    SweepError,
    check_sweep,
    plan_runs,
    run_sweep,
    status,
)

ROOT = Path(__file__).resolve().parents[1]
SMOKE_SWEEP = ROOT / "configs" / "smoke_sweep.yaml"
# 400 steps, option updates and evaluations every 200: short, and every explorer still learns options.
SHORT = ["train.run.total_steps=400", "train.options.every=200", "train.eval.images=false"]


def hel_sweep(*args, check=True):
    cmd = [sys.executable, "-m", "hel_torch.experiments.sweep", "--no-progress", *map(str, args)]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)
    if check:
        assert out.returncode == 0, out.stderr
    return out


def finals(out_dir: Path) -> dict[str, dict]:
    return {
        str(p.parent.relative_to(out_dir)): json.loads(p.read_text())
        for p in sorted(out_dir.glob("*/*/*/final_metrics.json"))
    }


@pytest.fixture(scope="module")
def smoke_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    result = hel_sweep("--config", SMOKE_SWEEP, f"sweep.out_dir={out}", "sweep.seeds=1", *SHORT)
    return out, result


def test_every_explorer_runs_a_smoke_sweep(smoke_sweep):
    out, result = smoke_sweep
    done = finals(out)
    assert set(done) == {f"FourRooms-v0/{e}/seed_0" for e in EXPLORER_NAMES}
    for name, metrics in done.items():
        assert metrics["step"] == 400, name
        assert metrics["explore/visited_states"] > 20, name
        assert list((out / name).glob("events.out.tfevents.*")), name
    options = {name.split("/")[1]: metrics.get("options/count") for name, metrics in done.items()}
    assert options["surprise"] is None and options["oracle"] is None
    assert all(options[e] >= 1 for e in ("surprise_hel", "surprise_options", "count_hel", "ex2", "count", "random"))
    n = len(EXPLORER_NAMES)
    assert f"hel-sweep: {n} runs in" in result.stderr and f"0 done, 0 to resume, {n} new" in result.stderr
    assert "FourRooms-v0 surprise_hel: 1 runs" in result.stderr
    assert (out / "sweep.yaml").is_file()


def test_finished_sweep_is_skipped(smoke_sweep):
    out, _ = smoke_sweep
    before = {p: p.stat().st_mtime_ns for p in out.glob("*/*/*/final_metrics.json")}
    result = hel_sweep("--config", SMOKE_SWEEP, f"sweep.out_dir={out}", "sweep.seeds=1", *SHORT)
    n = len(EXPLORER_NAMES)
    assert f"{n} runs in" in result.stderr and f"{n} done, 0 to resume, 0 new" in result.stderr
    assert {p: p.stat().st_mtime_ns for p in out.glob("*/*/*/final_metrics.json")} == before


def test_killed_sweep_resumes_without_redoing_finished_runs(tmp_path):
    args = ["--config", SMOKE_SWEEP, f"sweep.out_dir={tmp_path}", "sweep.seeds=3", "sweep.workers=1"]
    args += ["sweep.explorers=[surprise]", "train.run.total_steps=2000", "train.run.checkpoint_every=500"]
    args.append("train.eval.images=false")
    cmd = [sys.executable, "-m", "hel_torch.experiments.sweep", "--no-progress", *args]
    process = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    first = tmp_path / "FourRooms-v0" / "surprise" / "seed_0" / "final_metrics.json"
    deadline = time.monotonic() + 300
    while not first.exists() and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.05)
    os.killpg(process.pid, signal.SIGKILL)  # the sweep and its workers, mid-way through seed 1
    process.wait()
    assert first.exists()
    finished_before = {p: p.stat().st_mtime_ns for p in tmp_path.glob("*/*/*/final_metrics.json")}
    assert len(finished_before) < 3
    result = hel_sweep(*args)
    assert f"{len(finished_before)} done" in result.stderr
    done = {p: p.stat().st_mtime_ns for p in tmp_path.glob("*/*/*/final_metrics.json")}
    assert len(done) == 3 and all(done[p] == t for p, t in finished_before.items())


def test_ray_engine_runs_two_seeds_on_a_local_instance(tmp_path):
    pytest.importorskip("ray")
    result = hel_sweep(
        "--config", SMOKE_SWEEP, f"sweep.out_dir={tmp_path}", "sweep.seeds=2", "sweep.explorers=[surprise_hel]",
        "sweep.engine=ray", *SHORT,
    )  # fmt: skip
    assert "engine ray" in result.stderr
    assert set(finals(tmp_path)) == {f"FourRooms-v0/surprise_hel/seed_{k}" for k in (0, 1)}
    # the same runs as the local engine would make: the same settings, so the same numbers
    local = tmp_path / "local"
    hel_sweep(
        "--config", SMOKE_SWEEP, f"sweep.out_dir={local}", "sweep.seeds=2", "sweep.explorers=[surprise_hel]", *SHORT
    )
    ray_final = finals(tmp_path)
    for name, metrics in finals(local).items():
        assert metrics == ray_final[name]


@pytest.mark.parametrize(
    ("override", "message"),
    [
        (
            "sweep.domains=[hel_torch/Nowhere-v0]",
            "hel-sweep: sweep.domains[0]: 'hel_torch/Nowhere-v0' is not a hel_torch world; use one of hel_torch/",
        ),
        ("sweep.domains=[CartPole-v1]", "hel-sweep: sweep.domains[0]: 'CartPole-v1' is not a hel_torch world"),
        ("sweep.explorers=[]", "hel-sweep: override: sweep.explorers must have at least 1 item(s), got []"),
        ("train.model.lr=.nan", "hel-sweep: override: train.model.lr must be a finite number, got nan"),
        ("train.env.map_file=/no/such/map.txt", "hel-sweep: /no/such/map.txt: cannot read map file"),
        ("train.replay.capacity=1000000000000", "hel-sweep: surprise_hel on FourRooms-v0 would need about 43.7 TiB"),
        (
            "sweep.explorers=[surprise,greedy]",
            "hel-sweep: override: sweep.explorers must be a list of items each one of",
        ),
        ("sweep.seeds=0", "hel-sweep: override: sweep.seeds must be >= 1, got 0"),
        ("train.agent=random", None),  # allowed: each run sets its own agent
        ("sweep.worker=2", "hel-sweep: override: unknown key 'sweep.worker' (did you mean 'sweep.workers'?)"),
    ],
)
def test_bad_sweep_config_is_one_line_and_exit_2(tmp_path, override, message):
    if message is None:
        config = load_config(SweepConfig, SMOKE_SWEEP, [override, f"sweep.out_dir={tmp_path}"])
        assert {run.config["agent"] for run in plan_runs(config)} == set(EXPLORER_NAMES)
        return
    result = hel_sweep("--config", SMOKE_SWEEP, f"sweep.out_dir={tmp_path}", override, check=False)
    assert result.returncode == 2
    assert result.stderr.startswith(message) and result.stderr.count("\n") == 1, result.stderr
    assert not list(tmp_path.iterdir()), "checked before the first run: nothing is written"


def test_a_malformed_map_is_refused_once_before_the_first_run(tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text("#####\n#S..#\n#..x#\n#####\n")
    out = tmp_path / "sweep"
    # the overrides before --config, too
    result = hel_sweep(f"train.env.map_file={bad}", "--config", SMOKE_SWEEP, f"sweep.out_dir={out}", check=False)
    assert result.returncode == 2
    assert result.stderr == "hel-sweep: bad.txt:3: unknown character 'x' at column 4\n"
    assert not out.exists()


def test_runs_on_a_map_file_are_named_after_the_map(tmp_path):
    room = tmp_path / "room5.txt"
    room.write_text("#######\n#S....#\n#.....#\n#...1.#\n#######\n\n1 goal g1\n")
    overrides = [f"train.env.map_file={room}", f"sweep.out_dir={tmp_path}", "sweep.domains=[hel_torch/FourRooms-v0]"]
    config = load_config(SweepConfig, SMOKE_SWEEP, overrides)
    check_sweep(config)
    assert {Path(run.run_dir).parent.parent.name for run in plan_runs(config)} == {"room5"}
    two = load_config(SweepConfig, SMOKE_SWEEP, [*overrides[:2], f"sweep.domains=[{', '.join(ENV_IDS)}]"])
    with pytest.raises(ConfigError, match=r"sweep.domains\[1\]: 'hel_torch/HouseholdExplore-20x20-v0' runs on"):
        check_sweep(two)


def test_a_ray_cluster_that_is_not_there_is_one_line(tmp_path):
    env = {key: value for key, value in os.environ.items() if key != "RAY_ADDRESS"}
    cmd = [sys.executable, "-m", "hel_torch.experiments.sweep", "--no-progress", "--config", str(SMOKE_SWEEP)]
    cmd += [f"sweep.out_dir={tmp_path}", "sweep.engine=ray", "sweep.ray_address=auto", "sweep.seeds=1"]
    result = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300, env=env)
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert result.stderr.splitlines()[-1] == (
        "hel-sweep: cannot start on the Ray cluster at sweep.ray_address='auto': Could not find any running Ray "
        "instance. Please specify the one to connect to by setting `--address` flag or `RAY_ADDRESS` environment "
        "variable."
    )


def test_a_directory_holding_other_settings_is_refused(tmp_path):
    tiny = [f"sweep.out_dir={tmp_path}", "sweep.seeds=1", "sweep.explorers=[random]", "train.run.total_steps=50"]
    tiny.append("train.eval.every=50")
    assert run_sweep(load_config(SweepConfig, SMOKE_SWEEP, tiny), progress=False) == {}
    (run,) = plan_runs(load_config(SweepConfig, SMOKE_SWEEP, [*tiny, "train.model.lr=0.5"]))
    with pytest.raises(SweepError, match=r"holds a run with other settings \(model.lr\)"):
        status(run)
    result = hel_sweep("--config", SMOKE_SWEEP, *tiny, "train.model.lr=0.5", check=False)
    assert result.returncode == 2 and result.stderr.count("\n") == 1 and "other settings (model.lr)" in result.stderr


def test_an_interrupted_sweep_says_so_in_one_line(monkeypatch, capsys):
    import hel_torch.experiments.sweep as sweep

    def interrupted(config, progress):
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep, "run_sweep", interrupted)
    assert sweep.main(["--config", "configs/smoke_sweep.yaml"]) == 130
    err = capsys.readouterr().err.strip()
    assert err.startswith("hel-sweep: interrupted after") and err.endswith("the same command resumes")
    assert "Traceback" not in err


# -- nothing lost, nothing silently wrong -------------------------------------------------------------------------

TINY = ["sweep.seeds=1", "sweep.explorers=[random]", "train.run.total_steps=50", "train.eval.every=50"]
TINY_RUN = Path("FourRooms-v0") / "random" / "seed_0"


def tiny_sweep(out_dir: Path | str, *overrides: str) -> SweepConfig:
    return load_config(SweepConfig, SMOKE_SWEEP, [f"sweep.out_dir={out_dir}", *TINY, *overrides])


def test_a_sweep_reached_by_another_path_or_moved_resumes(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert run_sweep(tiny_sweep("sweep"), progress=False) == {}
    (run,) = plan_runs(tiny_sweep(tmp_path / "sweep"))  # absolute instead of relative
    assert status(run) == "done"
    (tmp_path / "sweep").rename(tmp_path / "moved")
    (run,) = plan_runs(tiny_sweep(tmp_path / "moved"))
    assert status(run) == "done"


@pytest.mark.parametrize("keep", [True, False])
def test_a_sweep_whose_checkpoints_cannot_fit_on_the_disk_is_refused_before_any_run(tmp_path, monkeypatch, keep):
    """Four runs of one explorer in batches of two on one worker: two checkpoints are written at once (each beside
    the run's last one until it replaces it), and with run.keep_checkpoint all four stay. The disk offers a little
    less than that (shutil.disk_usage patched): the sweep refuses in one line, saying what would fit, and leaves
    no run directory; a little more, and it runs."""
    config = tiny_sweep(
        tmp_path, "sweep.seeds=4", "sweep.batch=2", "sweep.workers=1", f"train.run.keep_checkpoint={keep}"
    )
    (run, *_) = plan_runs(config)
    train = from_dict(TrainConfig, run.config)
    each = preflight.checkpoint_bytes(train, env_world(run.domain, train.env.map_file, slip=train.env.slip))
    need = (4 + 2) * each if keep else 2 * 2 * each
    real = shutil.disk_usage

    def free(space):
        monkeypatch.setattr(preflight.shutil, "disk_usage", lambda path: real(path)._replace(free=int(space)))

    free(need - 1)
    with pytest.raises(ConfigError) as refused:
        run_sweep(config, progress=False)
    message = str(refused.value)
    assert message.startswith(
        "the checkpoints of the 4 runs left (2 at once" if keep else "the checkpoints of the 4 runs left (2 at once)"
    )
    assert "\n" not in message and f"on {tmp_path}" in message and "lower sweep.batch or sweep.workers" in message
    assert ("train.run.keep_checkpoint=false" in message) == keep
    assert not (tmp_path / TINY_RUN.parts[0]).exists()
    free(need + 1)
    assert run_sweep(config, progress=False) == {}
    assert len(list(tmp_path.glob("*/*/*/final_metrics.json"))) == 4


def test_a_map_edited_in_place_is_another_experiment(tmp_path):
    """Runs are compared by their map's content: the same file edited is refused, the same map elsewhere is not."""
    map_file = tmp_path / "rooms.txt"
    map_file.write_text((ROOT / "hel_torch" / "envs" / "maps" / "fourrooms.txt").read_text())
    out = tmp_path / "sweep"
    assert run_sweep(tiny_sweep(out, f"train.env.map_file={map_file}"), progress=False) == {}
    copy = tmp_path / "copy" / "rooms.txt"
    copy.parent.mkdir()
    shutil.copy(map_file, copy)
    (run,) = plan_runs(tiny_sweep(out, f"train.env.map_file={copy}"))
    assert status(run) == "done"
    map_file.write_text(map_file.read_text().replace("#S....#", "#.S...#"))  # the start moved one cell
    (run,) = plan_runs(tiny_sweep(out, f"train.env.map_file={map_file}"))
    with pytest.raises(SweepError, match=r"holds a run with other settings \(the map's content, map.sha256\)"):
        status(run)


def test_an_empty_final_metrics_is_not_a_finished_run(tmp_path):
    """A final_metrics.json left empty (a full disk, with an older version) is resumed from the run's last
    checkpoint, to the same numbers, instead of counting as done and crashing every later sweep."""
    assert run_sweep(tiny_sweep(tmp_path), progress=False) == {}
    final = tmp_path / TINY_RUN / "final_metrics.json"
    expected = json.loads(final.read_text())
    final.write_bytes(b"")
    result = hel_sweep("--config", SMOKE_SWEEP, f"sweep.out_dir={tmp_path}", *TINY)
    assert "0 done, 1 to resume, 0 new" in result.stderr and "Traceback" not in result.stderr
    assert json.loads(final.read_text()) == expected


def test_a_damaged_checkpoint_stops_the_sweep_in_one_line(tmp_path):
    assert run_sweep(tiny_sweep(tmp_path), progress=False) == {}
    run = tmp_path / TINY_RUN
    (run / "final_metrics.json").unlink()
    checkpoint = run / "checkpoint.pt"
    checkpoint.write_bytes(checkpoint.read_bytes()[:-100])
    result = hel_sweep("--config", SMOKE_SWEEP, f"sweep.out_dir={tmp_path}", *TINY, check=False)
    assert result.returncode == 2 and result.stderr.count("\n") == 1, result.stderr
    assert result.stderr.startswith(f"hel-sweep: {checkpoint}: damaged")


def test_a_sweep_is_refused_on_a_directory_another_sweep_holds(tmp_path):
    lock = FileLock(tmp_path / "sweep.lock")
    with lock.acquire(timeout=0):
        result = hel_sweep("--config", SMOKE_SWEEP, f"sweep.out_dir={tmp_path}", *TINY, check=False)
    assert result.returncode == 2 and result.stderr.count("\n") == 1, result.stderr
    assert result.stderr.startswith(f"hel-sweep: {tmp_path}: another hel-sweep is running on this directory")
    assert not (tmp_path / TINY_RUN).exists()
    hel_sweep("--config", SMOKE_SWEEP, f"sweep.out_dir={tmp_path}", *TINY)  # the lock released: it runs


def test_kill_9_of_a_sweep_ends_its_workers_and_frees_its_directory(tmp_path):
    """A second sweep on the directory of a running one is refused; SIGKILL of the running one (its process only,
    not its group) ends its workers too, and the directory can be swept again."""
    psutil = pytest.importorskip("psutil")
    args = ["--config", SMOKE_SWEEP, f"sweep.out_dir={tmp_path}", "sweep.seeds=2", "sweep.explorers=[surprise]"]
    args += ["sweep.workers=2", "train.run.total_steps=1000000", "train.eval.images=false"]
    cmd = [sys.executable, "-m", "hel_torch.experiments.sweep", "--no-progress", *args]
    process = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    started = [tmp_path / "FourRooms-v0" / "surprise" / f"seed_{k}" / "config.yaml" for k in (0, 1)]
    descendants = []
    try:
        deadline = time.monotonic() + 120
        while not all(p.exists() for p in started) and time.monotonic() < deadline and process.poll() is None:
            time.sleep(0.1)
        descendants = psutil.Process(process.pid).children(recursive=True)
        assert all(p.exists() for p in started), "the workers did not start their runs"
        assert len(descendants) >= 2
        second = hel_sweep(*args, check=False)
        assert second.returncode == 2 and "another hel-sweep is running on this directory" in second.stderr
        os.kill(process.pid, signal.SIGKILL)
        process.wait()
        _, alive = psutil.wait_procs(descendants, timeout=60)
        assert not alive, f"still running after the sweep was killed: {[p.cmdline() for p in alive]}"
        with FileLock(tmp_path / "sweep.lock").acquire(timeout=0):
            pass
    finally:  # nothing left running, whatever failed
        for leftover in [process, *descendants]:
            with contextlib.suppress(psutil.Error, OSError):
                psutil.Process(leftover.pid).kill()


def test_an_out_dir_that_cannot_be_written_is_one_line(tmp_path):
    (tmp_path / "file").write_text("")
    out_dir = tmp_path / "file" / "sweep"
    result = hel_sweep("--config", SMOKE_SWEEP, f"sweep.out_dir={out_dir}", *TINY, check=False)
    assert result.returncode == 2 and result.stderr.count("\n") == 1, result.stderr
    assert result.stderr.strip() == f"hel-sweep: cannot write in {out_dir}: {os.strerror(errno.ENOTDIR)}"
