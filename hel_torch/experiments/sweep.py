"""``hel-sweep``: explorers × seeds × domains from one config, in parallel, resumable.

    hel-sweep --config configs/paper_10x10.yaml
    hel-sweep --config configs/paper_10x10.yaml sweep.seeds=10 sweep.workers=2 train.run.total_steps=5000

The config has two sections: ``sweep`` (what to run and where, :class:`SweepSpec`) and ``train``
(the :class:`~hel_torch.config.TrainConfig` every run shares; each run sets its own ``agent``,
``seed`` and ``env.id``). Run ``k`` of explorer ``e`` on domain ``d`` lives in
``<out_dir>/<d>/<e>/seed_<k>/``, an ordinary ``hel-train`` run directory. A run with
``final_metrics.json`` is done and skipped; one with a checkpoint is resumed from it; so a killed
sweep started again redoes only what was lost. Runs are compared by their settings and their map's
content, not by paths: a sweep reached by another path, or moved, resumes. A sweep holds a lock on
its directory (``sweep.lock``): a second ``hel-sweep`` on it is refused instead of running the same
runs at once.

Batches (``sweep.batch`` = B > 1, the batched engine): up to B runs of one explorer on one domain
step together as one :class:`~hel_torch.explorers.population.Population`, one task in one process, each
still writing its own run directory; their numbers are those of the runs on their own (bitwise:
tests/test_population.py). A killed batch resumes from its members' checkpoints; members whose last
checkpoints are of different steps go on as separate batches.

Engines: ``local`` runs ``workers`` processes on this machine, one torch thread each, with one
progress bar over the steps of the whole sweep (each worker ends when the sweep's process dies,
``kill -9`` included); ``ray`` submits each batch as a one-CPU task to a
Ray cluster (``ray_address``; none starts a local instance with ``workers`` CPUs). Ray is an
optional extra: ``pip install 'hel_torch[ray]'``.
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing
import os
import queue
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import yaml
from filelock import FileLock, Timeout
from tqdm import tqdm

from hel_torch.config import EXPLORER_NAMES, Explorer, TrainConfig
from hel_torch.configtools import ConfigError, field_range, from_dict, load_config, to_dict
from hel_torch.envs import MapError, World, env_world, world_name
from hel_torch.experiments.runfiles import (
    CHECKPOINT,
    CONFIG,
    MAP_DIGEST,
    RunFileError,
    atomic_write_text,
    read_checked,
    read_final_metrics,
    read_map_digest,
)

SWEEP_FILE = "sweep.yaml"
LOCK_FILE = "sweep.lock"
# Settings that say where a run is, not what it is: the same sweep reached by another path (absolute instead of
# relative, or moved) holds the same runs. The map is compared by its content (map.sha256) instead of its path.
LOCATION_KEYS = ("run.out_dir", "env.map_file")


@dataclass
class SweepSpec:
    explorers: list[Explorer] = field_range(
        EXPLORER_NAMES, min_items=1, help="explorers to run, each with the same budget and shared settings"
    )
    domains: list[str] = field_range(["hel_torch/HouseholdExplore-10x10-v0"], min_items=1, help="env ids to run on")
    seeds: int = field_range(100, ge=1, help="runs per explorer and domain: seeds first_seed .. first_seed+seeds-1")
    first_seed: int = field_range(0, ge=0)
    workers: int = field_range(2, ge=1, help="runs at once (local), or CPUs of a local Ray instance")
    engine: Literal["local", "ray"] = field_range("local", help="local processes, or tasks on a Ray cluster")
    batch: int = field_range(
        1,
        ge=1,
        help="the batched engine: up to this many runs of one explorer on one domain step together as one "
        "population (one task, one process), each with its own run directory; 1: every run on its own",
    )
    ray_address: str | None = field_range(None, help="Ray cluster to submit to; null starts a local instance")
    out_dir: str = field_range("runs/sweep", help="root of the sweep's run directories")


@dataclass
class SweepConfig:
    sweep: SweepSpec = field(default_factory=SweepSpec)
    train: TrainConfig = field(default_factory=TrainConfig)


class SweepError(RuntimeError):
    """A sweep that cannot go on as asked; the message is one line."""


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: where it lives and its resolved config (plain data, to send to a worker)."""

    domain: str
    explorer: str
    seed: int
    run_dir: str
    config: dict

    @property
    def name(self) -> str:
        return str(Path(self.run_dir).relative_to(Path(self.run_dir).parents[2]))


