"""Where an explorer's KL(Q‖P) sits, by how often each pair was tried: B seeds of one explorer on household
10x10 stepped as one population (the paper's 10x10 settings), and at each chosen step the share of the pairs
tried 0, 1, 2, 3, 4–5, 6–9 and 10+ times, their mean exact KL(Q‖P), their part of the mean, and how many of
them have not yet shown every next state they can have (the one-hot model's support misses one).

    python benchmarks/kl_by_tries.py --agent count --batch 10 --steps 11000 13000 16000
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from hel_torch.config import TrainConfig
from hel_torch.configtools import load_config
from hel_torch.experiments.train import batch_of_trainers, take_steps_together

BUCKETS = [(0, 0), (1, 1), (2, 2), (3, 3), (4, 5), (6, 9), (10, None)]
SETTINGS = ["env.slip=0.2", "planning.every=100", "options.every=1000", "eval.images=false", "run.progress=false"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent", default="surprise_hel")
    parser.add_argument("--batch", type=int, default=10, help="seeds 0..B-1")
    parser.add_argument("--steps", type=int, nargs="+", default=[11000, 13000, 16000])
    parser.add_argument("overrides", nargs="*", help="more config overrides")
    args = parser.parse_args()
    torch.set_num_threads(1)
    configs = [
        load_config(
            TrainConfig,
            None,
            ["env.id=hel_torch/HouseholdExplore-10x10-v0", f"agent={args.agent}", f"seed={seed}", *SETTINGS]
            + args.overrides,
        )
        for seed in range(args.batch)
    ]
    trainers = batch_of_trainers(configs, [None] * args.batch)
    evaluator, done = trainers[0].evaluator, 0
    for step in sorted(args.steps):
        take_steps_together(trainers, step - done)
        done = step
        kls, shown, tries = zip(*(evaluator.pair_kl(t.agent.model) + (t.agent.tries,) for t in trainers))
        kl, shown, tries = np.stack(kls), np.stack(shown), np.stack(tries)
        print(f"{args.agent}, {args.batch} seeds, step {step}: mean KL {kl.mean():.4f}")
        print("  tries | share of pairs | KL a pair | part of the mean | not every next state shown")
        for low, high in BUCKETS:
            inside = (tries >= low) & (tries <= (high if high is not None else np.iinfo(np.int64).max))
            if inside.any():
                label = f"{low}+" if high is None else (f"{low}" if low == high else f"{low}-{high}")
                part = kl[inside].sum() / kl.size
                print(
                    f"  {label:>5} | {inside.mean():14.3f} | {kl[inside].mean():9.3f} | {part:16.4f} |"
                    f" {(~shown[inside]).mean():.2f}"
                )


if __name__ == "__main__":
    main()
