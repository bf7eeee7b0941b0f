"""``hel-train``: one exploration run, logged to TensorBoard, checkpointed, resumable.

    hel-train --config configs/household_10x10.yaml seed=3 model.features=compact
    hel-train --resume runs/HouseholdExplore-10x10-v0__surprise__3__1765530000

Writes ``runs/<world>__<agent>__<seed>__<time>/`` (the world: the env id without its namespace,
or the map file's stem): TensorBoard events, ``config.yaml`` (the resolved config),
``checkpoint.pt`` (written atomically every ``run.checkpoint_every`` steps) and, when the run
ends, ``final_metrics.json``. A bad config, override or map is one line on stderr and exit code
2, and so are an env id that is not a hel_torch world, a run that would not fit in memory
(:mod:`hel_torch.preflight`) and a metric that turns NaN or infinite (at that evaluation).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import torch
import yaml
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams
from tqdm import tqdm

import hel_torch  # noqa: F401  (registers the environments)
from hel_torch.agent import ExplorationAgent
from hel_torch.config import TrainConfig
from hel_torch.configtools import ConfigError, load_config, to_dict
from hel_torch.envs import MapError, world_name
from hel_torch.envs.render import draw_policy, draw_world
from hel_torch.evaluation import ModelEvaluator
from hel_torch.preflight import check_env_id, check_fits

CHECKPOINT = "checkpoint.pt"
CONFIG = "config.yaml"
FINAL_METRICS = "final_metrics.json"


def make_env(config: TrainConfig) -> gym.Env:
    check_env_id(config.env.id)
    kwargs = {"slip": config.env.slip}
    if config.env.map_file is not None:
        kwargs["map_file"] = config.env.map_file
    return gym.make(config.env.id, **kwargs)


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


def flat_config(config: TrainConfig) -> dict[str, object]:
    """The config as ``{"model.lr": 1.0, ...}``."""
    flat: dict[str, object] = {}

    def walk(prefix: str, tree: dict) -> None:
        for key, value in tree.items():
            if isinstance(value, dict):
                walk(f"{prefix}{key}.", value)
            else:
                flat[f"{prefix}{key}"] = value

    walk("", to_dict(config))
    return flat


def hparams_markdown(config: TrainConfig) -> str:
    rows = [f"|{key}|{value}|" for key, value in flat_config(config).items()]
    return "|param|value|\n|-|-|\n" + "\n".join(rows)


# The HParams tab lists these scalars next to each run's settings, so sweeps can be sorted by them.
HPARAM_METRICS = ("model/loss", "model/accuracy", "model/kl", "explore/visited_states", "options/count")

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
        "surprise": ["Multiline", ["^intrinsic/surprise$"]],
        "mean intrinsic reward": ["Multiline", ["^intrinsic/reward_mean$"]],
        "options": ["Multiline", ["^options/count$"]],
    },
}


def write_run_header(writer: SummaryWriter, config: TrainConfig) -> None:
    """Hyperparameters as a Markdown table (Text tab) and as HParams, and the dashboard layout."""
    writer.add_text("hyperparameters", hparams_markdown(config))
    values = {k: v if isinstance(v, (bool, int, float, str)) else str(v) for k, v in flat_config(config).items()}
    for summary in hparams(values, {metric: 0.0 for metric in HPARAM_METRICS}):
        writer.file_writer.add_summary(summary)
    writer.add_custom_scalars(DASHBOARD)


def atomic_save(obj: object, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


class RunDiverged(RuntimeError):
    """A metric of the run became NaN or infinite; the message is one line naming the tag and the step."""


class Trainer:
    """Runs the loop of Alg. 1 for the configured explorer, from scratch or from a checkpoint."""

    def __init__(self, config: TrainConfig, run_dir: Path | None = None):
        self.config = config
        self.run_dir = run_dir
        torch.set_num_threads(config.run.threads)
        torch.manual_seed(config.seed)
        self.env = make_env(config)
        self.world = self.env.unwrapped.world
        check_fits(config, self.world)  # before the model, the evaluation set and the replay are allocated
        self.agent = ExplorationAgent(config, self.world)
        self.evaluator = ModelEvaluator(self.world, config.eval.samples_per_pair, config.eval.seed)
        self.cell, _ = self.env.reset(seed=config.seed)
        self.agent.start(self.cell)
        self.window_surprise = 0.0
        self.window_steps = 0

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
        }

    def load_state_dict(self, state: dict) -> None:
        self.cell = int(state["cell"])
        self.env.unwrapped.cell = self.cell
        self.env.unwrapped.np_random.bit_generator.state = state["env_rng"]
        self.agent.load_state_dict(state["agent"])
        self.window_surprise, self.window_steps = state["window"]

    def checkpoint(self) -> None:
        atomic_save(self.state_dict(), self.run_dir / CHECKPOINT)

    # -- logging -------------------------------------------------------------------------------
    def metrics(self) -> dict[str, float]:
        model = self.evaluator(self.agent.model)
        r_int = self.agent.intrinsic_table()
        visited = self.agent.visited_states()
        metrics = {
            "model/loss": model["loss"],
            "model/accuracy": model["accuracy"],
            "model/kl": model["kl"],
            "explore/visited_states": float(visited),
            "explore/visited_fraction": visited / self.world.n_cells,
            "intrinsic/surprise": self.window_surprise / max(self.window_steps, 1),
            "replay/size": float(len(self.agent.replay)),
        }
        if r_int is not None:  # the exploration reward: r_int, or a baseline's bonus
            metrics["intrinsic/reward_mean"] = float(r_int.mean())
            metrics["intrinsic/reward_min"] = float(r_int.min())
        if not math.isnan(self.agent.planning_residual):  # NaN until the first re-plan
            metrics["planning/residual"] = self.agent.planning_residual
        if self.agent.uses_options:
            metrics["options/count"] = float(len(self.agent.options))
            for option in self.agent.options:
                stats = option.stats
                metrics[f"options/{option.name}/executions"] = float(stats.executions)
                if stats.executions:
                    metrics[f"options/{option.name}/mean_length"] = stats.steps / stats.executions
                    metrics[f"options/{option.name}/success_rate"] = stats.successes / stats.executions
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
    def train(self, on_eval: Callable[[int], None] | None = None) -> dict[str, float]:
        """Run to ``run.total_steps``; ``on_eval(step)`` is called after each evaluation (a sweep's
        progress display listens there)."""
        if self.run_dir is None:
            raise ValueError("Trainer.train writes a run: give Trainer a run_dir, or use start_run(config)")
        cfg = self.config.run
        resumed = self.step > 0
        # Events after the checkpoint's step were written by the killed process after it saved;
        # TensorBoard drops them (purge_step) so that the resumed run writes each step once.
        writer = SummaryWriter(str(self.run_dir), purge_step=self.step + 1 if resumed else None)
        if not resumed:
            write_run_header(writer, self.config)
            self.log(writer, sps=0.0)
        bar = tqdm(
            total=cfg.total_steps,
            initial=self.step,
            disable=not cfg.progress,
            unit="step",
            dynamic_ncols=True,
            mininterval=1.0,
        )
        clock, clock_step = time.perf_counter(), self.step
        metrics: dict[str, float] = {}
        while self.step < cfg.total_steps:
            action = self.agent.act(self.cell)
            next_cell, *_ = self.env.step(action)
            self.window_surprise += self.agent.observe(self.cell, action, next_cell)
            self.window_steps += 1
            self.cell = next_cell
            bar.update(1)
            if self.step % self.config.eval.every == 0 or self.step == cfg.total_steps:
                sps = (self.step - clock_step) / max(time.perf_counter() - clock, 1e-9)
                metrics = self.log(writer, sps)
                bar.set_postfix(
                    SPS=f"{sps:,.0f}",
                    visited=int(metrics["explore/visited_states"]),
                    acc=f"{metrics['model/accuracy']:.3f}",
                )
                clock, clock_step = time.perf_counter(), self.step
                if on_eval is not None:
                    on_eval(self.step)
            if self.step % cfg.checkpoint_every == 0 or self.step == cfg.total_steps:
                writer.flush()  # what the checkpoint has seen logged is on disk before it is
                self.checkpoint()
        bar.close()
        writer.close()
        if not metrics:
            metrics = self.metrics()
        metrics = {**metrics, "step": self.step}
        (self.run_dir / FINAL_METRICS).write_text(json.dumps(metrics, indent=2) + "\n")
        return metrics


def start_run(config: TrainConfig) -> Trainer:
    """A new run: a fresh directory with the resolved config in it."""
    trainer = Trainer(config)  # builds the env first, so a bad map leaves no directory behind
    trainer.run_dir = new_run_dir(config)
    (trainer.run_dir / CONFIG).write_text(yaml.safe_dump(to_dict(config), sort_keys=False))
    return trainer


def resume_run(run_dir: Path) -> Trainer:
    """A killed run, continued from its last checkpoint (or from scratch if it never wrote one)."""
    config = load_config(TrainConfig, run_dir / CONFIG)
    trainer = Trainer(config, run_dir)
    checkpoint = run_dir / CHECKPOINT
    if checkpoint.exists():
        trainer.load_state_dict(torch.load(checkpoint, weights_only=False))
    return trainer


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
            trainer = resume_run(args.resume)
        else:
            trainer = start_run(load_config(TrainConfig, args.config, args.overrides))
    except (ConfigError, MapError) as err:
        print(f"hel-train: {err}", file=sys.stderr)
        return 2
    except gym.error.Error as err:
        print(f"hel-train: env.id: {err}", file=sys.stderr)
        return 2
    print(f"hel-train: writing {trainer.run_dir}", file=sys.stderr)
    try:
        metrics = trainer.train()
    except RunDiverged as err:
        print(f"hel-train: {trainer.run_dir}: {err}", file=sys.stderr)
        return 2
    summary = ", ".join(f"{k}={v:.4g}" for k, v in metrics.items() if k.startswith(("model/", "explore/visited_s")))
    print(f"hel-train: done after {metrics['step']} steps: {summary}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
