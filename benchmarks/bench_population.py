"""Throughput and memory of the population engine: B runs stepped as one batched computation.

Run: ``python benchmarks/bench_population.py`` (household 10x10, every explorer, B = 1, 10, 100),
or e.g. ``--agents surprise_hel --sizes 10x10 20x20 --batches 1 16 --steps 500``, or late in a run:
``--from-runs runs/paper_10x10_s7 --agents surprise_hel --batches 1 25 --steps 1000`` continues the finished
runs of a sweep (seeds 0..B-1, copies of their directories from their last checkpoint) by ``--steps`` timed
steps, with every option discovered, the replay full and option updates every T steps among them.
The memory of a late run without one: ``--all-options --sizes 20x20 --agents surprise_hel --batches 20 30
--warmup 0 --steps 1000`` (every member discovers every option first; step 1,000 updates them all).
A whole run, every phase in its share: ``--agents surprise_hel count --batches 25 --warmup 0 --steps 20000`` (run it
from two worktrees with ``--cpu 0`` and ``--cpu 1`` to compare two versions of the code side by side).
Settings side by side: ``--variants "" "options.model_solver=lstd"`` measures each (world, explorer, B) once
per variant (config overrides, space-separated; "" the defaults), one after the other.

Each (world, explorer, B) runs in a fresh subprocess pinned to one core with one torch thread,
so its peak RSS is its own: B runs of seeds 0..B-1 take ``--warmup`` steps (not timed: the start
of a run, when few options exist, is cheaper than its middle), then ``--steps`` timed steps. The
figure is the aggregate agent steps per second, B x steps / time; its ratio to B = 1 on the same
world and explorer is what the batching buys (issue 14's target: >= 20x for surprise_hel on
household 10x10 with B = 100, and B = 100 within 8 GiB). The last column is the share of the timed
steps spent in option updates: their TD sweeps are dense work on each option's U^o rows, which batching
does not shrink, so with a share f the batching of everything else can give at most 1/f of this B's figure.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

ENV_IDS = {"10x10": "hel_torch/HouseholdExplore-10x10-v0", "20x20": "hel_torch/HouseholdExplore-20x20-v0"}
AGENTS = ("surprise_hel", "surprise", "count_hel", "count", "ex2", "random", "oracle")
# The paper's settings of configs/paper_10x10.yaml (slip 0.2, K = 100, T = 1000).
SHARED = ["env.slip=0.2", "planning.every=100", "options.every=1000", "eval.images=false", "run.progress=false"]


def measure(
    size: str, agent: str, batch: int, warmup: int, steps: int, all_options: bool = False, overrides: tuple = ()
) -> dict:
    """One configuration, in this process: aggregate steps/s and peak RSS. ``all_options``: every member
    discovers every option first, so its tables exist from the start, as late in a run (the memory bound)."""
    import torch

    from hel_torch.config import TrainConfig
    from hel_torch.configtools import load_config
    from hel_torch.experiments.train import batch_of_trainers, take_steps_together

    torch.set_num_threads(1)
    configs = [
        load_config(
            TrainConfig, None, [f"env.id={ENV_IDS[size]}", f"agent={agent}", f"seed={seed}", *SHARED, *overrides]
        )
        for seed in range(batch)
    ]
    trainers = batch_of_trainers(configs, [None] * batch)
    if all_options:
        for trainer in trainers:
            trainer.agent.options.discover_all()
    take_steps_together(trainers, warmup)
    option_clock = _time_option_updates(trainers[0].agent.population)
    clock = time.perf_counter()
    take_steps_together(trainers, steps)
    seconds = time.perf_counter() - clock
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB -> MiB
    return {"sps": batch * steps / seconds, "peak_mib": peak, "options_share": option_clock[0] / seconds}


def _time_option_updates(population) -> list[float]:
    """Time the population's option updates (policies and models of every member: every T steps, and the
    re-plans of overrunning executions) from now on; the one-element list holds their seconds so far."""
    spent, update = [0.0], population.update_options

    def timed(*args, **kwargs):
        clock = time.perf_counter()
        try:
            return update(*args, **kwargs)
        finally:
            spent[0] += time.perf_counter() - clock

    population.update_options = timed
    return spent


def measure_late(runs: str, size: str, agent: str, batch: int, steps: int, overrides: tuple = ()) -> dict:
    """``steps`` more steps of the finished runs of seeds 0..B-1 of a sweep (copies), in this process."""
    import shutil
    import tempfile
    from pathlib import Path

    import torch

    from hel_torch.config import TrainConfig
    from hel_torch.configtools import load_config
    from hel_torch.experiments.train import open_runs, take_steps_together

    torch.set_num_threads(1)
    source = Path(runs) / ENV_IDS[size].split("/")[1] / agent
    with tempfile.TemporaryDirectory() as tmp:
        dirs = []
        for seed in range(batch):
            run_dir = Path(tmp) / f"seed_{seed}"
            shutil.copytree(source / f"seed_{seed}", run_dir)
            (run_dir / "final_metrics.json").unlink()
            dirs.append(run_dir)
        configs = [load_config(TrainConfig, d / "config.yaml", ["run.progress=false", *overrides]) for d in dirs]
        for config in configs:
            config.run.total_steps += steps
        (trainers,) = open_runs(configs, dirs)
        start = trainers[0].step
        option_clock = _time_option_updates(trainers[0].agent.population)
        clock = time.perf_counter()
        take_steps_together(trainers, steps)
        seconds = time.perf_counter() - clock
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    share = option_clock[0] / seconds
    return {"sps": batch * steps / seconds, "peak_mib": peak, "from_step": start, "options_share": share}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["10x10"], choices=sorted(ENV_IDS))
    parser.add_argument("--agents", nargs="+", default=list(AGENTS), choices=AGENTS)
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 10, 100])
    parser.add_argument("--warmup", type=int, default=1000)
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--cpu", type=int, default=0, help="the core every measurement is pinned to")
    parser.add_argument("--from-runs", metavar="SWEEP_DIR", help="continue a finished sweep's runs (late in a run)")
    parser.add_argument(
        "--all-options", action="store_true", help="every option discovered from the start: the memory of a late run"
    )
    parser.add_argument(
        "--variants",
        nargs="+",
        default=[""],
        metavar="OVERRIDES",
        help='settings to measure side by side, each a space-separated list of config overrides ("": the defaults)',
    )
    parser.add_argument("--one", nargs=3, metavar=("SIZE", "AGENT", "B"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one is not None:  # a child: one measurement, printed as JSON
        size, agent, batch = args.one
        overrides = tuple(args.variants[0].split())
        if args.from_runs:
            print(json.dumps(measure_late(args.from_runs, size, agent, int(batch), args.steps, overrides)))
        else:
            row = measure(size, agent, int(batch), args.warmup, args.steps, args.all_options, overrides)
            print(json.dumps(row))
        return 0
    clock = time.perf_counter()
    if args.from_runs:
        print(f"{args.steps} timed steps continuing the runs of {args.from_runs}; one core, one torch thread")
    else:
        print(f"warm-up {args.warmup} steps, then {args.steps} timed steps; one core, one torch thread")
    variant_column = len(args.variants) > 1 or args.variants[0] != ""
    header = f"{'world':>6} {'explorer':>13} {'B':>4} {'steps/s':>9} {'x B=1':>6} {'peak MiB':>9} {'options':>8}"
    print(header + ("  variant" if variant_column else ""))
    for size in args.sizes:
        for agent in args.agents:
            base = {}
            for batch in args.batches:
                for variant in args.variants:
                    child = [sys.executable, __file__, "--one", size, agent, str(batch)]
                    child += ["--warmup", str(args.warmup), "--steps", str(args.steps), "--variants", variant]
                    child += ["--from-runs", args.from_runs] if args.from_runs else []
                    child += ["--all-options"] if args.all_options else []
                    out = subprocess.run(
                        ["taskset", "-c", str(args.cpu), *child], capture_output=True, text=True, check=False
                    )
                    if out.returncode != 0:
                        print(f"{size:>6} {agent:>13} {batch:>4} failed: {out.stderr.strip().splitlines()[-1:]}")
                        continue
                    row = json.loads(out.stdout.strip().splitlines()[-1])
                    if batch == 1:
                        base[variant] = row["sps"]
                    ratio = f"{row['sps'] / base[variant]:.1f}" if variant in base else "-"
                    print(
                        f"{size:>6} {agent:>13} {batch:>4} {row['sps']:>9,.0f} {ratio:>6} {row['peak_mib']:>9,.0f}"
                        f" {row['options_share']:>8.0%}" + (f"  {variant or 'defaults'}" if variant_column else ""),
                        flush=True,
                    )
    print("options: the share of the timed steps spent in option updates (every member's policies and models)")
    print(f"total wall time: {(time.perf_counter() - clock) / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
