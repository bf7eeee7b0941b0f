"""Throughput, memory and exploration quality of the exploring agents, each measured for real.

Run: ``python benchmarks/bench_agent.py`` (about 10 minutes), ``--throughput-only`` (table 1) or
``--quick`` (a smoke version).

1. Agent steps/s with all learning on (model update every step, intrinsic reward, re-planning
   every K steps; for surprise_hel also option discovery, option updates every T steps and the
   option override) and peak RSS, per world size, agent and features. Each configuration runs
   in its own fresh subprocess pinned to one core with one torch thread, so its peak RSS is its
   own; warm-up steps are not timed. surprise_hel is measured with all 20 options: after its
   warm-up, the options of subgoals it has not reached yet are created and learned too; on 10x10
   with each rule of ``OPTION_RULES`` (the option learning before issue 13, each model_learning).
   Targets: surprise >= 1,000 steps/s on 10x10 one-hot and within 2 GiB on 20x20 one-hot;
   surprise_hel >= 500 steps/s on 10x10 with 20 options and within 4 GiB on 20x20 one-hot.
2. surprise_hel vs the flat surprise explorer vs uniform random primitives at equal steps on
   household 10x10 (one-hot): visited states and model accuracy at 1/8, 1/4, 1/2 and all of the
   run, mean +- sample std over seeds, and on how many seeds surprise_hel beat the others.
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
AGENTS = ("surprise_hel", "surprise", "random")
# (size, agent, features) -> (target text, check on the measured row)
TARGETS = {
    ("10x10", "surprise", "onehot"): (">= 1,000 steps/s", lambda r: r["sps"] >= 1_000),
    ("20x20", "surprise", "onehot"): ("<= 2,048 MiB", lambda r: r["peak_mib"] <= 2_048),
    ("10x10", "surprise_hel", "onehot"): (">= 500 steps/s", lambda r: r["sps"] >= 500),
    ("20x20", "surprise_hel", "onehot"): ("<= 4,096 MiB", lambda r: r["peak_mib"] <= 4_096),
}
# How surprise_hel's options learn (its rows): the defaults; "old", the rule before issue 13 (5 TD and 30
# value sweeps an update, however far from converged, simulated); and each model_learning, converged.
OPTION_RULES = {
    "default": [],
    "old": [
        "options.model_learning=simulated", "options.model_solver=td", "options.model_iterations=5",
        "options.model_tolerance=0", "options.iterations=30", "options.value_tolerance=0",
    ],
    "simulated": ["options.model_learning=simulated"],
    "replayed": ["options.model_learning=replayed"],
}  # fmt: skip
CONFIGS = (
    [(size, "surprise", f, "default") for size in ENV_IDS for f in ("onehot", "compact")]
    + [("10x10", "surprise_hel", "onehot", rule) for rule in ("old", "simulated", "replayed")]
    + [("20x20", "surprise_hel", "onehot", "default")]
)


def pin(cpu: int) -> None:
    """This process on one core; torch gets one thread from ``run.threads=1`` in the Trainer."""
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {cpu})


def make_trainer(size: str, agent: str, features: str, seed: int, steps: int, rule: str = "default"):
    from hel_torch.config import TrainConfig
    from hel_torch.configtools import load_config
    from hel_torch.experiments.train import Trainer

    overrides = [
        f"env.id={ENV_IDS[size]}",
        f"agent={agent}",
        f"model.features={features}",
        f"seed={seed}",
        f"run.total_steps={steps}",
        "run.threads=1",
        "eval.every=1000000",
        "eval.images=false",
        "run.progress=false",
        "run.checkpoint_every=1000000000",
        *OPTION_RULES[rule],
    ]
    return Trainer(load_config(TrainConfig, None, overrides))


def measure_one(size: str, agent: str, features: str, rule: str, steps: int, warmup: int, cpu: int) -> dict:
    """Runs in a fresh subprocess: steps/s after ``warmup`` untimed steps, and this process's peak RSS."""
    pin(cpu)
    import torch

    trainer = make_trainer(size, agent, features, seed=0, steps=warmup + steps, rule=rule)
    assert torch.get_num_threads() == 1
    trainer.take_steps(warmup)
    options = trainer.agent.options
    if trainer.agent.uses_options:
        options.discover_all().update(trainer.agent.model, trainer.agent.tries, trainer.agent.replay.transitions())
    start = time.perf_counter()
    trainer.take_steps(steps)
    elapsed = time.perf_counter() - start
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    return {
        "size": size,
        "agent": agent,
        "features": features,
        "rule": rule,
        "steps": steps,
        "sps": steps / elapsed,
        "peak_mib": peak_mib,
        "options": len(options) if trainer.agent.uses_options else 0,
    }


