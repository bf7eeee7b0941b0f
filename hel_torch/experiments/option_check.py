"""``hel-check-options``: the learned options against dynamic programming in the true world.

    hel-check-options runs/<a hel-train run>          # a table, one row per learned option
    hel-check-options runs/<a hel-train run> --json   # {"options": {NAME: {"u_rel_l1": ..., ...}}}

An option (:mod:`hel_torch.skills.options`) plans its policy and learns its models U^o, P^o from
the run's data (the replay's next-state frequencies, the learned transition model where the replay
has none; ``options.model_learning``) every T steps. Planning with options (MCTS, Surprise-HEL's
own choices) trusts both, so this module measures how far they are from the truth
(issue 13: "option models and values accurate enough to plan with").

**Exact models.** On the option's local cells L^o, under a policy π over L^o (its own learned one,
or another) and its termination β^o (``option.beta``: the one definition of where it stops), a
step from an acting state s (``option.states``) is either

* a primitive a: occupancy occ(s) = e_s, successors W(s, s') = γ Q(s'|s, a) in the true world, or
* an inner option c (call-and-return): occ(s) = U^c(s, ·) and W(s, ·) = P^c(s, ·), c's own exact
  model (recursively, so it carries γᵏ), mapped into L^o;

and the option's models solve the linear systems over the acting states

    U(s) = occ(s) + Σ_{s'} W(s, s') (1 − β(s')) U(s'),
    P(s) = Σ_{s'} W(s, s') [(1 − β(s')) P(s') + β(s') e_{s'}],

the fixed point that the TD rule of Eqs. 19–20 converges to when its model is the true one. With
γ = 1, Σ_{s'} U(s, s') is the expected number of primitive steps to termination. It is finite only
from the states that cannot reach a set of states the option cycles in forever; from the others
(U = inf, P = nan) it is reported as inf. Like the learned models, the exact ones ignore
``options.max_steps`` (the cap on a running option).

**The optimal option** for the same goal and termination: the policy over primitives that
maximises the discounted probability of ending at the goal (1 there, 0 on ending anywhere
else), by value iteration in the true world. Its expected steps are the yardstick of the own
policy's (``step_ratio``).

**What is reported**, per learned option, over the states where it acts and goes on
(:func:`live_states`: β^o < 1; not where it is lost and hands back): ``u_rel_l1`` = Σ|U_learned −
U_true| / Σ|U_true|, ``p_rel_l1`` the same for P, ``u_max_abs`` and ``p_max_abs`` the largest
entry error, ``gamma_k_error`` = max_s |Σ_{s'} P_learned(s, s') − Σ_{s'} P_true(s, s')| (the error
in E[γᵏ]); and over the states where it may start (``option.startable``; all acting states if
none): ``step_ratio`` = the mean of own / optimal expected steps, ``worst_step_ratio`` and the
cell where it is worst, the mean own and optimal steps. A bad run directory: one line, exit 2.

**What the data allows.** A learner can be no closer to the truth than its data. The run's
replay defines a world of its own, :class:`ReplayDynamics`: each pair's next states with their
replayed frequencies (the maximum-likelihood model of the replay; the true ones for a pair never
replayed, so this part is a lower bound of the data's error). In it the same exact solutions give

* ``u_rel_l1_data``, ``p_rel_l1_data``, ``gamma_k_error_data``: the errors of the option models
  that are *exact for the data*, against the truth: what sampling error alone leaves;
* ``u_rel_l1_rule``, ``p_rel_l1_rule``: the learned models against those: the learning rule's
  own error (TD not converged, backups that drop mass, a model that is not the replay's);
* ``step_ratio_data``: the option planned optimally in the data's world, run in the true one,
  over the optimal option: the step ratio the data allows.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import breadth_first_order

from hel_torch.configtools import ConfigError
from hel_torch.envs import N_ACTIONS, MapError, World
from hel_torch.planning.option_values import OptionModel, task_values
from hel_torch.skills.options import Option, OptionSet

# The keys of one option's check, in the order the table shows them (the JSON has them all).
METRICS = ("u_rel_l1", "p_rel_l1", "u_max_abs", "p_max_abs", "gamma_k_error", "step_ratio")
# With the run's replay (ReplayDynamics): what the data allows, and the rule's own error.
DATA_METRICS = (
    "u_rel_l1_data", "p_rel_l1_data", "gamma_k_error_data", "step_ratio_data", "u_rel_l1_rule", "p_rel_l1_rule",
)  # fmt: skip


def _local_transitions(option: Option, world: World) -> tuple[np.ndarray, np.ndarray]:
    """Q(s'|s, a) from each acting state of ``option``, in its local cells: ``next_cells, probs``,
    both ``[|states|, 4, 3]`` (unused slots: probability 0)."""
    next_cells, probs = world.true_transitions()
    starts = option.cells[option.states.numpy()]
    local, probs = option.local[next_cells[starts]], probs[starts]
    if (local[probs > 0] < 0).any():
        raise ValueError(f"option {option.name}: a move from its initiation set leaves its local cells")
    return local.clip(min=0), probs


def _step_rows(
    option: Option, policy: np.ndarray, options: dict[str, Option], world: World, gamma: float, cache: dict
) -> tuple[np.ndarray, np.ndarray]:
    """occ(s) and W(s, ·) of one choice of ``policy`` at each acting state: two ``[|states|, |L|]``."""
    acting = option.states.numpy()
    choice = policy[acting]
    if ((choice < 0) | (choice >= N_ACTIONS + len(option.inner))).any():
        cell = option.cells[acting[np.flatnonzero((choice < 0) | (choice >= N_ACTIONS + len(option.inner)))[0]]]
        raise ValueError(f"option {option.name} has no valid choice at cell {cell}")
    occ = np.zeros((len(acting), option.size))
    w = np.zeros((len(acting), option.size))
    rows = np.flatnonzero(choice < N_ACTIONS)
    occ[rows, acting[rows]] = 1.0
    next_cells, probs = _local_transitions(option, world)
    picked = choice[rows]
    np.add.at(w, (rows[:, None], next_cells[rows, picked]), gamma * probs[rows, picked])
    for j, name in enumerate(option.inner):
        calls = np.flatnonzero(choice == N_ACTIONS + j)
        if len(calls) == 0:
            continue
        inner = options[name]
        if (name, gamma) not in cache:
            cache[name, gamma] = _exact(inner, inner.policy, options, world, gamma, cache)
        u_inner, p_inner = cache[name, gamma]
        starts = inner.local[option.cells[acting[calls]]]
        into = option.local[inner.cells]
        if not np.isin(starts, inner.states.numpy()).all() or (into < 0).any():
            raise ValueError(f"option {option.name} calls {name} where {name} does not act")
        occ[calls[:, None], into[None, :]] = u_inner[starts]
        w[calls[:, None], into[None, :]] = p_inner[starts]
    return occ, w


def _reaches(edges: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """The states with a path (of length 0 or more) along ``edges`` (``[n, n]`` bool, i → j) to a
    target: a breadth-first search on the reversed graph from a node linked to every target."""
    n = len(targets)
    sources, ends = np.nonzero(edges)
    rows = np.concatenate([ends, np.full(targets.sum(), n)])
    cols = np.concatenate([sources, np.flatnonzero(targets)])
    graph = sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n + 1, n + 1))
    mask = np.zeros(n + 1, dtype=bool)
    mask[breadth_first_order(graph, n, directed=True, return_predecessors=False)] = True
    return mask[:n]


def _exact(
    option: Option, policy: np.ndarray, options: dict[str, Option], world: World, gamma: float, cache: dict
) -> tuple[np.ndarray, np.ndarray]:
    """U and P of ``option`` under ``policy`` (see module doc); ``cache`` holds the inner options'."""
    acting = option.states.numpy()
    beta = option.beta.numpy().astype(np.float64)
    occ, w = _step_rows(option, policy, options, world, gamma, cache)
    goes_on = w * (1.0 - beta)
    elsewhere = np.ones(option.size, dtype=bool)
    elsewhere[acting] = False
    if (goes_on[:, elsewhere] > 0).any():
        raise ValueError(f"option {option.name} goes on (β < 1) at a cell where it does not act")
    continues, stops = goes_on[:, acting], w * beta
    finite = np.isfinite(occ).all(1) & np.isfinite(w).all(1)
    if gamma >= 1.0:  # undiscounted, the system has a solution only where the option surely ends
        can_end = _reaches(continues > 0, stops.sum(1) > 0)
        finite = ~_reaches(continues > 0, ~can_end | ~finite)
    u = np.zeros((option.size, option.size))
    p = np.zeros((option.size, option.size))
    u[acting[~finite]], p[acting[~finite]] = np.inf, np.nan
    f = np.flatnonzero(finite)
    system = np.eye(len(f)) - continues[np.ix_(f, f)]
    u[acting[f]] = np.linalg.solve(system, occ[f])
    p[acting[f]] = np.linalg.solve(system, stops[f])
    return u, p


def exact_option_model(
    option: Option, options: dict[str, Option], world: World, gamma: float
) -> tuple[np.ndarray, np.ndarray]:
    """The true U^o and P^o of ``option`` under its own learned policy in ``world``: two
    ``[|L|, |L|]`` arrays, rows by local start cell (zero where the option does not act).
    ``options`` (name -> option) holds the inner options its policy calls."""
    return _exact(option, option.policy, options, world, gamma, {})


def expected_steps(
    option: Option, options: dict[str, Option], world: World, policy: np.ndarray | None = None
) -> np.ndarray:
    """Expected primitive steps until ``option`` terminates, from each local cell, under its own
    policy or ``policy``: ``[|L|]``, 0 where it does not act, inf where it may never end."""
    u, _ = _exact(option, option.policy if policy is None else policy, options, world, 1.0, {})
    return u.sum(1)


def optimal_policy(option: Option, world: World, gamma: float, tol: float = 1e-12) -> np.ndarray:
    """The primitive policy over L^o (-1 where the option does not act) that maximises the
    discounted probability of ending at the option's goal under its termination β^o, by value
    iteration in the true world (to a sweep change below ``tol``)."""
    acting = option.states.numpy()
    next_cells, probs = _local_transitions(option, world)
    beta = option.beta.numpy().astype(np.float64)
    at_goal = np.zeros(option.size)
    at_goal[option.local[option.goal]] = 1.0
    values = np.zeros(option.size)
    for _ in range(math.ceil(math.log(tol) / math.log(gamma)) + 1):  # the sweep change shrinks by γ
        arriving = (1.0 - beta) * values + beta * at_goal
        q = gamma * (probs * arriving[next_cells]).sum(-1)  # [|states|, 4]
        change = np.abs(q.max(1) - values[acting]).max()
        values[acting] = q.max(1)
        if change < tol:
            break
    policy = np.full(option.size, -1, dtype=np.int64)
    policy[acting] = q.argmax(1)
    return policy


class ReplayDynamics:
    """A world whose dynamics are a replay's: ``true_transitions`` gives each pair's replayed
    next-state frequencies, and the true Q for a pair the replay never holds (module doc). It
    stands for the world wherever the checks read the dynamics; the rest is the world's."""

    def __init__(self, world: World, cells: np.ndarray, actions: np.ndarray, next_cells: np.ndarray):
        self.world = world
        true_next, true_probs = world.true_transitions()
        counts = np.zeros(true_probs.shape)
        for k in range(true_next.shape[-1]):  # each next cell is one slot of the sparse Q
            hit = (true_next[cells, actions, k] == next_cells) & (true_probs[cells, actions, k] > 0)
            np.add.at(counts, (cells[hit], actions[hit], k), 1.0)
        tries = counts.sum(-1, keepdims=True)
        self.untried = int((tries == 0).sum())
        self._next, self._probs = true_next, np.where(tries > 0, counts / np.maximum(tries, 1.0), true_probs)

    def true_transitions(self) -> tuple[np.ndarray, np.ndarray]:
        return self._next, self._probs

    def __getattr__(self, name: str):
        return getattr(self.world, name)


def replay_dynamics(run_dir: Path, world: World) -> ReplayDynamics:
    """The replay of the ``hel-train`` run in ``run_dir`` (its checkpoint's) as a world."""
    from hel_torch.experiments.train import load_checkpoint

    replay = load_checkpoint(run_dir / "checkpoint.pt")["agent"]["replay"]
    return ReplayDynamics(world, replay["cells"], replay["actions"], replay["next_cells"])


def live_states(option: Option) -> np.ndarray:
    """The local cells where the option acts and goes on (β^o < 1): the rows of its models it
    can ever use. Where it is lost (V_o < min_value with ``options.stop_where_lost``) it hands
    back on arrival, so its rows there describe nothing it does. All acting states if none."""
    acting = option.states.numpy()
    live = acting[option.beta.numpy()[acting] < 1.0]
    return live if len(live) else acting


def _errors(u: np.ndarray, p: np.ndarray, u_ref: np.ndarray, p_ref: np.ndarray) -> tuple[float, float, float]:
    """Relative L1 of U and of P against the reference, and the largest error in E[γᵏ] (row sums of P)."""

    def rel_l1(x: np.ndarray, ref: np.ndarray) -> float:
        return float(np.abs(x - ref).sum() / np.abs(ref).sum())

    return rel_l1(u, u_ref), rel_l1(p, p_ref), float(np.abs(p.sum(1) - p_ref.sum(1)).max())


def option_chain_value(option_set, object_cell: int, destination: int, step: float, bonus: float) -> np.ndarray:
    """V[held, cell] of the Pickup-and-Place task with the options as the only choices (each with its
    true model under its own policy, undiscounted: expected steps and where it ends; an option is a
    choice only where it surely ends; primitives only where no option may start; ``step`` a step,
    +``bonus`` on ending at the object without it and at the destination with it; a pickup counts
    only where an option ends), by value iteration (:func:`hel_torch.planning.option_values.task_values`):
    the best any chain of these options can do (benchmarks/option_chain_value.py)."""
    world = option_set.world
    models = []
    for option in option_set:
        if option.learned:
            u, p = exact_option_model(option, option_set.options, world, 1.0)  # γ = 1: steps, where it ends
            starts = np.flatnonzero(option.available_at(np.arange(world.n_cells)))
            local = option.local[starts]
            duration, ends = u.sum(1)[local], p[local]
            sure = np.isfinite(duration) & (ends.sum(1) > 1 - 1e-9)
            models.append(OptionModel(starts[sure], duration[sure], ends[sure], option.cells))
    return task_values(world, models, object_cell, destination, (step, bonus, bonus), 1.0)


def check_option(
    option: Option, options: dict[str, Option], world: World, gamma: float, data: ReplayDynamics | None = None
) -> dict[str, object]:
    """The errors of one learned option's models and the cost of its policy (see module doc);
    with ``data`` (the run's replay as a world) also what the data allows and the rule's own error."""
    acting = live_states(option)
    starts = np.flatnonzero(option.startable) if option.startable.any() else acting
    u_true, p_true = (m[acting] for m in exact_option_model(option, options, world, gamma))
    u_learned, p_learned = (m[acting] for m in option.model_rows())
    own = expected_steps(option, options, world)[starts]
    best = expected_steps(option, options, world, optimal_policy(option, world, gamma))[starts]
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = own / best
    worst = int(np.argmax(ratio))
    u_rel_l1, p_rel_l1, gamma_k_error = _errors(u_learned, p_learned, u_true, p_true)
    result = {
        "u_rel_l1": u_rel_l1,
        "p_rel_l1": p_rel_l1,
        "u_max_abs": float(np.abs(u_learned - u_true).max()),
        "p_max_abs": float(np.abs(p_learned - p_true).max()),
        "gamma_k_error": gamma_k_error,
        "step_ratio": float(ratio.mean()),
        "worst_step_ratio": float(ratio[worst]),
        "worst_cell": list(world.rc(int(option.cells[starts[worst]]))),
        "initiation": int(option.initiation.sum()),
        "startable": int(option.startable.sum()),
        "own_steps": float(own.mean()),
        "optimal_steps": float(best.mean()),
    }
    if data is not None:
        u_data, p_data = (m[acting] for m in exact_option_model(option, options, data, gamma))
        u_data_err, p_data_err, gamma_k_data_err = _errors(u_data, p_data, u_true, p_true)
        u_rule_err, p_rule_err, _ = _errors(u_learned, p_learned, u_data, p_data)
        planned_in_data = expected_steps(option, options, world, optimal_policy(option, data, gamma))[starts]
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio_data = planned_in_data / best
        result |= {
            "u_rel_l1_data": u_data_err,
            "p_rel_l1_data": p_data_err,
            "gamma_k_error_data": gamma_k_data_err,
            "step_ratio_data": float(ratio_data.mean()),
            "u_rel_l1_rule": u_rule_err,
            "p_rel_l1_rule": p_rule_err,
        }
    return result


def check_options(option_set: OptionSet, data: ReplayDynamics | None = None) -> dict[str, dict[str, object]]:
    """:func:`check_option` for every learned option of ``option_set``, in order of discovery, in
    its own world and with its own γ (and ``data``, the run's replay as a world, if given)."""
    world, gamma = option_set.world, option_set.gamma
    return {o.name: check_option(o, option_set.options, world, gamma, data) for o in option_set if o.learned}


def table(checks: dict[str, dict[str, object]]) -> str:
    """The checks as a fixed-width table, one row per option."""
    head = ("option", "|I^o|", *METRICS)
    lines = ["".join(f"{h:>14}" if i else f"{h:<8}" for i, h in enumerate(head)) + "   worst ratio (row, col)"]
    for name, c in checks.items():
        row, col = c["worst_cell"]
        cells = [f"{name:<8}", f"{c['initiation']:>14}"] + [f"{c[k]:>14.4g}" for k in METRICS]
        lines.append("".join(cells) + f"   {c['worst_step_ratio']:>11.4g} ({row}, {col})")
    if all(DATA_METRICS[0] in c for c in checks.values()):
        lines += ["", "what the run's replay allows (models exact for the data) and the learning rule's own error:"]
        lines.append(f"{'option':<8}" + "".join(f"{h:>20}" for h in DATA_METRICS))
        for name, c in checks.items():
            lines.append(f"{name:<8}" + "".join(f"{c[k]:>20.4g}" for k in DATA_METRICS))
    return "\n".join(lines)


def _finite_or_none(value: object) -> object:
    """JSON has no inf or nan: an option that may never end has ``null`` steps and ratios."""
    return None if isinstance(value, float) and not math.isfinite(value) else value


def main(argv: list[str] | None = None) -> int:
    from hel_torch.experiments.plan import load_option_set  # hel-plan's loader, the one way a run's options are read

    parser = argparse.ArgumentParser(
        prog="hel-check-options",
        description="A hel-train run's learned options against dynamic programming in the true world.",
    )
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a hel-train run directory")
    parser.add_argument("--json", action="store_true", help='print {"options": {NAME: {...}}} instead of a table')
    args = parser.parse_args(argv)
    try:
        option_set, _ = load_option_set(args.run_dir, where=str(args.run_dir))
        data = replay_dynamics(args.run_dir, option_set.world)
        checks = check_options(option_set, data)
    except (ConfigError, MapError, ValueError) as err:
        print(f"hel-check-options: {err}", file=sys.stderr)
        return 2
    if args.json:
        out = {name: {k: _finite_or_none(v) for k, v in c.items()} for name, c in checks.items()}
        print(json.dumps({"options": out}, indent=2, allow_nan=False))
    else:
        world, gamma = option_set.world, option_set.gamma
        print(f"{args.run_dir}: {len(checks)} learned options on {world.map.name}, slip {world.slip}, γ {gamma}")
        print(table(checks))
        pairs = world.n_cells * N_ACTIONS
        print(f"(the replay never holds {data.untried} of the {pairs} pairs: the data's world takes the true Q there)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