def plan_runs(config: SweepConfig) -> list[RunSpec]:
    """Every run of the sweep, domain-major, then seed, then explorer: a sweep stopped early has
    the same seeds of every explorer."""
    spec, base = config.sweep, config.train
    runs = []
    for domain in spec.domains:
        for seed in range(spec.first_seed, spec.first_seed + spec.seeds):
            for explorer in spec.explorers:
                run_dir = Path(spec.out_dir) / world_name(domain, base.env.map_file) / explorer / f"seed_{seed}"
                run = dataclasses.replace(
                    base,
                    agent=explorer,
                    seed=seed,
                    env=dataclasses.replace(base.env, id=domain),
                    run=dataclasses.replace(base.run, out_dir=str(run_dir.parent), progress=False, threads=1),
                )
                runs.append(RunSpec(domain, explorer, seed, str(run_dir), to_dict(run)))
    return runs


def status(run: RunSpec) -> Literal["done", "partial", "new"]:
    """``done`` (final metrics written), ``partial`` (started, resumable) or ``new``.

    Refuses, in one line, a directory that holds a run of other settings or on another map (which would mix two
    experiments), and a run whose config or checkpoint is damaged (which would resume from wrong numbers).
    """
    from hel_torch.experiments.train import map_digest

    run_dir = Path(run.run_dir)
    config_path = run_dir / CONFIG
    if not config_path.is_file():
        return "new"
    try:
        existing = yaml.safe_load(config_path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise SweepError(f"{config_path}: cannot read ({reason}); remove {run_dir} to run it again") from None
    if not isinstance(existing, dict):
        raise SweepError(f"{config_path}: not a run's config; remove {run_dir} to run it again")
    recorded_map = read_map_digest(run_dir)
    # Runs from before map.sha256 was written can only be compared by their map's path.
    ignored = LOCATION_KEYS if recorded_map is not None else ("run.out_dir",)
    changed = sorted(d for d in _differences(existing, run.config) if d not in ignored)
    if recorded_map is not None and recorded_map != map_digest(run.config["env"]["id"], run.config["env"]["map_file"]):
        changed.append(f"the map's content, {MAP_DIGEST}")
    if changed:
        raise SweepError(
            f"{run_dir} holds a run with other settings ({', '.join(changed[:3])}); "
            "use another sweep.out_dir or remove it"
        )
    if read_final_metrics(run_dir) is not None:
        return "done"
    if (run_dir / CHECKPOINT).exists():
        try:
            read_checked(run_dir / CHECKPOINT)
        except RunFileError as err:
            raise SweepError(str(err)) from None
    return "partial"


def _differences(a: object, b: object, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        keys = set(a) | set(b)
        return [d for k in keys for d in _differences(a.get(k), b.get(k), f"{prefix}{k}.")]
    return [] if a == b else [prefix.rstrip(".")]


def batches(runs: list[RunSpec], size: int) -> list[list[RunSpec]]:
    """``runs`` in batches of at most ``size`` runs of one explorer on one domain: the first batch of every
    explorer, then the second of every explorer, ..., so that a sweep stopped early has the same seeds of
    every explorer, as it does run by run."""
    groups: dict[tuple[str, str], list[RunSpec]] = {}
    for run in runs:
        groups.setdefault((run.domain, run.explorer), []).append(run)
    chunks = [[group[i : i + size] for i in range(0, len(group), size)] for group in groups.values()]
    return [chunk[k] for k in range(max(map(len, chunks), default=0)) for chunk in chunks if k < len(chunk)]


def execute(runs: list[RunSpec], report: Callable[[str, int, int], None] | None = None) -> list[dict]:
    """Run (or finish) a batch of runs of one explorer on one domain in this process, as one
    population (:func:`~hel_torch.experiments.train.open_runs`); returns their final metrics.

    ``report(name, start_step, step)`` is called after each evaluation of each run.
    """
    from hel_torch.experiments.train import open_runs, train_together

    finals: dict[str, dict] = {}
    todo = []
    for run in runs:
        final = read_final_metrics(Path(run.run_dir))
        if final is None:
            todo.append(run)
        else:
            finals[run.run_dir] = final
    # The sweep's settings as they are now: the same as each run's own (status checked), with paths that hold here.
    configs = [from_dict(TrainConfig, run.config, source=str(Path(run.run_dir) / CONFIG)) for run in todo]
    by_dir = {run.run_dir: run for run in todo}
    for trainers in open_runs(configs, [Path(run.run_dir) for run in todo]) if todo else []:
        start = trainers[0].step
        on_eval = (
            None if report is None else (lambda t, step, start=start: report(by_dir[str(t.run_dir)].name, start, step))
        )
        for trainer, final in zip(trainers, train_together(trainers, on_eval)):
            finals[str(trainer.run_dir)] = final
    return [finals[run.run_dir] for run in runs]


_messages: multiprocessing.Queue | None = None  # in a local worker: where its progress goes


def _start_worker(messages: multiprocessing.Queue, parent: int) -> None:
    """A local worker's start: where to send progress, and a watchdog that ends the worker once the sweep's
    process is gone (``kill -9`` gives it no chance to stop its workers, which would run on for hours)."""
    global _messages
    _messages = messages
    threading.Thread(target=_exit_with_parent, args=(parent,), daemon=True, name="exit-with-parent").start()


def _exit_with_parent(parent: int) -> None:
    while os.getppid() == parent:  # an orphan is adopted by another process
        time.sleep(0.5)
    os._exit(1)  # the run's files are written atomically: it resumes from its last checkpoint


def _execute_reporting(runs: list[RunSpec]) -> list[dict]:
    """The local worker: :func:`execute`, with its progress sent to the parent's queue."""
    return execute(runs, lambda *event: _messages.put(event))


class Progress:
    """One bar over the environment steps of the whole sweep (finished runs count in full)."""

    def __init__(self, runs: list[RunSpec], done: int, enabled: bool):
        self.per_run = runs[0].config["run"]["total_steps"] if runs else 0
        self.total = len(runs)
        self.bar = tqdm(
            total=self.per_run * len(runs),
            initial=self.per_run * done,
            unit="step",
            disable=not enabled,
            dynamic_ncols=True,
            mininterval=1.0,
        )
        self.finished, self.failed = done, 0
        self.at: dict[str, int] = {}
        self._postfix()

    def step(self, name: str, start: int, step: int) -> None:
        if name not in self.at:  # a resumed run counts the steps its checkpoint had already done
            self.bar.update(start)
        self.bar.update(step - self.at.get(name, start))
        self.at[name] = step

    def run_ended(self, name: str, ok: bool) -> None:
        self.bar.update(self.per_run - self.at.pop(name, 0) if ok else 0)
        self.finished += ok
        self.failed += not ok
        self._postfix()

    def _postfix(self) -> None:
        self.bar.set_postfix_str(
            f"runs {self.finished}/{self.total}" + (f", {self.failed} failed" if self.failed else "")
        )

    def close(self) -> None:
        self.bar.close()


def run_local(work: list[list[RunSpec]], workers: int, progress: Progress) -> dict[str, str]:
    """Runs the batches of ``work`` on ``workers`` processes (spawned: a clean torch in each); returns failures."""
    os.environ["OMP_NUM_THREADS"] = "1"  # inherited by the workers before they import torch
    context = multiprocessing.get_context("spawn")
    failures: dict[str, str] = {}
    messages = context.Queue()  # handed to each worker as it starts (a queue cannot travel with a task)
    pool = ProcessPoolExecutor(workers, mp_context=context, initializer=_start_worker, initargs=(messages, os.getpid()))
    with pool:
        stop = threading.Event()

        def listen() -> None:
            while not stop.is_set():
                try:
                    progress.step(*messages.get(timeout=0.2))
                except queue.Empty:
                    pass

        listener = threading.Thread(target=listen, daemon=True)
        listener.start()
        pending = {pool.submit(_execute_reporting, batch): batch for batch in work}
        try:
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in finished:
                    batch = pending.pop(future)
                    error = future.exception()
                    for run in batch:
                        if error is not None:
                            failures[run.run_dir] = f"{type(error).__name__}: {error}"
                        progress.run_ended(run.name, error is None)
        except KeyboardInterrupt:
            for future in pending:
                future.cancel()
            raise
        finally:
            stop.set()
            listener.join()
    return failures


def run_ray(work: list[list[RunSpec]], address: str | None, workers: int, progress: Progress) -> dict[str, str]:
    """Submits each batch of ``work`` as a one-CPU Ray task; progress advances as batches finish."""
    try:
        import ray
    except ImportError as err:
        raise SweepError("sweep.engine=ray needs Ray: pip install 'hel_torch[ray]'") from err
    started_here = not ray.is_initialized()
    if started_here:
        local = {} if address else {"num_cpus": workers, "include_dashboard": False}
        try:
            ray.init(address=address, log_to_driver=False, runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}}, **local)
        except Exception as err:  # Ray's own errors span many lines and kinds; what matters is that it did not start
            problem = " ".join(str(err).split()) or type(err).__name__
            where = f"the Ray cluster at sweep.ray_address={address!r}" if address else "a local Ray instance"
            raise SweepError(f"cannot start on {where}: {problem}") from err
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(execute)
        pending = {task.remote(batch): batch for batch in work}
        failures: dict[str, str] = {}
        while pending:
            finished, _ = ray.wait(list(pending), num_returns=1)
            for ref in finished:
                batch = pending.pop(ref)
                try:
                    ray.get(ref)
                    error = None
                except Exception as err:  # a failed batch is reported, the others go on
                    error = f"{type(err).__name__}: {err}".splitlines()[0]
                for run in batch:
                    if error is not None:
                        failures[run.run_dir] = error
                    progress.run_ended(run.name, error is None)
        return failures
    finally:
        if started_here:
            ray.shutdown()


