"""``hel-plan``: phase 2 of the paper — option-based hierarchical MCTS vs flat MCTS on
Pickup-and-Place (§5.1 second phase, §5.3.2, Figure 5).

    hel-plan --config configs/plan_10x10.yaml --options runs/HouseholdExplore-10x10-v0__surprise_hel__0__...
    hel-plan --config configs/plan_10x10.yaml experiment.planners=flat experiment.max_log2_simulations=6

The task (paper §5.3.2): the object at g5, the destination g9, the robot at (1, 1), reward −1 a
step, +10 on picking up and +10 on placing, horizon 400. For each budget of 2^k simulations per
decision and each planner (flat: primitives; option-based: primitives + the options learned by
the ``hel-train`` run given by ``--options``), R episodes are played in the real env, each
decision planned by :class:`hel_torch.planning.mcts.MCTS` on the true simulator; an option chosen is then
executed in the env to its termination (call-and-return). Recorded per episode: the cumulative
(undiscounted) reward and the mean compute time per decision ("per action").

Writes a fresh ``<out_dir>/<map>__plan__<seed>__<time>/``: ``config.yaml`` (resolved),
TensorBoard events (``plan/<planner>/...`` against log2 simulations, per-episode returns, the
figures), ``episodes.csv`` (one row per episode, appended as they finish), ``results.csv`` (one
row per planner and budget: mean return with its bootstrap band, time per action, ...),
``figure5a.png`` (cumulative reward vs simulations, log2 axis), ``figure5b.png`` (vs time per
action) and ``summary.json`` (V*, and the first budget at which each planner reaches it). The
dashed line in both figures is V*, the optimal expected return computed exactly by dynamic
programming on the true model. A bad config, map, override or options run: one line on stderr,
exit code 2.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from hel_torch.config import TrainConfig
from hel_torch.configtools import ConfigError, load_config, to_dict
from hel_torch.envs import N_ACTIONS, MapError, PickPlaceEnv, PickPlaceSimulator, World, env_world
from hel_torch.experiments.preflight import check_env_id
from hel_torch.experiments.runfiles import RunFileError
from hel_torch.experiments.train import fresh_directory, load_checkpoint
from hel_torch.planning.mcts import MCTS
from hel_torch.planning.plan_config import PlanConfig, budgets, validate
from hel_torch.skills.options import Frame, Option, OptionSet, next_primitive, pop_terminated

PLANNER_LABELS = {"options": "option-based hierarchical MCTS", "flat": "flat MCTS"}
EPISODE_FIELDS = (
    "planner",
    "simulations",
    "run",
    "env_seed",
    "return",
    "steps",
    "decisions",
    "placed",
    "seconds_per_action",
    "simulated_steps",
    "simulated_steps_per_second",
)
RESULT_FIELDS = (
    "planner",
    "simulations",
    "log2_simulations",
    "runs",
    "return_mean",
    "return_ci_low",
    "return_ci_high",
    "seconds_per_action_mean",
    "seconds_per_action_ci_low",
    "seconds_per_action_ci_high",
    "steps_mean",
    "decisions_mean",
    "placed_fraction",
    "simulated_steps_per_second",
    "optimal_return",
    "reaches_optimal",
)


@dataclass
class Episode:
    """One episode of one planner at one budget."""

    planner: str
    simulations: int
    run: int
    env_seed: int
    ret: float
    steps: int
    decisions: int
    placed: bool
    seconds_per_action: float
    simulated_steps: int
    simulated_steps_per_second: float

    def row(self) -> dict[str, object]:
        values = (
            self.planner,
            self.simulations,
            self.run,
            self.env_seed,
            self.ret,
            self.steps,
            self.decisions,
            int(self.placed),
            self.seconds_per_action,
            self.simulated_steps,
            self.simulated_steps_per_second,
        )
        return dict(zip(EPISODE_FIELDS, values))


# -- building the pieces ---------------------------------------------------------------------------
def make_task_env(config: PlanConfig) -> PickPlaceEnv:
    """The PickPlace env of the task; a bad map or goal name is a ConfigError/MapError."""
    t = config.task
    try:
        return PickPlaceEnv(
            t.map_file,
            slip=t.slip,
            object_at=t.object_at,
            destination=t.destination,
            max_steps=t.max_steps,
            step_reward=t.step_reward,
            pickup_reward=t.pickup_reward,
            place_reward=t.place_reward,
        )
    except MapError:
        raise
    except ValueError as err:  # unknown goal names, too few goals
        raise ConfigError(f"task.{err}") from err


def _run_world(run_config: TrainConfig, where: str) -> World:
    """The world a hel-train run explored (its map and slip)."""
    if run_config.env.map_file is None:  # the id's own map: one hel_torch names
        check_env_id(run_config.env.id, f"{where}: the run's env.id")
    return env_world(run_config.env.id, run_config.env.map_file, slip=run_config.env.slip)


def load_option_set(
    run_dir: Path, world: World | None = None, where: str | None = None
) -> tuple[OptionSet, TrainConfig]:
    """The options learned by the ``hel-train`` run in ``run_dir``, rebuilt on ``world`` (by default
    the run's own world: its map and slip), with the run's config.

    The run must have explored ``world``'s map (same walls and subgoals) and learned at least one
    option. ``where`` starts the error messages (default ``--options RUN_DIR``, as hel-plan names it).
    """
    where = where or f"--options {run_dir}"
    config_path, checkpoint = run_dir / "config.yaml", run_dir / "checkpoint.pt"
    if not config_path.is_file():
        raise ConfigError(f"{where}: not a hel-train run directory (no config.yaml)")
    if not checkpoint.is_file():
        raise ConfigError(f"{where}: the run has no checkpoint.pt yet")
    run_config = load_config(TrainConfig, config_path)
    run_world = _run_world(run_config, where)
    world = world or run_world
    if not np.array_equal(run_world.map.walls, world.map.walls) or run_world.subgoals != world.subgoals:
        raise ConfigError(
            f"{where}: its options were learned on map {run_world.map.name}, the task is on {world.map.name}"
        )
    try:
        state = load_checkpoint(checkpoint)["agent"]["options"]
    except RunFileError as err:
        raise ConfigError(f"{where}: {err}") from None
    except (KeyError, TypeError) as err:
        raise ConfigError(f"{where}: cannot read the options in checkpoint.pt ({type(err).__name__}: {err})") from err
    oc = run_config.options
    option_set = OptionSet.from_config(world, oc, run_config.planning.gamma, run_config.model.features)
    try:
        option_set.load_state_dict(state)
    except RuntimeError as err:  # torch's size mismatch: the checkpoint's options have other features
        raise ConfigError(
            f"{where}: the options in checkpoint.pt do not fit its config.yaml (options.features="
            f"{oc.features}, model.features={run_config.model.features}): {str(err).splitlines()[-1].strip()}"
        ) from None
    if not any(o.learned for o in option_set):
        raise ConfigError(f"{where}: the run (agent {run_config.agent}) has no learned options")
    return option_set, run_config


def load_options(run_dir: Path, world: World) -> tuple[list[Option], int]:
    """The options learned by the ``hel-train`` run in ``run_dir``, rebuilt on the task's world
    (:func:`load_option_set`).

    Returns all the run's options (an option's policy may call any of them) and the run's
    ``options.max_steps``. The run must have explored the task's map (same walls and subgoals).
    """
    option_set, run_config = load_option_set(run_dir, world)
    return list(option_set), run_config.options.max_steps


def check_model_gamma(config: PlanConfig, options: list[Option], run_dir: Path) -> None:
    """``mcts.rollout=option_models`` values leaves by the options' models, which are discounted by
    the γ of the run that learned them: it must be the planner's (one-line ConfigError if not)."""
    if config.mcts.rollout != "option_models":
        return
    learned = options[0].gamma
    if learned != config.mcts.gamma:
        raise ConfigError(
            f"mcts.rollout=option_models needs mcts.gamma equal to the γ the options' models were learned with "
            f"(planning.gamma={learned} in --options {run_dir}), got mcts.gamma={config.mcts.gamma}"
        )


