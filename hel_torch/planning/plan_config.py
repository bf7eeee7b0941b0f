"""The configuration of ``hel-plan``: phase 2 of the paper (§5.1 second phase, §5.3.2, Figure 5).

Loaded once at the edge (``hel-plan --config configs/plan_10x10.yaml key=value ...``) by
:func:`hel_torch.configtools.load_config`, like :class:`hel_torch.config.TrainConfig`. The
paper fixes the task (object at g5, destination g9, robot at (1, 1), horizon 400, rewards −1 /
+10 / +10) and the x-axis of Figure 5 (simulations per decision, powers of two up to 2^18, 100
runs a point); it leaves the search itself open, so every MCTS constant here is ours, with its
default and the reason for it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from hel_torch.configtools import ConfigError, field_range


@dataclass
class TaskConfig:
    """The Pickup-and-Place instance (paper §5.3.2); the robot starts at the map's start, (1, 1)."""

    map_file: str = field_range("household_10x10", help="built-in map name or map file (household_20x20 for 20x20)")
    slip: float = field_range(0.2, ge=0.0, le=1.0, help="probability of moving perpendicular to the intent")
    object_at: str = field_range("g5", help="goal where the object lies")
    destination: str = field_range("g9", help="goal where it must be placed")
    max_steps: int = field_range(400, ge=1, help="the maximal planning horizon: an episode truncates after it")
    step_reward: float = field_range(-1.0, help="reward of every primitive step")
    pickup_reward: float = field_range(10.0, help="added on the step that picks the object up")
    place_reward: float = field_range(10.0, help="added on the step that places it (the episode ends)")


@dataclass
class MCTSConfig:
    """UCT with a generative model (Kocsis & Szepesvári 2006), flat or over options (see hel_torch.planning.mcts)."""

    # 0.5 rather than UCB1's sqrt(2): the normalising range spans failed rollouts (about -100) to
    # successes, so one step of difference is ~1% of it; on the 4-room test map c = 0.5 beat 1.0
    # for flat MCTS at 256 simulations (mean return -11 vs -20) and tied for the option-based one.
    exploration: float = field_range(
        0.5, ge=0.0, help="c of UCB1, Q̂(s,a) + c·sqrt(ln N(s) / N(s,a)), on values min-max normalised to [0, 1]"
    )
    gamma: float = field_range(
        0.99, gt=0.0, le=1.0, help="planning discount γ (the phase-1 γ); an option of k steps discounts by γ^k"
    )
    max_depth: int = field_range(
        400, ge=1, help="decisions (primitives or options) along one simulation's tree path before the rollout"
    )
    rollout: Literal["uniform", "primitives", "none", "option_models"] = field_range(
        "option_models",
        help="leaf evaluation: uniform over the planner's own actions at each state (options too, for the "
        "option-based planner), uniform over primitives, none (value 0), or option_models (the leaf's value "
        "under the options' learned models, U^o r + P^o V over the options alone; needs the options' γ = "
        "mcts.gamma; the flat planner rolls out uniform primitives)",
    )
    primitives: Literal["always", "where_no_option"] = field_range(
        "where_no_option",
        help="the option-based planner's primitives: a choice at every state beside the options there, or only "
        "at states where no option may start (the options' own SMDP)",
    )
    # auto: a Bellman backup where leaves are model values (deterministic: mean returns would drag a
    # well-valued action down with the exploratory choices below it, and the option-based planner then
    # preferred loops ending at a leaf: D4 and back by g5, 15 times in one episode at 64 simulations),
    # UCT's mean where they are random rollouts (a max over noisy returns is optimistic: flat MCTS
    # with max backups placed the object in 2 of 10 episodes at 1,024 simulations, with mean 9).
    backup: Literal["auto", "mean", "max"] = field_range(
        "auto",
        help="what a node passes up to its parent: the simulation's return (mean: UCT's Q is the mean return) or "
        "the value of its best action so far (max: Q(s, a) averages R + γ^k max_a' Q(s', a') over the sampled "
        "s'); auto: max where leaves are valued by the options' models, mean where they are rollouts",
    )
    rollout_steps: int = field_range(400, ge=0, help="most primitive steps of one rollout; the horizon also bounds it")


@dataclass
class ExperimentConfig:
    """Figure 5: R runs per (planner, budget), budgets 2^min .. 2^max simulations per decision."""

    planners: Literal["both", "flat", "options"] = field_range("both", help="which planners to run")
    min_log2_simulations: int = field_range(0, ge=0, le=30, help="smallest budget: 2^this simulations per decision")
    max_log2_simulations: int = field_range(10, ge=0, le=30, help="largest budget (the paper goes to 2^18)")
    runs: int = field_range(20, ge=1, help="R: episodes per planner and budget (the paper: 100)")
    seed: int = field_range(0, ge=0, help="run r uses env seed and planner seed derived from (seed, r)")
    confidence: float = field_range(0.95, gt=0.0, lt=1.0, help="level of the bootstrap bands")
    bootstrap_resamples: int = field_range(2000, ge=100, help="resamples of scipy.stats.bootstrap (BCa)")
    optimal_tolerance: float = field_range(
        2.0, ge=0.0, help="a budget 'reaches the optimal return' when its mean return is within this of V*"
    )
    options_run: str | None = field_range(
        None, help="the hel-train run directory whose learned options the option-based planner uses (--options)"
    )
    out_dir: str = field_range("runs/plan", help="a fresh directory <map>__plan__<seed>__<time> is made here")
    progress: bool = field_range(True, help="show a progress bar over episodes")


@dataclass
class PlanConfig:
    task: TaskConfig = field(default_factory=TaskConfig)
    mcts: MCTSConfig = field(default_factory=MCTSConfig)
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)


def validate(config: PlanConfig, source: str = "config") -> PlanConfig:
    """Checks across fields, which ``load_config`` cannot make; raises a one-line ConfigError."""
    ex = config.experiment
    if ex.max_log2_simulations < ex.min_log2_simulations:
        raise ConfigError(
            f"{source}: experiment.max_log2_simulations must be >= experiment.min_log2_simulations "
            f"({ex.min_log2_simulations}), got {ex.max_log2_simulations}"
        )
    if config.task.object_at == config.task.destination:
        raise ConfigError(
            f"{source}: task.object_at and task.destination must differ, both are {config.task.object_at}"
        )
    return config


def budgets(config: PlanConfig) -> list[int]:
    """Simulations per decision: 2^min, ..., 2^max."""
    ex = config.experiment
    return [2**k for k in range(ex.min_log2_simulations, ex.max_log2_simulations + 1)]
