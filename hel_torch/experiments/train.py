"""``hel-train``: one exploration run, logged to TensorBoard, checkpointed, resumable.

    hel-train --config configs/household_10x10.yaml seed=3 model.features=compact
    hel-train --resume runs/HouseholdExplore-10x10-v0__surprise__3__1765530000

Writes ``runs/<world>__<agent>__<seed>__<time>/`` (the world: the env id without its namespace,
or the map file's stem): TensorBoard events, ``config.yaml`` (the resolved config), ``map.sha256``
(the map's content), ``platform.json`` (library versions and CPU kernels, :func:`run_platform`),
``checkpoint.pt`` (every ``run.checkpoint_every`` steps, with its checksum) and,
when the run ends, ``final_metrics.json``; every one of them atomically (:mod:`hel_torch.experiments.runfiles`).
A bad config, override or map, a damaged checkpoint or an output directory that is full or not
writable is one line on stderr and exit code 2, and so are an env id that is not a hel_torch world, a
run that would not fit in memory (:mod:`hel_torch.experiments.preflight`) and a metric that turns NaN or infinite
(at that evaluation). ``--resume`` of a finished run says so and leaves it untouched (exit code 0:
the run is complete, as asked).
"""

from __future__ import annotations

import argparse
import io
import json
import math
import platform
import shutil
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import yaml
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams
from tqdm import tqdm

import hel_torch  # noqa: F401  (registers the environments)
from hel_torch.config import TrainConfig
from hel_torch.configtools import ConfigError, load_config, to_dict, to_flat_dict
from hel_torch.envs import BUILTIN_MAPS, ENV_IDS, MapError, world_name
from hel_torch.envs.gridmap import builtin_map_path
from hel_torch.envs.render import draw_policy, draw_world
from hel_torch.experiments.preflight import check_env_id, check_fits
from hel_torch.experiments.runfiles import (
    CHECKPOINT,
    CONFIG,
    FINAL_METRICS,
    MAP_DIGEST,
    PLATFORM,
    RunFileError,
    atomic_write_text,
    file_digest,
    read_checked,
    read_final_metrics,
    read_map_digest,
    read_platform,
    write_checked,
)
from hel_torch.explorers.agent import ExplorationAgent
from hel_torch.explorers.population import Population
from hel_torch.learning.evaluation import ModelEvaluator

EVENTS_GLOB = "events.out.tfevents.*"


def make_env(config: TrainConfig) -> gym.Env:
    check_env_id(config.env.id)
    kwargs = {"slip": config.env.slip}
    if config.env.map_file is not None:
        kwargs["map_file"] = config.env.map_file
    return gym.make(config.env.id, **kwargs)


def map_digest(env_id: str, map_file: str | None) -> str | None:
    """The sha256 of the map file the run explores (its own ``env.map_file``, or the env id's built-in map).

    Runs are compared by it, not by the map's path: a map edited in place is another experiment, and the same map
    reached by another path is the same one. None for an env that is not built from one of our map files.
    """
    if map_file is None:
        map_file = ENV_IDS.get(env_id, (None, None))[1]
        if map_file is None:
            return None
    path = builtin_map_path(map_file) if map_file in BUILTIN_MAPS else Path(map_file)
    try:
        return file_digest(path)
    except OSError as err:
        raise MapError(f"{path}: cannot read map file ({err.strerror or err})") from None


def run_platform() -> dict[str, str]:
    """What a run's numbers depend on besides its config and the code: a run is the same to the bit on the same
    platform only. The CPU kernels matter most: torch picks them by the instruction set it finds (``cpu_capability``;
    ``ATEN_CPU_CAPABILITY`` sets it), and their float sums differ, so two machines part after some thousand steps
    (the default run, household 10x10, 50k steps: KL 0.6026 with AVX2 kernels, 0.5965 with the default ones, on
    one machine)."""
    cpu = ""
    try:
        cpu = next(
            (line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
             if line.startswith("model name")),
            "",
        )  # fmt: skip
    except OSError:
        pass
    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "gymnasium": gym.__version__,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "cpu": cpu or platform.processor() or platform.machine(),
    }


