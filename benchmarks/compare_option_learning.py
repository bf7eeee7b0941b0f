"""Option models learned by simulation or by replay, in real runs, against dynamic programming.

Run: ``python benchmarks/compare_option_learning.py [--maps household_2x2 household_10x10] [--steps 20000]
[--seeds 0] [--settings NAME ...]`` (each run about a minute on one core).

For each map, seed and setting of ``SETTINGS``, surprise_hel explores ``--steps`` steps (one-hot,
the run defaults but for the setting's overrides; the loop of ``Trainer.train`` without logging),
and its options are checked as ``hel-check-options`` does (:func:`hel_torch.experiments.option_check.check_options`,
exact U^o, P^o of each option's own policy in the true world). Printed per run: the mean and the
worst over options of ``u_rel_l1``, ``p_rel_l1`` and ``gamma_k_error``, over the states where each
option acts (as ``hel-check-options``) and, on a second line, over those where it may start (where
the planners read its model); the mean ``step_ratio``;
the wall time spent in the option updates (all of them, the compute the setting costs); the TD and
value-iteration sweeps of the last update (summed over options) and its largest TD residual; and the
states visited. Equal steps: every row of a map and seed. Equal compute: compare rows whose update
seconds match (the ``..., N sweeps`` settings cap the sweeps to bring one setting's compute down to
another's).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from hel_torch.config import TrainConfig  # noqa: E402
from hel_torch.configtools import load_config  # noqa: E402
from hel_torch.experiments.option_check import check_options, exact_option_model  # noqa: E402
from hel_torch.experiments.train import Trainer  # noqa: E402

OLD = [
    "options.model_solver=td", "options.model_iterations=5", "options.model_tolerance=0", "options.iterations=30",
    "options.value_tolerance=0",
]  # fmt: skip
SETTINGS = {
    "simulated, 5 sweeps (old)": ["options.model_learning=simulated", *OLD],
    "replayed, 5 sweeps": ["options.model_learning=replayed", *OLD],
    "simulated, converged": ["options.model_learning=simulated"],
    "replayed, converged": ["options.model_learning=replayed"],
}
MAPS = {
    "household_2x2": ["env.id=hel_torch/HouseholdExplore-10x10-v0", "env.map_file=household_2x2"],
    "household_10x10": ["env.id=hel_torch/HouseholdExplore-10x10-v0"],
}
ERRORS = ("u_rel_l1", "p_rel_l1", "gamma_k_error")
SHORT = {"u_rel_l1": "U", "p_rel_l1": "P", "gamma_k_error": "E[γᵏ]"}  # column heads


def startable_errors(option, option_set) -> dict[str, float]:
    """The errors of ``check_option`` over the states where the option may start (where planners
    read its model: ``Option.available``), not all the states where it acts: a state the explorer
    never tried the policy's action at has a model from no data, and the option never starts there."""
    u_true, p_true = exact_option_model(option, option_set.options, option_set.world, option_set.gamma)
    u, p = option.model_rows()
    at = np.flatnonzero(option.startable)
    return {
        "u_rel_l1": float(np.abs(u[at] - u_true[at]).sum() / np.abs(u_true[at]).sum()),
        "p_rel_l1": float(np.abs(p[at] - p_true[at]).sum() / np.abs(p_true[at]).sum()),
        "gamma_k_error": float(np.abs(p[at].sum(1) - p_true[at].sum(1)).max()),
    }


def run(map_name: str, seed: int, overrides: list[str], steps: int) -> dict:
    common = ["agent=surprise_hel", f"seed={seed}", f"run.total_steps={steps}", "run.threads=1", "run.progress=false"]
    trainer = Trainer(load_config(TrainConfig, None, MAPS[map_name] + common + overrides))
    agent = trainer.agent
    update, seconds = agent.options.update, [0.0]

    def timed(*args, **kwargs):
        start = time.perf_counter()
        update(*args, **kwargs)
        seconds[0] += time.perf_counter() - start

    agent.options.update = timed  # what ExplorationAgent.observe calls every options.every steps
    trainer.take_steps(steps)
    checks = check_options(agent.options)
    options = [o for o in agent.options if o.learned]
    row = {f"{k} {f}": getattr(np, f)([c[k] for c in checks.values()]) for k in ERRORS for f in ("mean", "max")}
    used = [startable_errors(o, agent.options) for o in options]
    row |= {f"{k} {f} startable": getattr(np, f)([e[k] for e in used]) for k in ERRORS for f in ("mean", "max")}
    row |= {
        "step_ratio": float(np.mean([c["step_ratio"] for c in checks.values()])),
        "update_s": seconds[0],
        "td_sweeps": sum(o.td_sweeps for o in options),
        "vi_sweeps": sum(o.value_sweeps for o in options),
        "td_residual": max(o.td_residual for o in options),
        "options": len(options),
        "visited": agent.visited_states(),
    }
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--maps", nargs="+", default=list(MAPS), choices=list(MAPS))
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    args = parser.parse_args()
    errors = [f"{k} {f}" for k in ERRORS for f in ("mean", "max")]
    extra = ["step_ratio", "update_s", "td_sweeps", "vi_sweeps", "td_residual", "options", "visited"]
    head = errors + extra
    shown = [f"{SHORT[h.split()[0]]} {h.split()[1]}" for h in errors] + extra
    for map_name in args.maps:
        for seed in args.seeds:
            print(f"\n{map_name}, seed {seed}, {args.steps} steps: errors over options (mean, max)")
            print(f"{'setting':28s}" + "".join(f"{h:>12s}" for h in shown), flush=True)
            for name in args.settings:
                row = run(map_name, seed, SETTINGS[name], args.steps)
                print(f"{name:28s}" + "".join(f"{row[h]:>12.4g}" for h in head), flush=True)
                print(f"{'  where it may start':28s}" + "".join(f"{row[h + ' startable']:>12.4g}" for h in errors))


if __name__ == "__main__":
    main()
