"""The best return a chain of a run's options can reach on the Pickup-and-Place task, exactly.

Run: ``python benchmarks/option_chain_value.py RUN_DIR [--config configs/plan_10x10.yaml]``, or with
``--exact`` instead of RUN_DIR: every option of the map, planned in the true model (the option set's
own limit, whatever a run learns).

Option-based MCTS (``hel-plan``) chooses among primitives and the learned options. Where it levels
off short of V*, is the search to blame or the options? This solves, by value iteration in the
true world, the task's semi-Markov decision problem whose choices are the run's options only
(each with its *true* model under its own learned policy, :func:`hel_torch.experiments.option_check.exact_option_model`,
undiscounted: expected steps and the termination distribution), primitives only at cells where no
option may start. Rewards as in the task (−1 a step, +10 on entering the object's cell without
it, +10 on entering the destination with it); a pickup is counted only where an option ends, not
on a cell it passes. Printed: that optimum from the start cell, to compare with V* (every primitive
everywhere; hel-plan prints it, −55.7 on the paper's 10x10 task).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")


from hel_torch.config import OptionsConfig  # noqa: E402
from hel_torch.configtools import load_config  # noqa: E402
from hel_torch.experiments.option_check import option_chain_value  # noqa: E402
from hel_torch.experiments.plan import load_option_set, make_task_env  # noqa: E402
from hel_torch.learning.transition_model import TransitionModel  # noqa: E402
from hel_torch.planning.plan_config import PlanConfig  # noqa: E402
from hel_torch.skills.options import OptionSet  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, nargs="?", help="a hel-train run with learned options")
    parser.add_argument("--exact", action="store_true", help="every option planned in the true model, no run")
    parser.add_argument("--config", default="configs/plan_10x10.yaml", help="the hel-plan task config")
    args = parser.parse_args()
    config = load_config(PlanConfig, args.config)
    env = make_task_env(config)
    if args.exact == (args.run_dir is not None):
        parser.error("give a RUN_DIR or --exact")
    if args.exact:
        option_config = OptionsConfig(model_learning="simulated")  # no replay: the true model's expected steps
        option_set = OptionSet.from_config(env.world, option_config, config.mcts.gamma)
        option_set.discover_all().update(TransitionModel.exact(env.world))
    else:
        option_set, _ = load_option_set(args.run_dir, env.world)
    t = config.task
    world = env.world
    values = option_chain_value(
        option_set, world.subgoals[t.object_at], world.subgoals[t.destination], t.step_reward, t.pickup_reward
    )
    start = world.start_cell
    print(f"options only (true models, undiscounted), from {world.rc(start)}: {values[0, start]:.1f}")


if __name__ == "__main__":
    main()