def new_out_dir(config: PlanConfig) -> Path:
    """A fresh directory ``<map>__plan__<seed>__<time>`` under ``experiment.out_dir``."""
    stem = Path(config.task.map_file).stem
    return fresh_directory(
        Path(config.experiment.out_dir) / f"{stem}__plan__{config.experiment.seed}__{int(time.time())}"
    )


def run_seeds(seed: int, run: int) -> tuple[int, np.random.SeedSequence]:
    """Env seed and planner seed of run ``run``: the same for every planner and budget (common
    random numbers), so differences come from the planners."""
    env_seed = int(np.random.SeedSequence([seed, run, 0]).generate_state(1)[0])
    return env_seed, np.random.SeedSequence([seed, run, 1])


# -- one episode -----------------------------------------------------------------------------------
def execute(env: PickPlaceEnv, planner: MCTS, action: int) -> tuple[float, int, bool, bool]:
    """Take a planned action in the real env: a primitive, or an option run to its termination
    with nested options executed call-and-return (:mod:`hel_torch.skills.options`); stops early when
    the episode ends. Returns (reward, steps, terminated, truncated)."""
    if action < N_ACTIONS:
        _, reward, terminated, truncated, _ = env.step(action)
        return float(reward), 1, terminated, truncated
    by_name = {o.name: o for o in planner.options}
    stack = [Frame(planner.options[action - N_ACTIONS])]
    total, steps, terminated, truncated = 0.0, 0, False, False
    while stack and not (terminated or truncated):
        _, reward, terminated, truncated, _ = env.step(next_primitive(stack, env.cell, by_name))
        total += float(reward)
        steps += 1
        pop_terminated(stack, env.cell, planner.option_max_steps)
    return total, steps, terminated, truncated