def platform_changes(run_dir: Path, now: dict[str, str] | None = None) -> str | None:
    """What differs between the platform ``run_dir`` started on and this one (``now``, :func:`run_platform` if
    None), as ``a → b, ...``; None if nothing does, or the run has no record of it."""
    recorded, now = read_platform(run_dir), run_platform() if now is None else now
    if recorded is None:
        return None
    changed = [f"{key} {recorded.get(key)} → {value}" for key, value in now.items() if recorded.get(key) != value]
    return ", ".join(changed) or None


def warn_if_platform_changed(run_dirs: list[Path], program: str = "hel-train") -> None:
    """One line on stderr when runs resume from a checkpoint on another platform than they started on: the run goes
    on, but its steps from the checkpoint on are not the bit-identical continuation of the ones before."""
    now = run_platform()
    changed = [(run_dir, change) for run_dir in run_dirs if (change := platform_changes(run_dir, now)) is not None]
    if changed:
        first, change = changed[0]
        more = f" (and {len(changed) - 1} more runs)" if len(changed) > 1 else ""
        print(
            f"{program}: warning: {first}{more} resumes on another platform than it started on ({change}); "
            "it goes on, but not as the bit-identical continuation of its first steps",
            file=sys.stderr,
        )


def write_run_files(run_dir: Path, config: TrainConfig) -> None:
    """``map.sha256`` and ``platform.json``, then ``config.yaml``, the file that makes ``run_dir`` a run (so it
    comes last)."""
    digest = map_digest(config.env.id, config.env.map_file)
    if digest is not None:
        atomic_write_text(run_dir / MAP_DIGEST, digest + "\n")
    atomic_write_text(run_dir / PLATFORM, json.dumps(run_platform(), indent=1) + "\n")
    atomic_write_text(run_dir / CONFIG, yaml.safe_dump(to_dict(config), sort_keys=False))


def new_run_dir(config: TrainConfig) -> Path:
    """A fresh directory ``<world>__<agent>__<seed>__<time>``; never one that exists already."""
    name = f"{world_name(config.env.id, config.env.map_file)}__{config.agent}__{config.seed}__{int(time.time())}"
    return fresh_directory(Path(config.run.out_dir) / name)


def fresh_directory(base: Path) -> Path:
    """Create ``base``, or ``base_1``, ``base_2``, ... if it exists; never reuses a directory."""
    base.parent.mkdir(parents=True, exist_ok=True)
    for suffix in range(1000):
        path = base.with_name(base.name + (f"_{suffix}" if suffix else ""))
        try:
            path.mkdir()
            return path
        except FileExistsError:
            continue
    raise RuntimeError(f"could not create a fresh directory next to {base}")


def hparams_markdown(config: TrainConfig) -> str:
    rows = [f"|{key}|{value}|" for key, value in to_flat_dict(config).items()]
    return "|param|value|\n|-|-|\n" + "\n".join(rows)


# The HParams tab lists these scalars next to each run's settings, so sweeps can be sorted by them.
HPARAM_METRICS = (
    "model/loss",
    "model/accuracy",
    "model/kl",
    "explore/visited_states",
    "explore/untried_pairs",
    "options/count",
)

# The custom-scalars tab: the quantities of the paper's Figure 4 (and the intrinsic drive), one
# chart each, every run of the log directory overlaid, so explorers compare on one screen.
DASHBOARD = {
    "Figure 4": {
        "model loss": ["Multiline", ["^model/loss$"]],
        "model accuracy": ["Multiline", ["^model/accuracy$"]],
        "visited states": ["Multiline", ["^explore/visited_states$"]],
    },
    "Exploration": {
        "KL(Q||P)": ["Multiline", ["^model/kl$"]],
        "KL(Q||P) on next states never seen": ["Multiline", ["^model/kl_unseen$"]],
        "surprise": ["Multiline", ["^intrinsic/surprise$"]],
        "mean intrinsic reward": ["Multiline", ["^intrinsic/reward_mean$"]],
        "options": ["Multiline", ["^options/count$"]],
        "untried state-action pairs": ["Multiline", ["^explore/untried_pairs$"]],
        "frontier plans that found the robot cut off": ["Multiline", ["^explore/cut_off_plans$"]],
        "steps in options stopped by the cap": ["Multiline", ["^options/capped_steps$"]],
        "executions re-planned as they overran": ["Multiline", ["^options/replans$"]],
        "steps in option executions (all, the override's)": [
            "Multiline",
            ["^options/steps$", "^options/override_steps$"],
        ],
        "pairs first tried by option executions (all, the override's)": [
            "Multiline",
            ["^options/first_tries$", "^options/override_first_tries$"],
        ],
    },
}


