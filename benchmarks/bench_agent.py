"""Throughput, memory and exploration quality of the exploring agent, each measured for real.

Run: ``python benchmarks/bench_agent.py`` (a few minutes) or ``--quick`` (a smoke version).

1. Agent steps/s with all learning on (model update every step, intrinsic reward, re-planning
   every K steps) and peak RSS, for household 10x10 and 20x20 x one-hot and compact features,
   agent=surprise. Each configuration runs in its own fresh subprocess pinned to one core with one
   torch thread, so its peak RSS is its own. The warm-up steps are not timed.
   Targets: >= 1,000 steps/s on 10x10 one-hot; 20x20 one-hot within 2 GiB of peak RSS.
2. Flat surprise explorer vs uniform random primitives at equal steps on household 10x10
   (one-hot): visited states and model accuracy at 1/8, 1/4, 1/2 and all of the run, mean +-
   sample std over seeds, and on how many seeds surprise visited more.
3. The total wall time.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import statistics
import subprocess
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

ENV_IDS = {"10x10": "hel_torch/HouseholdExplore-10x10-v0", "20x20": "hel_torch/HouseholdExplore-20x20-v0"}
TARGET_SPS = 1_000  # steps/s, 10x10 one-hot
TARGET_MIB = 2 * 1024  # peak RSS, 20x20 one-hot


def pin(cpu: int) -> None:
    """This process on one core; torch gets one thread from ``run.threads=1`` in the Trainer."""
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {cpu})


def make_trainer(size: str, agent: str, features: str, seed: int, steps: int):
    from hel_torch.config import TrainConfig
    from hel_torch.configtools import load_config
    from hel_torch.train import Trainer

    overrides = [f"env.id={ENV_IDS[size]}", f"agent={agent}", f"model.features={features}", f"seed={seed}",
                 f"run.total_steps={steps}", "run.threads=1", "eval.every=1000000", "eval.images=false",
                 "run.progress=false", "run.checkpoint_every=1000000000"]
    return Trainer(load_config(TrainConfig, None, overrides))


def run_steps(trainer, steps: int) -> None:
    """The loop of ``Trainer.train`` without logging or checkpoints: act, step, learn."""
    cell, agent, env = trainer.cell, trainer.agent, trainer.env
    for _ in range(steps):
        action = agent.act(cell)
        next_cell, *_ = env.step(action)
        agent.observe(cell, action, next_cell)
        cell = next_cell
    trainer.cell = cell


def measure_one(size: str, features: str, steps: int, warmup: int, cpu: int) -> dict:
    """Runs in a fresh subprocess: steps/s after ``warmup`` untimed steps, and this process's peak RSS."""
    pin(cpu)
    import torch

    trainer = make_trainer(size, "surprise", features, seed=0, steps=warmup + steps)
    assert torch.get_num_threads() == 1
    run_steps(trainer, warmup)
    start = time.perf_counter()
    run_steps(trainer, steps)
    elapsed = time.perf_counter() - start
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    return {"size": size, "features": features, "steps": steps, "sps": steps / elapsed, "peak_mib": peak_mib}


def throughput_table(steps: dict[str, int], warmup: int, cpu: int) -> None:
    print(f"1. Agent steps/s, all learning on (agent=surprise, 1 core, 1 torch thread, {warmup} warm-up steps)")
    print(f"{'env':8s} {'features':9s} {'steps':>6s} {'steps/s':>9s} {'peak MiB':>9s}  target")
    for size in ENV_IDS:
        for features in ("onehot", "compact"):
            cmd = [sys.executable, __file__, "--one", size, features, str(steps[size]), str(warmup), str(cpu)]
            out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
            r = json.loads(out.strip().splitlines()[-1])
            target = ""
            if (size, features) == ("10x10", "onehot"):
                target = f">= {TARGET_SPS:,} steps/s: {'met' if r['sps'] >= TARGET_SPS else 'MISSED'}"
            elif (size, features) == ("20x20", "onehot"):
                target = f"<= {TARGET_MIB:,} MiB: {'met' if r['peak_mib'] <= TARGET_MIB else 'MISSED'}"
            print(f"{size:8s} {features:9s} {r['steps']:6d} {r['sps']:9,.0f} {r['peak_mib']:9,.0f}  {target}".rstrip())