def summary(runs: list[RunSpec]) -> str:
    """Final visited states and model accuracy per domain and explorer (mean ± sd over seeds)."""
    lines = []
    groups: dict[tuple[str, str], list[dict]] = {}
    for run in runs:
        final = read_final_metrics(run.run_dir)
        if final is not None:
            domain = world_name(run.domain, run.config["env"]["map_file"])
            groups.setdefault((domain, run.explorer), []).append(final)
    for (domain, explorer), finals in groups.items():
        visited = np.array([m["explore/visited_states"] for m in finals])
        accuracy = np.array([m["model/accuracy"] for m in finals])
        lines.append(
            f"  {domain} {explorer:>12}: {len(finals)} runs, visited {visited.mean():.1f} ± "
            f"{visited.std():.1f}, accuracy {accuracy.mean():.3f} ± {accuracy.std():.3f}"
        )
    return "\n".join(lines)


def run_sweep(config: SweepConfig, progress: bool = True) -> dict[str, str]:
    """Run every unfinished run of the sweep; returns the failures (run dir -> error).

    Holds the lock of ``sweep.out_dir`` throughout; SweepError if another process holds it.
    """
    out = Path(config.sweep.out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        lock = FileLock(out / LOCK_FILE)
        lock.acquire(timeout=0)
    except Timeout:
        raise SweepError(
            f"{out}: another hel-sweep is running on this directory (it holds {out / LOCK_FILE}); "
            "wait for it to end, or use another sweep.out_dir"
        ) from None
    except OSError as err:
        raise SweepError(f"cannot write in {out}: {err.strerror or err}") from None
    try:
        return _run_locked(config, out, progress)
    finally:
        lock.release()


def _run_locked(config: SweepConfig, out: Path, progress: bool) -> dict[str, str]:
    runs = plan_runs(config)
    states = [status(run) for run in runs]
    todo = [run for run, state in zip(runs, states) if state != "done"]
    check_checkpoint_space(config, todo, out)
    try:
        atomic_write_text(out / SWEEP_FILE, yaml.safe_dump(to_dict(config), sort_keys=False))
    except RunFileError as err:
        raise SweepError(str(err)) from None
    print(
        f"hel-sweep: {len(runs)} runs in {out}: {states.count('done')} done, {states.count('partial')} to resume, "
        f"{states.count('new')} new; engine {config.sweep.engine}, {config.sweep.workers} workers"
        + (f", batches of up to {config.sweep.batch} runs" if config.sweep.batch > 1 else ""),
        file=sys.stderr,
    )
    bar = Progress(runs, len(runs) - len(todo), progress)
    work = batches(todo, config.sweep.batch)
    try:
        if config.sweep.engine == "ray":
            failures = run_ray(work, config.sweep.ray_address, config.sweep.workers, bar)
        else:
            failures = run_local(work, config.sweep.workers, bar)
    finally:
        bar.close()
    return failures


def check_checkpoint_space(config: SweepConfig, todo: list[RunSpec], out: Path) -> None:
    """Refuse (ConfigError, one line) to start runs whose checkpoints cannot fit on the disk of ``out``: each run of
    a batch writes its checkpoint beside its last one until the new one replaces it, the batches of all workers at
    once, and with ``run.keep_checkpoint`` every finished run keeps its own. Without this check a full disk stopped
    a household 20x20 batch of 10 at its checkpoint, and the batch had to start over (session 16)."""
    from hel_torch.experiments.preflight import check_disk, checkpoint_bytes

    if not todo:
        return
    worlds: dict[str, World] = {}
    sizes: dict[tuple[str, str], float] = {}
    for run in todo:
        if (run.domain, run.explorer) not in sizes:
            train = from_dict(TrainConfig, run.config)
            if run.domain not in worlds:
                worlds[run.domain] = env_world(run.domain, train.env.map_file, slip=train.env.slip)
            sizes[run.domain, run.explorer] = checkpoint_bytes(train, worlds[run.domain])
    each = [sizes[run.domain, run.explorer] for run in todo]
    at_once = min(len(todo), config.sweep.workers * config.sweep.batch)
    keep = config.train.run.keep_checkpoint
    need = sum(each) + at_once * max(each) if keep else 2 * at_once * max(each)
    kept = ", each kept once its run ends" if keep else ""
    check_disk(
        need,
        out,
        f"the checkpoints of the {len(todo)} runs left ({at_once} at once{kept})",
        "free space there, lower sweep.batch or sweep.workers"
        + (", or set train.run.keep_checkpoint=false" if keep else ""),
    )


def check_sweep(config: SweepConfig) -> None:
    """What would make every run fail, checked once before the first: an env id that is not a hel_torch world, a
    map file that is missing or malformed, runs that cannot fit in memory side by side, two domains on one world."""
    from hel_torch.experiments.preflight import check_env_id, check_fits

    spec, base = config.sweep, config.train
    # Local runs go `workers` at a time on this machine; a Ray cluster given by address has its own memory.
    at_once = min(spec.workers, spec.seeds * len(spec.explorers))
    names: dict[str, str] = {}
    for index, domain in enumerate(spec.domains):
        check_env_id(domain, f"sweep.domains[{index}]")
        name = world_name(domain, base.env.map_file)
        if name in names:
            raise ConfigError(f"sweep.domains[{index}]: {domain!r} runs on the same world as {names[name]!r} ({name})")
        names[name] = domain
        world = env_world(domain, base.env.map_file, slip=base.env.slip)
        if spec.engine == "local" or spec.ray_address is None:
            for explorer in spec.explorers:
                members = min(spec.batch, spec.seeds)  # a batch holds its runs' memory at once
                check_fits(dataclasses.replace(base, agent=explorer), world, at_once, f"{explorer} on {name}", members)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="hel-sweep", description="Explorers x seeds x domains, resumable.")
    parser.add_argument("--config", type=Path, help="YAML sweep config with sections sweep and train")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (e.g. in logs)")
    parser.add_argument(
        "overrides", nargs="*", metavar="KEY=VALUE", help="e.g. sweep.seeds=10 train.run.total_steps=5000"
    )
    args = parser.parse_intermixed_args(argv)  # overrides may come before --config, too
    clock = time.perf_counter()
    try:
        config = load_config(SweepConfig, args.config, args.overrides)
        check_sweep(config)
        failures = run_sweep(config, progress=not args.no_progress)
    except (ConfigError, MapError, SweepError) as err:
        print(f"hel-sweep: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        minutes = (time.perf_counter() - clock) / 60
        print(f"\nhel-sweep: interrupted after {minutes:.1f} min; the same command resumes", file=sys.stderr)
        return 130
    minutes = (time.perf_counter() - clock) / 60
    print(f"hel-sweep: finished in {minutes:.1f} min\n{summary(plan_runs(config))}", file=sys.stderr)
    for run_dir, error in failures.items():
        print(f"hel-sweep: FAILED {run_dir}: {error}", file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