def play_episode(
    env: PickPlaceEnv,
    simulator: PickPlaceSimulator,
    planner: MCTS,
    simulations: int,
    env_seed: int,
    trace: list[tuple[int, int, int]] | None = None,
) -> tuple[float, int, int, bool, float, int]:
    """One episode: plan each decision with ``simulations`` simulations, act, until the end.

    Returns (return, steps, decisions, placed, planning seconds, simulated steps); ``trace``, if
    given, receives (time, task state, action code) of every decision.
    """
    env.reset(seed=env_seed)
    planner.reset_counters()
    ret, decisions, terminated, truncated = 0.0, 0, False, False
    while not (terminated or truncated):
        state = simulator.state_of_env(env)
        action = planner.plan(state, env.steps, simulations)
        if trace is not None:
            trace.append((env.steps, state, action))
        reward, _, terminated, truncated = execute(env, planner, action)
        ret += reward
        decisions += 1
    simulated = planner.tree_steps + planner.rollout_steps
    return ret, env.steps, decisions, terminated, planner.search_seconds, simulated


# -- statistics and figures ----------------------------------------------------------------------
def bootstrap_ci(values: np.ndarray, confidence: float, resamples: int, seed: int) -> tuple[float, float]:
    """The ``confidence`` bootstrap interval of the mean (scipy.stats.bootstrap, BCa, falling
    back to the percentile method where BCa is undefined); a single value or identical values
    give the degenerate interval (mean, mean)."""
    from scipy import stats

    x = np.asarray(values, dtype=float)
    if len(x) < 2 or np.ptp(x) == 0.0:
        return float(x.mean()), float(x.mean())
    for method in ("BCa", "percentile"):
        with np.errstate(all="ignore"):
            try:
                res = stats.bootstrap(
                    (x,),
                    np.mean,
                    confidence_level=confidence,
                    n_resamples=resamples,
                    method=method,
                    rng=np.random.default_rng(seed),
                )
            except (ValueError, FloatingPointError):
                continue
        low, high = res.confidence_interval
        if math.isfinite(low) and math.isfinite(high):
            return float(low), float(high)
    return float(x.mean()), float(x.mean())


def summarise(episodes: list[Episode], config: PlanConfig, optimal: float) -> list[dict[str, object]]:
    """One row of ``results.csv`` per (planner, budget)."""
    ex = config.experiment
    rows = []
    keys = sorted({(e.planner, e.simulations) for e in episodes}, key=lambda k: (k[0] != "options", k[1]))
    for planner, sims in keys:
        group = [e for e in episodes if e.planner == planner and e.simulations == sims]
        returns = np.array([e.ret for e in group])
        seconds = np.array([e.seconds_per_action for e in group])
        r_low, r_high = bootstrap_ci(returns, ex.confidence, ex.bootstrap_resamples, ex.seed)
        s_low, s_high = bootstrap_ci(seconds, ex.confidence, ex.bootstrap_resamples, ex.seed)
        steps = sum(e.simulated_steps for e in group)
        secs = sum(e.seconds_per_action * e.decisions for e in group)
        values = (
            planner,
            sims,
            int(round(math.log2(sims))),
            len(group),
            float(returns.mean()),
            r_low,
            r_high,
            float(seconds.mean()),
            s_low,
            s_high,
            float(np.mean([e.steps for e in group])),
            float(np.mean([e.decisions for e in group])),
            float(np.mean([e.placed for e in group])),
            steps / secs if secs > 0 else 0.0,
            optimal,
            bool(returns.mean() >= optimal - ex.optimal_tolerance),
        )
        rows.append(dict(zip(RESULT_FIELDS, values)))
    return rows


def first_reaching(rows: list[dict[str, object]]) -> dict[str, int | None]:
    """Per planner, the smallest budget whose mean return reaches V* (within the tolerance)."""
    out: dict[str, int | None] = {}
    for row in rows:
        out.setdefault(row["planner"], None)
        if row["reaches_optimal"] and out[row["planner"]] is None:
            out[row["planner"]] = int(row["simulations"])
    return out