def write_run_header(writer: SummaryWriter, config: TrainConfig) -> None:
    """Hyperparameters as a Markdown table (Text tab) and as HParams, and the dashboard layout."""
    writer.add_text("hyperparameters", hparams_markdown(config))
    values = {k: v if isinstance(v, (bool, int, float, str)) else str(v) for k, v in to_flat_dict(config).items()}
    for summary in hparams(values, {metric: 0.0 for metric in HPARAM_METRICS}):
        writer.file_writer.add_summary(summary)
    writer.add_custom_scalars(DASHBOARD)


def save_checkpoint(state: dict, path: Path) -> None:
    """``torch.save`` of ``state`` into memory, then written with its sha256 and atomically: a kill, a full disk or
    a read-only directory leaves the previous checkpoint (and no ``.tmp``), never part of a new one."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    write_checked(path, buffer.getbuffer())


def load_checkpoint(path: Path) -> dict:
    """A checkpoint written by :func:`save_checkpoint`; RunFileError in one line if it is damaged, truncated,
    empty or not one (a run resumed from wrong numbers would end with wrong metrics and no error)."""
    payload = read_checked(path)
    try:
        state = torch.load(io.BytesIO(payload), weights_only=False)
    except Exception as err:  # the checksum matched: a file of another version of this code
        raise RunFileError(f"{path}: cannot load checkpoint ({type(err).__name__}: {err})".splitlines()[0]) from None
    if not isinstance(state, dict):
        raise RunFileError(f"{path}: not a hel_torch checkpoint")
    return state


class RunDiverged(RuntimeError):
    """A metric of the run became NaN or infinite; the message is one line naming the tag and the step."""


class Trainer:
    """Runs the loop of Alg. 1 for the configured explorer, from scratch or from a checkpoint."""

    def __init__(
        self,
        config: TrainConfig,
        run_dir: Path | None = None,
        *,
        env: gym.Env | None = None,
        agent: ExplorationAgent | None = None,
        evaluator: ModelEvaluator | None = None,
    ):
        """One run; ``env``, ``agent`` (a member of a population, :func:`batch_of_trainers`) and the
        ``evaluator`` (the same for every run of the world) are built here unless given."""
        self.config = config
        self.run_dir = run_dir
        torch.set_num_threads(config.run.threads)
        torch.manual_seed(config.seed)
        self.env = make_env(config) if env is None else env
        self.world = self.env.unwrapped.world
        if agent is None:
            check_fits(config, self.world)  # before the model, the evaluation set and the replay are allocated
            agent = ExplorationAgent(config, self.world)
        self.agent = agent
        if evaluator is None:
            evaluator = ModelEvaluator(self.world, config.eval.samples_per_pair, config.eval.seed)
        self.evaluator = evaluator
        self.cell, _ = self.env.reset(seed=config.seed)
        self.agent.start(self.cell)
        self.window_surprise = 0.0
        self.window_steps = 0
        # The metrics of the last evaluation, kept in checkpoints: a run killed after its last checkpoint but
        # before final_metrics.json ends with them on resume (its surprise window was spent by that evaluation).
        self.last_metrics: dict[str, float] = {}

    @property
    def step(self) -> int:
        """Environment steps taken so far (the agent counts them: it learns from each)."""
        return self.agent.steps

    # -- checkpoints ---------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "cell": self.cell,
            "env_rng": self.env.unwrapped.np_random.bit_generator.state,
            "agent": self.agent.state_dict(),
            "window": (self.window_surprise, self.window_steps),
            "last_metrics": self.last_metrics,
        }

    def load_state_dict(self, state: dict) -> None:
        self.cell = int(state["cell"])
        self.env.unwrapped.cell = self.cell
        self.env.unwrapped.np_random.bit_generator.state = state["env_rng"]
        self.agent.load_state_dict(state["agent"])
        self.window_surprise, self.window_steps = state["window"]
        self.last_metrics = dict(state["last_metrics"])

    def checkpoint(self) -> None:
        save_checkpoint(self.state_dict(), self.run_dir / CHECKPOINT)

    # -- logging -------------------------------------------------------------------------------
    def metrics(self) -> dict[str, float]:
        model = self.evaluator(self.agent.model)
        r_int = self.agent.intrinsic_table()
        visited = self.agent.visited_states()
        metrics = {
            "model/loss": model["loss"],
            "model/accuracy": model["accuracy"],
            "model/kl": model["kl"],
            "model/accuracy_ceiling": model["accuracy_ceiling"],
            "explore/visited_states": float(visited),
            "explore/visited_fraction": visited / self.world.n_cells,
            "explore/untried_pairs": float(self.agent.untried_pairs()),
            "intrinsic/surprise": self.window_surprise / max(self.window_steps, 1),
            "replay/size": float(len(self.agent.replay)),
        }
        if "kl_unseen" in model:  # one-hot models: the part of the KL on next states never shown
            metrics["model/kl_unseen"] = model["kl_unseen"]
        if r_int is not None:  # the exploration reward: r_int, or a baseline's bonus
            metrics["intrinsic/reward_mean"] = float(r_int.mean())
            metrics["intrinsic/reward_min"] = float(r_int.min())
        p = self.config.planning
        if self.agent.explorer.plans and p.stall_frontier and p.stall_unreachable:  # where the fallback can act
            metrics["explore/cut_off_plans"] = float(self.agent.cut_off_plans)
        if not math.isnan(self.agent.planning_residual):  # NaN until the first re-plan
            metrics["planning/residual"] = self.agent.planning_residual
        if self.agent.uses_options:
            metrics["options/count"] = float(len(self.agent.options))
            metrics["options/capped_steps"] = float(self.agent.capped_steps)
            metrics["options/replans"] = float(self.agent.replans)
            trips = self.agent.trips
            metrics["options/steps"] = float(trips.steps)
            metrics["options/first_tries"] = float(trips.first_tries)
            if self.agent.explorer.measures_areas:
                metrics["options/override_steps"] = float(trips.override_steps)
                metrics["options/override_first_tries"] = float(trips.override_first_tries)
            for option in self.agent.options:
                stats = option.stats
                metrics[f"options/{option.name}/executions"] = float(stats.executions)
                if stats.executions:
                    metrics[f"options/{option.name}/mean_length"] = stats.steps / stats.executions
                    metrics[f"options/{option.name}/success_rate"] = stats.successes / stats.executions
                if option.learned:  # how far its last update's sweeps got (options.value_/model_tolerance)
                    metrics[f"options/{option.name}/value_residual"] = option.value_residual
                    metrics[f"options/{option.name}/td_residual"] = option.td_residual
        return metrics

    def log(self, writer: SummaryWriter, sps: float) -> dict[str, float]:
        metrics = self.metrics()
        # Checked here, at evaluation time, not in the step loop: a NaN learned anywhere reaches these metrics,
        # and a run that goes on from it would only write NaN curves and final metrics that look finished.
        for tag, value in metrics.items():
            if not math.isfinite(value):
                raise RunDiverged(f"{tag} is {value} at step {self.step}: the run diverged and was stopped there")
        for tag, value in metrics.items():
            writer.add_scalar(tag, value, self.step)
        writer.add_scalar("charts/SPS", sps, self.step)
        ev = self.config.eval
        if ev.images and (self.step % ev.image_every == 0 or self.step == self.config.run.total_steps):
            pictures = {
                "maps/visits": (self.agent.visits, True),
                "maps/surprise": (self.agent.mean_surprise_by_cell(), False),
            }
            r_int = self.agent.intrinsic_table()
            if r_int is not None:
                pictures["maps/intrinsic_reward"] = (r_int.mean(1), False)
            for tag, (values, log_scale) in pictures.items():
                image = draw_world(self.world, cell_values=values, log_scale=log_scale)
                writer.add_image(tag, image, self.step, dataformats="HWC")
            for option in self.agent.options if self.agent.uses_options else []:
                if option.learned:
                    image = draw_policy(self.world, option.initiation, option.goal, option.policy_by_cell())
                    writer.add_image(f"options/{option.name}/policy", image, self.step, dataformats="HWC")
        self.window_surprise, self.window_steps = 0.0, 0
        return metrics

    # -- the loop ------------------------------------------------------------------------------
    def take_steps(self, steps: int) -> None:
        """``steps`` environment steps of Alg. 1, without logging or checkpoints: act, step, learn
        (the loop of :meth:`train`; tests and benchmarks walk an agent with it)."""
        take_steps_together([self], steps)

    def train(self, on_eval: Callable[[int], None] | None = None) -> dict[str, float]:
        """Run to ``run.total_steps``; ``on_eval(step)`` is called after each evaluation (a sweep's
        progress display listens there)."""
        report = None if on_eval is None else (lambda _, step: on_eval(step))
        return train_together([self], report)[0]


def batch_of_trainers(configs: list[TrainConfig], run_dirs: list[Path | None]) -> list[Trainer]:
    """The runs of ``configs`` (which differ in ``seed`` and ``run.*`` only) as members of one
    :class:`~hel_torch.explorers.population.Population`: each with its own env, run directory and files,
    all learning in one batched computation per step (:func:`train_together`)."""
    envs = [make_env(config) for config in configs]
    world = envs[0].unwrapped.world
    check_fits(configs[0], world, members=len(configs), who=f"a batch of {len(configs)} runs")
    torch.set_num_threads(configs[0].run.threads)
    population = Population(configs, world)
    evaluator = ModelEvaluator(world, configs[0].eval.samples_per_pair, configs[0].eval.seed)  # one set for all
    return [
        Trainer(config, run_dir, env=env, agent=member, evaluator=evaluator)
        for config, run_dir, env, member in zip(configs, run_dirs, envs, population.members)
    ]


def take_steps_together(trainers: list[Trainer], steps: int) -> None:
    """``steps`` steps of every run of one population (``trainers``: all its members, in order)."""
    _step(trainers, _population_of(trainers), steps)


def _step(trainers: list[Trainer], population: Population, steps: int) -> None:
    """:func:`take_steps_together` once the trainers are known to be the population's members."""
    generative = population.members[0].explorer.generative
    for _ in range(steps):
        actions = population.act(np.array([t.cell for t in trainers]))
        if generative:  # the oracle: the pair it drew, wherever the robot was
            for t in trainers:
                t.cell = t.env.unwrapped.cell = t.agent.explorer.cell
        cells = np.array([t.cell for t in trainers])
        next_cells = np.array([t.env.step(int(a))[0] for t, a in zip(trainers, actions.tolist())])
        surprise = population.observe(cells, actions, next_cells)
        for t, s, next_cell in zip(trainers, surprise.tolist(), next_cells.tolist()):
            t.window_surprise += s
            t.window_steps += 1
            t.cell = next_cell


