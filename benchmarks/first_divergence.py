"""Where two settings' runs of the same seeds part: the first step whose transition differs, seed by seed.

Run: ``python benchmarks/first_divergence.py --agent count --seeds 25 --steps 20000 --a "options.greedy_ties=primitives"
--b "options.greedy_ties=primitives options.model_solver=lstd"`` (household 10x10, or ``--size 20x20``, at the
paper's settings of ``bench_population.py``). Each setting runs the seeds as one population for ``--steps`` steps;
then each seed's replays (cell, action, next cell of every step, in order) are compared. "same" means every
transition of the run is equal: a decision that differed would have shown in the action or, through the env's
generator, in every step after. Session 38 used it to find where the option models' last digits reach count's
choices (a setting that changes no decision gives "same" for every seed).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

# The paper's settings and the worlds, as the population benchmark's (this folder is on the path of a script in it).
from bench_population import ENV_IDS, SHARED

from hel_torch.config import TrainConfig
from hel_torch.configtools import load_config
from hel_torch.experiments.train import batch_of_trainers, take_steps_together


def transitions(env_id: str, agent: str, seeds: range, steps: int, overrides: list[str]) -> list[np.ndarray]:
    """Each seed's replay after ``steps`` steps, ``[3, steps]`` (the replay holds every step of a run this short)."""
    configs = [
        load_config(TrainConfig, None, [f"env.id={env_id}", f"agent={agent}", f"seed={seed}", *SHARED, *overrides])
        for seed in seeds
    ]
    trainers = batch_of_trainers(configs, [None] * len(configs))
    take_steps_together(trainers, steps)
    out = []
    for trainer in trainers:
        replay = trainer.agent.replay
        if replay.size < steps:
            raise SystemExit(f"first_divergence: replay.capacity {replay.capacity} holds fewer than --steps {steps}")
        out.append(np.stack([replay.cells, replay.actions, replay.next_cells])[:, :steps])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="10x10", choices=sorted(ENV_IDS), help="the household world")
    parser.add_argument("--agent", default="count")
    parser.add_argument("--seeds", type=int, default=25, help="seeds 0..N-1")
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--a", default="", help="config overrides of the first setting, space-separated")
    parser.add_argument("--b", default="", help="config overrides of the second setting")
    args = parser.parse_args()
    torch.set_num_threads(1)
    seeds = range(args.seeds)
    env_id = ENV_IDS[args.size]
    first, second = (transitions(env_id, args.agent, seeds, args.steps, o.split()) for o in (args.a, args.b))
    same = 0
    for seed, x, y in zip(seeds, first, second):
        differ = np.flatnonzero((x != y).any(0))
        same += not len(differ)
        print(f"{args.agent} seed {seed}: " + (f"first differs at step {differ[0]:,}" if len(differ) else "same"))
    print(f"{same} of {len(seeds)} seeds the same over {args.steps:,} steps")


if __name__ == "__main__":
    main()
