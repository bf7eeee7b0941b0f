"""hel-sweep: every explorer runs, a killed sweep resumes without redoing finished runs, Ray, bad input."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hel_torch.configtools import ConfigError, load_config
from hel_torch.envs import ENV_IDS
from hel_torch.sweep import EXPLORER_NAMES, SweepConfig, SweepError, check_sweep, plan_runs, run_sweep, status

ROOT = Path(__file__).resolve().parents[1]
SMOKE_SWEEP = ROOT / "configs" / "smoke_sweep.yaml"
# 400 steps, option updates and evaluations every 200: short, and every explorer still learns options.
SHORT = ["train.run.total_steps=400", "train.options.every=200", "train.eval.images=false"]


def hel_sweep(*args, check=True):
    cmd = [sys.executable, "-m", "hel_torch.sweep", "--no-progress", *map(str, args)]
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
    assert options["surprise"] is None and all(options[e] >= 1 for e in ("surprise_hel", "ex2", "count", "random"))
    assert "hel-sweep: 5 runs in" in result.stderr and "0 done, 0 to resume, 5 new" in result.stderr
    assert "FourRooms-v0 surprise_hel: 1 runs" in result.stderr
    assert (out / "sweep.yaml").is_file()


def test_finished_sweep_is_skipped(smoke_sweep):
    out, _ = smoke_sweep
    before = {p: p.stat().st_mtime_ns for p in out.glob("*/*/*/final_metrics.json")}
    result = hel_sweep("--config", SMOKE_SWEEP, f"sweep.out_dir={out}", "sweep.seeds=1", *SHORT)
    assert "5 runs in" in result.stderr and "5 done, 0 to resume, 0 new" in result.stderr
    assert {p: p.stat().st_mtime_ns for p in out.glob("*/*/*/final_metrics.json")} == before


def test_killed_sweep_resumes_without_redoing_finished_runs(tmp_path):
    args = ["--config", SMOKE_SWEEP, f"sweep.out_dir={tmp_path}", "sweep.seeds=3", "sweep.workers=1"]
    args += ["sweep.explorers=[surprise]", "train.run.total_steps=2000", "train.run.checkpoint_every=500"]
    args.append("train.eval.images=false")
    cmd = [sys.executable, "-m", "hel_torch.sweep", "--no-progress", *args]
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
    cmd = [sys.executable, "-m", "hel_torch.sweep", "--no-progress", "--config", str(SMOKE_SWEEP)]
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
    import hel_torch.sweep as sweep

    def interrupted(config, progress):
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep, "run_sweep", interrupted)
    assert sweep.main(["--config", "configs/smoke_sweep.yaml"]) == 130
    err = capsys.readouterr().err.strip()
    assert err.startswith("hel-sweep: interrupted after") and err.endswith("the same command resumes")
    assert "Traceback" not in err