def _population_of(trainers: list[Trainer]) -> Population:
    population = trainers[0].agent.population
    if [t.agent for t in trainers] != population.members:
        raise ValueError("stepping a population needs the trainers of every member of the population, in order")
    return population


def train_together(
    trainers: list[Trainer], on_eval: Callable[[Trainer, int], None] | None = None
) -> list[dict[str, float]]:
    """Run every member of one population to ``run.total_steps``, each writing its own run directory
    (TensorBoard events, checkpoints, final metrics) as a run on its own does; ``on_eval(trainer,
    step)`` after each of its evaluations. Returns each run's final metrics."""
    for t in trainers:
        if t.run_dir is None:
            raise ValueError("Trainer.train writes a run: give Trainer a run_dir, or use start_run(config)")
    population = _population_of(trainers)
    steps = {t.step for t in trainers}
    if len(steps) > 1:
        raise ValueError(f"the runs of one population must be at the same step, not {sorted(steps)}")
    cfg = trainers[0].config.run
    if any(t.config.run.total_steps != cfg.total_steps or t.config.run.checkpoint_every != cfg.checkpoint_every
           for t in trainers):  # fmt: skip
        raise ValueError("the runs of one population must share run.total_steps and run.checkpoint_every")
    writers = []
    for t in trainers:
        resumed = t.step > 0
        if not resumed:  # killed before its first checkpoint: it starts over, so its old events would repeat steps
            for events in t.run_dir.glob(EVENTS_GLOB):
                events.unlink()
        # Events after the checkpoint's step were written by the killed process after it saved;
        # TensorBoard drops them (purge_step) so that the resumed run writes each step once.
        writer = SummaryWriter(str(t.run_dir), purge_step=t.step + 1 if resumed else None)
        if not resumed:
            write_run_header(writer, t.config)
            t.last_metrics = t.log(writer, sps=0.0)
        writers.append(writer)
    first = trainers[0]
    bar = tqdm(
        total=cfg.total_steps,
        initial=first.step,
        disable=not cfg.progress,
        unit="step",
        dynamic_ncols=True,
        mininterval=1.0,
    )
    clock, clock_step = time.perf_counter(), first.step
    while first.step < cfg.total_steps:
        _step(trainers, population, 1)
        bar.update(1)
        step = first.step
        if step % first.config.eval.every == 0 or step == cfg.total_steps:
            sps = (step - clock_step) / max(time.perf_counter() - clock, 1e-9)  # each run's steps per second
            for t, writer in zip(trainers, writers):
                t.last_metrics = t.log(writer, sps)
            metrics = first.last_metrics
            bar.set_postfix(
                SPS=f"{sps:,.0f}",
                visited=int(metrics["explore/visited_states"]),
                acc=f"{metrics['model/accuracy']:.3f}",
            )
            clock, clock_step = time.perf_counter(), step
            for t in trainers if on_eval is not None else []:
                on_eval(t, step)
        if step % cfg.checkpoint_every == 0 and step < cfg.total_steps:
            for t, writer in zip(trainers, writers):
                writer.flush()  # what the checkpoint has seen logged is on disk before it is
                t.checkpoint()
    bar.close()
    finals = []
    for t, writer in zip(trainers, writers):
        writer.close()
        metrics = {**(t.last_metrics or t.metrics()), "step": t.step}
        atomic_write_text(t.run_dir / FINAL_METRICS, json.dumps(metrics, indent=2) + "\n")
        finals.append(metrics)
    # The final checkpoints after every run's final metrics: a disk that fills up now costs no run its results.
    # Without run.keep_checkpoint none is written (nothing will resume from a finished run) and the last is removed.
    for t in trainers:
        if t.config.run.keep_checkpoint:
            t.checkpoint()
        else:
            (t.run_dir / CHECKPOINT).unlink(missing_ok=True)
    return finals


