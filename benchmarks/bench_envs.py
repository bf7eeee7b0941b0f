"""Throughput of the worlds: gymnasium ``step`` through ``gymnasium.make``, and the batched step.

Run on one core: ``python benchmarks/bench_envs.py`` (the Makefile's ``make bench``).
Targets (issue "Foundation"): >= 50,000 env steps/s; >= 5,000,000 batched cell transitions/s.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import hel_torch  # noqa: E402,F401


def env_steps_per_second(env_id: str, steps: int) -> float:
    env = gym.make(env_id)
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 4, size=steps).tolist()
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def batched_cells_per_second(env_id: str, robots: int, repeats: int) -> float:
    world = gym.make(env_id).unwrapped.world
    rng = np.random.default_rng(0)
    cells = rng.integers(0, world.n_cells, size=robots)
    actions = rng.integers(0, 4, size=robots)
    world.step_cells(cells, actions, rng)  # warm-up
    start = time.perf_counter()
    for _ in range(repeats):
        cells = world.step_cells(cells, actions, rng)
    return robots * repeats / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200_000)
    parser.add_argument("--robots", type=int, default=100_000)
    parser.add_argument("--repeats", type=int, default=50)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    print(f"{'env':45s} {'step/s (gym.make)':>18s} {'batched cells/s':>18s}")
    for size in ("10x10", "20x20"):
        for task in ("Explore", "PickPlace"):
            env_id = f"hel_torch/Household{task}-{size}-v0"
            sps = env_steps_per_second(env_id, args.steps)
            batched = batched_cells_per_second(env_id, args.robots, args.repeats) if task == "Explore" else None
            print(f"{env_id:45s} {sps:18,.0f} {batched:18,.0f}" if batched else f"{env_id:45s} {sps:18,.0f}")


if __name__ == "__main__":
    main()
