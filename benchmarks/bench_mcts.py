"""Throughput of the planners, and the simulation budget each needs to reach the optimal return.

Run on one core: ``python benchmarks/bench_mcts.py [--options RUN_DIR]``.
Target (issue 6): >= 200,000 simulated env steps/s in rollouts, on one core.

1. **Throughput** on the paper's task (household 10x10, object g5 -> g9, from (1, 1)): searches of
   ``--simulations`` simulations from the start, flat and option-based. Printed: simulations/s,
   simulated env steps/s (tree + rollouts) and rollout steps/s. The options come from a
   ``hel-train`` run (``--options``) or, without one, are learned by OptionSet from the true model.
2. **Budget to the optimum** on a 2x2-room house of 4x4 rooms (slip 0.2, object g2 -> g4, options
   learned by OptionSet from the true model): for budgets 2^0, 2^1, ... per decision, ``--runs``
   episodes each; the first budget whose mean return is within ``--tolerance`` of V* (exact DP),
   per planner (flat; option-based with the defaults; option-based as the paper reads it), and the
   ratio flat / option-based.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from hel_torch.envs import PickPlaceEnv, PickPlaceSimulator, World  # noqa: E402
from hel_torch.experiments.plan import load_options, play_episode, run_seeds  # noqa: E402
from hel_torch.learning.transition_model import TransitionModel  # noqa: E402
from hel_torch.planning.mcts import MCTS  # noqa: E402
from hel_torch.planning.plan_config import MCTSConfig  # noqa: E402
from hel_torch.skills.options import OptionSet  # noqa: E402


def true_model_options(world: World) -> list:
    """Every subgoal option, learned by OptionSet.update from the true transition model."""
    model = TransitionModel.exact(world)
    options = OptionSet(
        world, 6, 0.99, successors=6, iterations=60, model_iterations=1, lr=1.0, min_value=0.05, model_solver="td"
    )
    options.discover_all().update(model)
    return list(options)


# The planners compared: flat MCTS; option-based MCTS with the defaults (leaves valued by the options'
# models, Bellman backups, primitives only where no option may start); and as the paper reads it
# (uniform rollouts over primitives and options, UCT's mean, primitives everywhere).
PAPER_OPTIONS = {"rollout": "uniform", "backup": "mean", "primitives": "always"}


def planners(options: list, **overrides) -> list[tuple[str, list, MCTSConfig]]:
    return [
        ("flat", [], MCTSConfig(**overrides)),
        ("options", options, MCTSConfig(**overrides)),
        ("options, paper's rollouts", options, MCTSConfig(**(overrides | PAPER_OPTIONS))),
    ]


def throughput(
    sim: PickPlaceSimulator, options: list, config: MCTSConfig, simulations: int, repeats: int
) -> tuple[float, float, float]:
    """(simulations/s, simulated env steps/s, rollout steps/s) of searches from the start state."""
    planner = MCTS(sim, config, options, seed=0)
    start = sim.state(sim.world.start_cell)
    planner.search(start, 0, 16)  # warm-up: first blocks of random draws
    planner.reset_counters()
    clock = time.perf_counter()
    for _ in range(repeats):
        planner.search(start, 0, simulations)
    seconds = time.perf_counter() - clock
    steps = planner.tree_steps + planner.rollout_steps
    return planner.simulations / seconds, steps / seconds, planner.rollout_steps / seconds


def budget_to_optimum(max_log2: int, runs: int, tolerance: float) -> None:
    env = PickPlaceEnv("household_2x2", slip=0.2, object_at="g2", destination="g4")
    env.reset(seed=0)
    sim = PickPlaceSimulator.from_env(env)
    optimum = sim.optimal_return(sim.state(sim.world.start_cell), 400)
    options = true_model_options(env.world)
    print(f"\nfour rooms (68 cells), g2 -> g4, slip 0.2: V* = {optimum:.2f}; reached = mean >= V* - {tolerance}")
    print(f"{'planner':26s} {'sims':>6s} {'mean return':>12s} {'s/decision':>11s}")
    first = {}
    for kind, opts, config in planners(options, rollout_steps=100):
        first[kind] = None
        for k in range(max_log2 + 1):
            returns, seconds, decisions = [], 0.0, 0
            for run in range(runs):
                env_seed, planner_seed = run_seeds(0, run)
                planner = MCTS(sim, config, opts, seed=planner_seed)
                ret, _, n, _, secs, _ = play_episode(env, sim, planner, 2**k, env_seed)
                returns.append(ret)
                seconds, decisions = seconds + secs, decisions + n
            mean = float(np.mean(returns))
            print(f"{kind:26s} {2**k:6d} {mean:12.2f} {seconds / decisions:11.4f}", flush=True)
            if mean >= optimum - tolerance:
                first[kind] = 2**k
                break
    print("first budget reaching V*: " + ", ".join(f"{k} {v}" for k, v in first.items()), end="")
    if first["options"] and first["flat"]:
        print(f"; ratio flat/options = {first['flat'] / first['options']:.0f}")
    else:
        print(f" (not reached by 2^{max_log2}: None)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--options", type=Path, help="hel-train run directory (10x10) whose options to use")
    parser.add_argument("--simulations", type=int, default=2048)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--runs", type=int, default=16)
    parser.add_argument("--max-log2", type=int, default=12)
    parser.add_argument("--tolerance", type=float, default=2.0)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    torch.set_num_threads(1)
    env = PickPlaceEnv("household_10x10", object_at="g5", destination="g9")
    env.reset(seed=0)
    sim = PickPlaceSimulator.from_env(env)
    if args.options is not None:
        options, source = load_options(args.options, env.world)[0], f"options of {args.options}"
    else:
        options, source = true_model_options(env.world), "options learned from the true model"
    print(f"household 10x10, g5 -> g9, searches of {args.simulations} simulations from (1, 1); {source}")
    print(f"{'planner':26s} {'simulations/s':>14s} {'sim. env steps/s':>17s} {'rollout steps/s':>16s}")
    for kind, opts, config in planners(options):
        sims, steps, rollout = throughput(sim, opts, config, args.simulations, args.repeats)
        print(f"{kind:26s} {sims:14,.0f} {steps:17,.0f} {rollout:16,.0f}", flush=True)
    budget_to_optimum(args.max_log2, args.runs, args.tolerance)


if __name__ == "__main__":
    main()