def start_run(config: TrainConfig) -> Trainer:
    """A new run: a fresh directory with the resolved config in it."""
    trainer = Trainer(config)  # builds the env first, so a bad map leaves no directory behind
    try:
        trainer.run_dir = new_run_dir(config)
    except OSError as err:
        raise RunFileError(f"cannot create a run directory in {config.run.out_dir}: {err.strerror or err}") from None
    try:
        write_run_files(trainer.run_dir, config)
    except RunFileError:
        shutil.rmtree(trainer.run_dir, ignore_errors=True)  # a directory without its config is not a run
        raise
    return trainer


def resume_run(run_dir: Path, config: TrainConfig | None = None) -> Trainer:
    """A killed run, continued from its last checkpoint (or from scratch if it never wrote one).

    ``config`` defaults to the run's own ``config.yaml``; a sweep passes the same settings as it has them now (its
    paths may have moved). A damaged checkpoint is a RunFileError, not a run resumed from wrong numbers; a map
    file edited since the run started is a ConfigError, not a run that explored two maps.
    """
    if config is None:
        if (run_dir / CONFIG).stat().st_size == 0:  # load_config reads an empty file as all defaults
            raise ConfigError(f"{run_dir / CONFIG}: empty (damaged: a run's config never is); start a new run")
        config = load_config(TrainConfig, run_dir / CONFIG)
    check_same_map(run_dir, config)
    trainer = Trainer(config, run_dir)
    checkpoint = run_dir / CHECKPOINT
    if checkpoint.exists():
        trainer.load_state_dict(load_checkpoint(checkpoint))
        warn_if_platform_changed([run_dir])
    return trainer


