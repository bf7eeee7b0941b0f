"""``hel-check-options``: the learned options against dynamic programming in the true world.

    hel-check-options runs/<a hel-train run>          # a table, one row per learned option
    hel-check-options runs/<a hel-train run> --json   # {"options": {NAME: {"u_rel_l1": ..., ...}}}

An option (:mod:`hel_torch.options`) plans its policy and learns its models U^o, P^o in the
*learned* transition model, by a few TD sweeps every T steps. Planning with options (MCTS,
Surprise-HEL's own choices) trusts both, so this module measures how far they are from the truth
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

**What is reported**, per learned option, over its acting states: ``u_rel_l1`` = Σ|U_learned −
U_true| / Σ|U_true|, ``p_rel_l1`` the same for P, ``u_max_abs`` and ``p_max_abs`` the largest
entry error, ``gamma_k_error`` = max_s |Σ_{s'} P_learned(s, s') − Σ_{s'} P_true(s, s')| (the error
in E[γᵏ]); and over the states where it may start (``option.startable``; all acting states if
none): ``step_ratio`` = the mean of own / optimal expected steps, ``worst_step_ratio`` and the
cell where it is worst, the mean own and optimal steps. A bad run directory: one line, exit 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch
from scipy import sparse
from scipy.sparse.csgraph import breadth_first_order

from hel_torch.configtools import ConfigError
from hel_torch.envs import N_ACTIONS, MapError, World
from hel_torch.options import Option, OptionSet

# The keys of one option's check, in the order the table shows them (the JSON has them all).
METRICS = ("u_rel_l1", "p_rel_l1", "u_max_abs", "p_max_abs", "gamma_k_error", "step_ratio")


def learned_model(option: Option) -> tuple[np.ndarray, np.ndarray]:
    """The option's learned U^o φ(s) and P^o φ(s) for every local cell s: two ``[|L|, |L|]`` arrays
    (float64), rows by local start cell. The one place that reads the learned models, so that a
    change of their features changes nothing else here."""
    cells = torch.arange(option.size)
    with torch.no_grad():
        return option.u(cells).double().numpy(), option.p(cells).double().numpy()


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


def check_option(option: Option, options: dict[str, Option], world: World, gamma: float) -> dict[str, object]:
    """The errors of one learned option's models and the cost of its policy (see module doc)."""
    acting = option.states.numpy()
    u_true, p_true = exact_option_model(option, options, world, gamma)
    u_learned, p_learned = learned_model(option)
    u_err, p_err = u_learned[acting] - u_true[acting], p_learned[acting] - p_true[acting]
    own = expected_steps(option, options, world)
    best = expected_steps(option, options, world, optimal_policy(option, world, gamma))
    starts = np.flatnonzero(option.startable) if option.startable.any() else acting
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = own[starts] / best[starts]
    worst = int(np.argmax(ratio))
    return {
        "u_rel_l1": float(np.abs(u_err).sum() / np.abs(u_true[acting]).sum()),
        "p_rel_l1": float(np.abs(p_err).sum() / np.abs(p_true[acting]).sum()),
        "u_max_abs": float(np.abs(u_err).max()),
        "p_max_abs": float(np.abs(p_err).max()),
        "gamma_k_error": float(np.abs(p_learned[acting].sum(1) - p_true[acting].sum(1)).max()),
        "step_ratio": float(ratio.mean()),
        "worst_step_ratio": float(ratio[worst]),
        "worst_cell": list(world.rc(int(option.cells[starts[worst]]))),
        "initiation": int(option.initiation.sum()),
        "startable": int(option.startable.sum()),
        "own_steps": float(own[starts].mean()),
        "optimal_steps": float(best[starts].mean()),
    }


def check_options(option_set: OptionSet) -> dict[str, dict[str, object]]:
    """:func:`check_option` for every learned option of ``option_set``, in order of discovery, in
    its own world and with its own γ."""
    return {
        o.name: check_option(o, option_set.options, option_set.world, option_set.gamma) for o in option_set if o.learned
    }


def table(checks: dict[str, dict[str, object]]) -> str:
    """The checks as a fixed-width table, one row per option."""
    head = ("option", "|I^o|", *METRICS)
    lines = ["".join(f"{h:>14}" if i else f"{h:<8}" for i, h in enumerate(head)) + "   worst ratio (row, col)"]
    for name, c in checks.items():
        row, col = c["worst_cell"]
        cells = [f"{name:<8}", f"{c['initiation']:>14}"] + [f"{c[k]:>14.4g}" for k in METRICS]
        lines.append("".join(cells) + f"   {c['worst_step_ratio']:>11.4g} ({row}, {col})")
    return "\n".join(lines)


def _finite_or_none(value: object) -> object:
    """JSON has no inf or nan: an option that may never end has ``null`` steps and ratios."""
    return None if isinstance(value, float) and not math.isfinite(value) else value


def main(argv: list[str] | None = None) -> int:
    from hel_torch.plan import load_option_set  # hel-plan's loader, the one way a run's options are read

    parser = argparse.ArgumentParser(
        prog="hel-check-options",
        description="A hel-train run's learned options against dynamic programming in the true world.",
    )
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a hel-train run directory")
    parser.add_argument("--json", action="store_true", help='print {"options": {NAME: {...}}} instead of a table')
    args = parser.parse_args(argv)
    try:
        option_set, _ = load_option_set(args.run_dir, where=str(args.run_dir))
        checks = check_options(option_set)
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