def throughput_table(steps: dict[tuple[str, str], int], warmup: dict[tuple[str, str], int], cpu: int) -> None:
    print("1. Agent steps/s with all learning on (1 core, 1 torch thread; warm-up steps not timed)")
    print(
        f"{'env':6s} {'agent':13s} {'features':9s} {'option rule':11s} {'options':>7s} {'steps':>6s} {'steps/s':>9s} "
        f"{'peak MiB':>9s}  target"
    )
    for size, agent, features, rule in CONFIGS:
        n, w = steps[size, agent], warmup[size, agent]
        cmd = [sys.executable, __file__, "--one", size, agent, features, rule, str(n), str(w), str(cpu)]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        r = json.loads(out.strip().splitlines()[-1])
        target = ""
        if (size, agent, features) in TARGETS:
            text, check = TARGETS[size, agent, features]
            target = f"{text}: {'met' if check(r) else 'MISSED'}"
        print(
            f"{size:6s} {agent:13s} {features:9s} {rule if r['options'] else '-':11s} {r['options']:7d} "
            f"{r['steps']:6d} {r['sps']:9,.0f} {r['peak_mib']:9,.0f}  {target}".rstrip()
        )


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
        trainer.take_steps(mark - done)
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
    tasks = [(agent, seed, steps) for seed in seeds for agent in AGENTS]
    with ctx.Pool(2, initializer=init_worker, initargs=(queue,)) as pool:
        results = {(r["agent"], r["seed"]): r for r in pool.map(explore, tasks, chunksize=1)}
    print(f"2. Household 10x10 (910 cells), one-hot, seeds {seeds[0]}..{seeds[-1]}: mean ± sample std at equal steps")
    for key, digits, label in (("visited", 1, "visited states"), ("accuracy", 4, "model accuracy")):
        print(f"   {label}")
        print(f"{'steps':>8s} " + " ".join(f"{agent:>17s}" for agent in AGENTS) + "   HEL > flat   HEL > random")
        for mark in milestones(steps):
            col = {agent: [float(results[agent, seed][key][mark]) for seed in seeds] for agent in AGENTS}
            beats = {other: sum(h > o for h, o in zip(col["surprise_hel"], col[other])) for other in AGENTS[1:]}
            print(
                f"{mark:8d} "
                + " ".join(f"{mean_std(col[agent], digits):>17s}" for agent in AGENTS)
                + f"   {beats['surprise']:>4d}/{len(seeds)}   {beats['random']:>8d}/{len(seeds)}"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a fast smoke version with few steps and seeds")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(10)), help="seeds of table 2")
    parser.add_argument("--explore-steps", type=int, default=20_000, help="steps per run of table 2")
    parser.add_argument("--throughput-only", action="store_true", help="table 1 only (about 3 minutes)")
    parser.add_argument(
        "--one",
        nargs=7,
        metavar=("SIZE", "AGENT", "FEATURES", "RULE", "STEPS", "WARMUP", "CPU"),
        help=argparse.SUPPRESS,
    )  # internal: one configuration of table 1, as a JSON line
    args = parser.parse_args()
    if args.one:
        size, agent, features, rule, steps, warmup, cpu = args.one
        print(json.dumps(measure_one(size, agent, features, rule, int(steps), int(warmup), int(cpu))))
        return
    steps = {
        ("10x10", "surprise"): 5000,
        ("20x20", "surprise"): 3000,
        ("10x10", "surprise_hel"): 3000,
        ("20x20", "surprise_hel"): 1000,
    }
    warmup = {
        ("10x10", "surprise"): 200,
        ("20x20", "surprise"): 200,
        ("10x10", "surprise_hel"): 5000,
        ("20x20", "surprise_hel"): 3000,
    }
    if args.quick:
        steps = {key: 200 for key in steps}
        warmup = {key: 100 for key in warmup}
        args.seeds, args.explore_steps = args.seeds[:2], 1000
    start = time.perf_counter()
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [0]
    throughput_table(steps, warmup, cpus[0])
    print()
    if not args.throughput_only:
        comparison_table(args.seeds, args.explore_steps, cpus)
        print()
    print(f"3. Total wall time: {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