def check_same_map(run_dir: Path, config: TrainConfig) -> None:
    """ConfigError if the map the run in ``run_dir`` started on has changed since (a run that explored two maps)."""
    recorded = read_map_digest(run_dir)
    if recorded is not None and recorded != map_digest(config.env.id, config.env.map_file):
        where = config.env.map_file or config.env.id
        raise ConfigError(
            f"{run_dir}: the map of {where} changed since the run started ({MAP_DIGEST}); start a new run"
        )


def open_runs(configs: list[TrainConfig], run_dirs: list[Path]) -> list[list[Trainer]]:
    """The runs of ``run_dirs`` (new ones, or killed ones resumed from their checkpoints; ``configs`` as
    the sweep has them now) as batches of one population each, the runs at the same step together
    (a batch killed while it wrote its members' checkpoints has some at the newer step)."""
    states = []
    for config, run_dir in zip(configs, run_dirs):
        if (run_dir / CONFIG).is_file():
            check_same_map(run_dir, config)
            checkpoint = run_dir / CHECKPOINT
            states.append(load_checkpoint(checkpoint) if checkpoint.exists() else None)
        else:
            run_dir.mkdir(parents=True, exist_ok=True)
            write_run_files(run_dir, config)
            states.append(None)
    warn_if_platform_changed([d for d, state in zip(run_dirs, states) if state is not None], "hel-sweep")
    by_step: dict[int, list[int]] = {}
    for i, state in enumerate(states):
        by_step.setdefault(0 if state is None else int(state["agent"]["steps"]), []).append(i)
    batches = []
    for members in by_step.values():
        trainers = batch_of_trainers([configs[i] for i in members], [run_dirs[i] for i in members])
        for trainer, i in zip(trainers, members):
            if states[i] is not None:
                trainer.load_state_dict(states[i])
                states[i] = None  # loaded: its memory may go
        batches.append(trainers)
    return batches


