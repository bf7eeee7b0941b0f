"""How fast the option learning rule reaches the exact option models, in the true model.

Run: ``python benchmarks/check_options.py [--map household_10x10] [--updates 1 2 5 10 20] [--old]``.

Every subgoal option of the map is discovered and ``OptionSet.update`` is called with the true
transition model (``TransitionModel.exact``) and the run defaults (value iteration and TD sweeps
until their residuals are within ``options.value_tolerance`` and ``model_tolerance``, γ = 0.99, 6
successors; simulated backups), as a ``hel-train`` run does every T steps; ``--old``: the rule
before issue 13 instead, exactly 30 value-iteration and 5 TD sweeps an update. After
each number of updates in ``--updates``, the options are checked against dynamic programming
(:mod:`hel_torch.experiments.option_check`): printed, the worst and the median over options of each error,
and after the first update the whole table. What is left is then the learning rule's own error,
not the learned transition model's; ``hel-check-options RUN_DIR`` measures both together on a run.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from hel_torch.config import OptionsConfig  # noqa: E402
from hel_torch.envs import World  # noqa: E402
from hel_torch.experiments.option_check import METRICS, check_options, table  # noqa: E402
from hel_torch.learning.transition_model import TransitionModel  # noqa: E402
from hel_torch.skills.options import OptionSet  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--map", default="household_2x2", help="built-in map name or map file")
    parser.add_argument("--slip", type=float, default=0.2)
    parser.add_argument("--updates", type=int, nargs="+", default=[1, 2, 3, 5, 10, 20])
    parser.add_argument("--old", action="store_true", help="exactly 30 value and 5 TD sweeps an update")
    args = parser.parse_args()
    world = World.from_map(args.map, slip=args.slip)
    c = OptionsConfig()
    if args.old:
        c.iterations, c.model_iterations, c.value_tolerance, c.model_tolerance = 30, 5, 0.0, 0.0
        c.model_solver = "td"
    options = OptionSet(
        world, 6, 0.99, successors=6, iterations=c.iterations, model_iterations=c.model_iterations, lr=1.0,
        min_value=0.05, value_tolerance=c.value_tolerance, model_tolerance=c.model_tolerance,
        model_solver=c.model_solver,
    ).discover_all()  # fmt: skip
    model = TransitionModel.exact(world)
    print(f"{args.map} (slip {args.slip}): {len(options)} options; worst / median over options")
    print(f"{'updates':>8}" + "".join(f"{m:>22}" for m in METRICS) + f"{'check s':>9}")
    done = 0
    for target in sorted(args.updates):
        while done < target:
            options.update(model)
            done += 1
        clock = time.perf_counter()
        checks = check_options(options)
        seconds = time.perf_counter() - clock
        cells = []
        for metric in METRICS:
            values = np.array([c[metric] for c in checks.values()])
            cells.append(f"{values.max():>11.3g} / {np.median(values):<8.3g}")
        print(f"{done:>8}" + "".join(cells) + f"{seconds:>9.2f}")
        if done == 1:
            first = table(checks)
    if 1 in args.updates:
        print("\nafter one update:")
        print(first)


if __name__ == "__main__":
    main()