def figure_title(config: PlanConfig) -> str:
    return f"{Path(config.task.map_file).stem}: object {config.task.object_at} -> {config.task.destination}"


def read_results(out_dir: str | Path) -> tuple[list[dict[str, object]], float, str]:
    """A ``hel-plan`` output directory read back: the rows of ``results.csv`` (numbers as numbers), V*
    and the figure title, as :func:`draw_figures` takes them (the notebook and ``hel-report`` redraw
    Figure 5 from these)."""
    out_dir = Path(out_dir)
    with open(out_dir / "results.csv", newline="") as handle:
        rows: list[dict[str, object]] = list(csv.DictReader(handle))
    for row in rows:
        for key, text in row.items():
            if key != "planner":
                row[key] = text == "True" if text in ("True", "False") else float(text)
        row["simulations"] = int(row["simulations"])
    optimal = float(json.loads((out_dir / "summary.json").read_text())["optimal_return"])
    config = load_config(PlanConfig, out_dir / "config.yaml")
    return rows, optimal, figure_title(config)


def draw_figures(rows: list[dict[str, object]], optimal: float, title: str):
    """Figure 5: (a) cumulative reward vs simulations per decision (log2 axis), (b) vs mean
    computation time per action (log axis); mean over runs with the bootstrap band."""
    import matplotlib.pyplot as plt

    figures = {}
    for key, x_field, x_label in (
        ("a", "simulations", "number of simulations per decision"),
        ("b", "seconds_per_action_mean", "computation time per action (s)"),
    ):
        fig, ax = plt.subplots(figsize=(6.0, 4.2), dpi=110)
        for planner in ("options", "flat"):
            # In budget order: (b) is then the curve traced as the budget grows, even where timing noise
            # makes a larger budget momentarily cheaper.
            group = sorted((r for r in rows if r["planner"] == planner), key=lambda r: r["simulations"])
            if not group:
                continue
            x = np.array([r[x_field] for r in group], dtype=float)
            mean = np.array([r["return_mean"] for r in group])
            low = np.array([r["return_ci_low"] for r in group])
            high = np.array([r["return_ci_high"] for r in group])
            (line,) = ax.plot(x, mean, marker="o", markersize=3, label=PLANNER_LABELS[planner])
            ax.fill_between(x, low, high, color=line.get_color(), alpha=0.25, linewidth=0)
        ax.axhline(optimal, color="black", linestyle="--", linewidth=1, label=f"optimal V* = {optimal:.1f}")
        ax.set_xscale("log", base=2 if key == "a" else 10)
        ax.set_xlabel(x_label)
        ax.set_ylabel("cumulative reward")
        ax.set_title(f"({key}) {title}", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
        fig.tight_layout()
        figures[key] = fig
    return figures


# -- TensorBoard ---------------------------------------------------------------------------------
DASHBOARD = {
    "Figure 5": {
        "cumulative reward vs log2 simulations": ["Multiline", ["^plan/(options|flat)/return$"]],
        "time per action (s) vs log2 simulations": ["Multiline", ["^plan/(options|flat)/seconds_per_action$"]],
        "placed fraction": ["Multiline", ["^plan/(options|flat)/placed_fraction$"]],
    }
}


def log_row(writer, row: dict[str, object]) -> None:
    """Scalars of one (planner, budget) against log2 of the simulations (TensorBoard steps are integers)."""
    step = int(row["log2_simulations"])
    prefix = f"plan/{row['planner']}"
    for field in ("return", "return_ci_low", "return_ci_high"):
        writer.add_scalar(f"{prefix}/{field}", row[f"{field}_mean" if field == "return" else field], step)
    writer.add_scalar(f"{prefix}/seconds_per_action", row["seconds_per_action_mean"], step)
    writer.add_scalar(f"{prefix}/steps", row["steps_mean"], step)
    writer.add_scalar(f"{prefix}/decisions", row["decisions_mean"], step)
    writer.add_scalar(f"{prefix}/placed_fraction", row["placed_fraction"], step)
    writer.add_scalar(f"charts/{row['planner']}/simulated_steps_per_second", row["simulated_steps_per_second"], step)


# -- the experiment ------------------------------------------------------------------------------
def run_experiment(config: PlanConfig, options: list[Option], option_max_steps: int, out: Path) -> dict:
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    ex = config.experiment
    env = make_task_env(config)
    env.reset(seed=ex.seed)
    simulator = PickPlaceSimulator.from_env(env)
    start = simulator.state_of_env(env)
    optimal = simulator.optimal_return(start, config.task.max_steps)
    kinds = ["options", "flat"] if ex.planners == "both" else [ex.planners]
    writer = SummaryWriter(str(out))
    writer.add_text("config", "```\n" + yaml.safe_dump(to_dict(config), sort_keys=False) + "```")
    writer.add_custom_scalars(DASHBOARD)
    writer.add_scalar("plan/optimal_return", optimal, 0)
    episodes: list[Episode] = []
    total = len(kinds) * len(budgets(config)) * ex.runs
    bar = tqdm(total=total, disable=not ex.progress, unit="episode", dynamic_ncols=True)
    with open(out / "episodes.csv", "w", newline="") as handle:
        table = csv.DictWriter(handle, EPISODE_FIELDS)
        table.writeheader()
        for sims in budgets(config):
            for kind in kinds:
                for run in range(ex.runs):
                    env_seed, planner_seed = run_seeds(ex.seed, run)
                    planner = MCTS(
                        simulator,
                        config.mcts,
                        options if kind == "options" else (),
                        config.task.max_steps,
                        option_max_steps,
                        planner_seed,
                    )
                    ret, steps, decisions, placed, seconds, simulated = play_episode(
                        env, simulator, planner, sims, env_seed
                    )
                    episode = Episode(
                        kind,
                        sims,
                        run,
                        env_seed,
                        ret,
                        steps,
                        decisions,
                        placed,
                        seconds / decisions,
                        simulated,
                        simulated / seconds if seconds > 0 else 0.0,
                    )
                    episodes.append(episode)
                    table.writerow(episode.row())
                    handle.flush()
                    writer.add_scalar(f"episodes/{kind}/log2_sims_{int(math.log2(sims))}/return", ret, run)
                    bar.update(1)
                    bar.set_postfix(planner=kind, sims=sims, ret=f"{ret:.0f}")
    bar.close()
    rows = summarise(episodes, config, optimal)
    with open(out / "results.csv", "w", newline="") as handle:
        table = csv.DictWriter(handle, RESULT_FIELDS)
        table.writeheader()
        table.writerows(rows)
    for row in rows:
        log_row(writer, row)
    title = figure_title(config)
    for key, fig in draw_figures(rows, optimal, title).items():
        fig.savefig(out / f"figure5{key}.png")
        writer.add_figure(f"figure5/{key}", fig, 0)  # closes the figure
    writer.close()
    reached = first_reaching(rows)
    summary = {"optimal_return": optimal, "optimal_tolerance": ex.optimal_tolerance, "first_reaching_optimal": reached}
    if reached.get("options") and reached.get("flat"):
        summary["flat_over_options_budget_ratio"] = reached["flat"] / reached["options"]
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return {"rows": rows, **summary}


def main(argv: list[str] | None = None) -> int:
    import matplotlib

    matplotlib.use("Agg")  # figures go to files
    parser = argparse.ArgumentParser(
        prog="hel-plan", description="Option-based hierarchical MCTS vs flat MCTS on Pickup-and-Place (Figure 5)."
    )
    parser.add_argument("--config", type=Path, help="YAML plan config (defaults for everything it omits)")
    parser.add_argument(
        "--options",
        type=Path,
        metavar="RUN_DIR",
        help="the hel-train run whose options to plan with (sets experiment.options_run)",
    )
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="e.g. experiment.runs=10 mcts.exploration=2")
    args = parser.parse_intermixed_args(argv)  # overrides may come before --config and --options, too
    try:
        config = validate(load_config(PlanConfig, args.config, args.overrides), str(args.config or "config"))
        env = make_task_env(config)
        if args.options is not None:
            config.experiment.options_run = str(args.options)
        options, option_max_steps = [], 400
        if config.experiment.planners != "flat":
            if config.experiment.options_run is None:
                raise ConfigError(f"experiment.planners={config.experiment.planners} needs --options RUN_DIR")
            options, option_max_steps = load_options(Path(config.experiment.options_run), env.world)
            check_model_gamma(config, options, Path(config.experiment.options_run))
    except (ConfigError, MapError) as err:
        print(f"hel-plan: {err}", file=sys.stderr)
        return 2
    out = new_out_dir(config)
    (out / "config.yaml").write_text(yaml.safe_dump(to_dict(config), sort_keys=False))
    print(f"hel-plan: writing {out}", file=sys.stderr)
    result = run_experiment(config, options, option_max_steps, out)
    reached = ", ".join(
        f"{k}: {v if v is not None else 'not reached'}" for k, v in result["first_reaching_optimal"].items()
    )
    print(f"hel-plan: V* = {result['optimal_return']:.2f}; first budget reaching it: {reached}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