def _quiet_write_errors(args: threading.ExceptHookArgs) -> None:
    """TensorBoard writes events from a thread of its own: an OSError there (a full disk) comes back to the main
    thread with the next event, which reports it in one line, so the thread's traceback is not printed."""
    if not issubclass(args.exc_type, OSError):
        threading.__excepthook__(args)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="hel-train", description="One Surprise-HEL exploration run.")
    parser.add_argument("--config", type=Path, help="YAML run config (defaults for everything it omits)")
    parser.add_argument("--resume", type=Path, metavar="RUN_DIR", help="continue a killed run in RUN_DIR")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="e.g. seed=3 model.features=compact")
    args = parser.parse_intermixed_args(argv)  # overrides may come before --config, too
    try:
        if args.resume is not None:
            if args.config is not None or args.overrides:
                raise ConfigError("--resume takes the run's own config; drop --config and overrides")
            if not (args.resume / CONFIG).is_file():
                raise ConfigError(f"--resume {args.resume}: not a run directory (no {CONFIG})")
            if read_final_metrics(args.resume) is not None:
                print(f"hel-train: {args.resume} is finished ({FINAL_METRICS}); left as it is", file=sys.stderr)
                return 0
            trainer = resume_run(args.resume)
        else:
            trainer = start_run(load_config(TrainConfig, args.config, args.overrides))
    except (ConfigError, MapError, RunFileError) as err:
        print(f"hel-train: {err}", file=sys.stderr)
        return 2
    except gym.error.Error as err:
        print(f"hel-train: env.id: {err}", file=sys.stderr)
        return 2
    print(f"hel-train: writing {trainer.run_dir}", file=sys.stderr)
    threading.excepthook = _quiet_write_errors
    try:
        metrics = trainer.train()
    except RunFileError as err:
        print(f"hel-train: {err}", file=sys.stderr)
        return 2
    except RunDiverged as err:
        print(f"hel-train: {trainer.run_dir}: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # the TensorBoard events
        print(f"hel-train: cannot write in {trainer.run_dir}: {err.strerror or err}", file=sys.stderr)
        return 2
    summary = ", ".join(f"{k}={v:.4g}" for k, v in metrics.items() if k.startswith(("model/", "explore/visited_s")))
    print(f"hel-train: done after {metrics['step']} steps: {summary}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