def init_worker(cpus) -> None:
    pin(cpus.get())


def milestones(steps: int) -> list[int]:
    """Equal-step comparison points: an eighth, a quarter, half and all of the run."""
    return sorted({max(1, steps // 8), max(1, steps // 4), max(1, steps // 2), steps})


def explore(task: tuple[str, int, int]) -> dict:
    agent, seed, steps = task
    trainer = make_trainer("10x10", agent, "onehot", seed, steps)
    visited, accuracy, done = {}, {}, 0
    for mark in milestones(steps):
        run_steps(trainer, mark - done)
        done = mark
        visited[mark] = trainer.agent.visited_states()
        accuracy[mark] = trainer.evaluator(trainer.agent.model)["accuracy"]
    return {"agent": agent, "seed": seed, "visited": visited, "accuracy": accuracy}


def mean_std(values: list[float], digits: int) -> str:
    std = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{statistics.mean(values):.{digits}f} ± {std:.{digits}f}"


def comparison_table(seeds: list[int], steps: int, cpus: list[int]) -> None:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    for i in range(2):
        queue.put(cpus[i % len(cpus)])
    tasks = [(agent, seed, steps) for seed in seeds for agent in ("surprise", "random")]
    with ctx.Pool(2, initializer=init_worker, initargs=(queue,)) as pool:
        results = {(r["agent"], r["seed"]): r for r in pool.map(explore, tasks, chunksize=1)}
    print(f"2. Surprise explorer vs uniform random primitives: household 10x10 (910 cells), one-hot, "
          f"seeds {seeds[0]}..{seeds[-1]}, mean ± sample std")
    print(f"{'steps':>8s} {'visited (surprise)':>19s} {'visited (random)':>17s} {'acc (surprise)':>16s} "
          f"{'acc (random)':>16s}  surprise > random (visited)")
    for mark in milestones(steps):
        col = {(agent, key): [float(results[agent, seed][key][mark]) for seed in seeds]
               for agent in ("surprise", "random") for key in ("visited", "accuracy")}
        wins = sum(a > b for a, b in zip(col["surprise", "visited"], col["random", "visited"]))
        print(f"{mark:8d} {mean_std(col['surprise', 'visited'], 1):>19s} {mean_std(col['random', 'visited'], 1):>17s} "
              f"{mean_std(col['surprise', 'accuracy'], 4):>16s} {mean_std(col['random', 'accuracy'], 4):>16s}  "
              f"{wins}/{len(seeds)} seeds")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a fast smoke version with few steps and seeds")
    parser.add_argument("--steps-10x10", type=int, default=5000, help="timed steps on 10x10 (table 1)")
    parser.add_argument("--steps-20x20", type=int, default=3000, help="timed steps on 20x20 (table 1)")
    parser.add_argument("--warmup", type=int, default=200, help="untimed steps before timing (table 1)")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(5)), help="seeds of table 2")
    parser.add_argument("--explore-steps", type=int, default=20_000, help="steps per run of table 2")
    parser.add_argument("--one", nargs=5, metavar=("SIZE", "FEATURES", "STEPS", "WARMUP", "CPU"),
                        help=argparse.SUPPRESS)  # internal: one configuration of table 1, as a JSON line
    args = parser.parse_args()
    if args.one:
        size, features, steps, warmup, cpu = args.one
        print(json.dumps(measure_one(size, features, int(steps), int(warmup), int(cpu))))
        return
    if args.quick:
        args.steps_10x10, args.steps_20x20, args.warmup = 300, 200, 50
        args.seeds, args.explore_steps = args.seeds[:2], 1000
    start = time.perf_counter()
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [0]
    throughput_table({"10x10": args.steps_10x10, "20x20": args.steps_20x20}, args.warmup, cpus[0])
    print()
    comparison_table(args.seeds, args.explore_steps, cpus)
    print()
    print(f"3. Total wall time: {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
