"""A short look at the worlds: random primitive actions on each Household map.

``python -m hel_torch.demo`` prints, per map, how many distinct cells a uniformly random walk
visits and the map with the robot's final position. (The training script replaces this as the
default run once it exists.)
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import hel_torch  # noqa: F401  (registers the environments)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    for env_id in ("hel_torch/HouseholdExplore-10x10-v0", "hel_torch/HouseholdExplore-20x20-v0"):
        env = gym.make(env_id, render_mode="ansi")
        cell, _ = env.reset(seed=args.seed)
        rng = np.random.default_rng(args.seed)
        visited = {cell}
        for action in rng.integers(0, 4, size=args.steps):
            cell, *_ = env.step(action)
            visited.add(cell)
        n = env.unwrapped.world.n_cells
        print(f"{env_id}: {len(visited)}/{n} cells visited by {args.steps} random steps")
        print(env.render())


if __name__ == "__main__":
    main()
