"""Options: discovered skills with universal option models and intra-option policies.

An option o (paper §3.2; Alg. 1 lines 5–8; SPEC item 6) is created on the first visit of a
subgoal (a map label: g1..g10 and D1..D10 on Household, the hallways on FourRooms). Its goal is
that cell; pseudo-reward and termination are the indicator of the goal, and it also terminates
outside its initiation set I^o:

* a doorway option from either room it joins ("o_D1: from room 4 to room 1");
* a goal option from its own room, the rooms one doorway away and those doorways, so that its
  policy can call doorway options (hierarchy, §4.4 step 5);
* on a map without rooms (one room), the cells within ``radius`` steps (Manhattan) of the goal.

**Local tables.** Everything an option learns lives on its local cells L^o = I^o plus the
cells one move outside it (where it terminates). Its models U^o, P^o are
``nn.Linear(|L|, |L|, bias=False)`` on local one-hot features, whatever features the explorer
uses: memory is bounded by the initiation set, not by the world (SPEC: "an option's model only
needs its initiation set"), and the termination values of the intra-option policy can be held
fixed exactly.

**Learning** (§4.4 step 4). Every T steps, in order of increasing initiation set (so inner
options are current when outer ones use them):

1. *Intra-option policy* (Alg. 2 lines 20–29): gradient value iteration on the pseudo-reward
   over primitives and the options usable inside (those whose initiation set is strictly inside
   I^o). The option ends at its goal with value 1 and outside I^o with value 0; the value of a
   choice is Σ_{s'} w(s') V(s') over its successors s' (γ·P(s'|s, a) for a primitive a,
   [P^c φ(s)]_{s'} for an inner option c, executed call-and-return). P is the dynamics its model
   is learned in (below): with ``replayed``, each pair's replayed next-state frequencies, the
   learned transition model's only where the replay has none. A primitive never taken at a state
   (``untried_hope`` h > 0, the default) is worth at least h·γ·max V_o(s') over the cells s' that
   state was seen to lead to by any move: the replay of a skill whose only known way hangs on lucky slips (a
   random explorer's, say) holds no direct move to its goal, and a plan in the replay's frequencies
   alone waits for the slips (household 10x10, random seed 7: 2,000 steps cut by the cap).
2. *Option model* (Eqs. 19–20): semi-gradient TD toward detached targets under the option's
   policy, with one of two sources of steps (``model_learning``):

   * ``simulated`` ("with simulation"): expected backups over the learned transition model's
     ``successors`` most likely next states (the rest of its mass is dropped);
   * ``replayed``: intra-option, off-policy learning from the agent's replay (Sutton, Precup &
     Singh 1999): every replayed (s, a, s') with a = π_o(s) is a step of the option, whoever was
     acting; the model fills in where the replay has no such transition. The models are then
     exact for the data (``hel-check-options``: rule error ≤ 2e-3 of U on household 10x10), and
     what is left against the truth is the data's own sampling error.

   Either way a step that calls an inner option c is composed from c's model (occupancy U^c φ(s),
   successors P^c φ(s)). Runs replay by default: with the same update time, where the options may
   start, P^o is 3 times and E[γᵏ] 4–5 times closer to the true ones, U^o 1.3 times (household
   10x10, 20k steps, 5 seeds, ``hel-check-options``'s errors; benchmarks/compare_option_learning.py).
   One reason, measured: the model's backups drop
   the mass outside its top successors (its uniform remainder over unseen next states), about 2%
   a step on household 10x10 at 20k steps, so U^o falls short on long options.

Both are warm-started from the last update and converged: the value iteration swept until max
|backup − V_o| ≤ ``value_tolerance``, the TD's residual max |target − current| (relative to the
largest target entry) brought to ≤ ``model_tolerance`` for U^o and P^o: by default
(``model_solver="td"``) the paper's TD steps are swept until it holds; with ``"lstd"`` the tables,
where their residual is above it, are set to the TD's fixed point at once (least-squares TD, a
sparse solve: :func:`~hel_torch.skills.option_model.uom_fixed_point`). Sweeps have caps (``iterations``,
``model_iterations``); ``Option.value_residual`` and ``td_residual`` say where they stopped. A
fixed few sweeps an update would leave the models far from the policy they describe (issue 13:
after one update of 5 sweeps in the true model, P^o was off by 80–90% on household 10x10), and
the policy changes between updates, so they would never catch up.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from hel_torch.config import OptionsConfig
from hel_torch.envs.world import N_ACTIONS, World
from hel_torch.learning.features import FeatureLinear, make_features
from hel_torch.learning.transition_model import TransitionModel
from hel_torch.skills.option_model import uom_fixed_point, uom_targets


def initiation_set(world: World, name: str, radius: int) -> np.ndarray:
    """I^o as a boolean mask over cells, for the option whose goal is subgoal ``name``."""
    goal = world.subgoals[name]
    if world.n_rooms <= 1:
        distance = np.abs(world.cell_rc - world.cell_rc[goal]).sum(1)
        mask = distance <= radius
    else:
        # Rooms R and every doorway of them: the doorway's two rooms, or the goal's room and those one doorway away.
        # A skill chain through a house goes doorway to doorway; without the doorways (cells of no room) a door
        # option could not start at the last one's goal, and the best chain of the exact options on the paper's
        # 10x10 task was worth -84.5 against V* = -55.7 (with them: -55.7, benchmarks/option_chain_value.py).
        # The same rule for both kinds keeps a door option's set inside its rooms' goal options' (§4.4 step 5).
        if name in world.doors:
            rooms = set(world.doors[name])
        else:
            home = world.room(goal)
            rooms = {home} | {r for linked in world.doors.values() if home in linked for r in linked}
        mask = np.isin(world.cell_room, sorted(rooms))
        mask[[world.subgoals[d] for d, linked in world.doors.items() if rooms & set(linked)]] = True
    return mask


@dataclass
class OptionStats:
    executions: int = 0
    steps: int = 0
    successes: int = 0
    capped_steps: int = 0  # steps of the executions stopped by a cap (options.max_steps, options.overrun), not by β^o


@dataclass
class Successors:
    """What one choice does from each state the option acts in (``S`` of them): the ``K`` most
    likely successor cells (local) with their weights, where the choice is available, and for an
    inner option its discounted occupancy U^c φ(s) in local cells at the states asked (φ(s) for a
    primitive), read only where the policy calls it."""

    cells: torch.Tensor  # [S, K]
    weights: torch.Tensor  # [S, K]
    available: torch.Tensor  # [S] bool
    occupancy: Callable[[torch.Tensor], torch.Tensor] | None = None  # rows [R] of S -> [R, |L|]


@dataclass
class OptionRows:
    """The options available at one cell as a decision there reads them (:meth:`OptionSet.rows_at`), their
    entries concatenated in order: U^o φ(s) and P^o φ(s) at the cell (copies), the global cells of L^o
    they are over and :attr:`Option.route_pairs`; ``sizes``: |L^o| of each."""

    options: list[Option]
    u: np.ndarray
    p: np.ndarray
    cells: np.ndarray
    route_pairs: np.ndarray
    sizes: np.ndarray


@dataclass
class Hope:
    """What an option's plan hopes of the primitives never taken at its acting states
    (``options.untried_hope``): which pairs those are, and the cells each state was seen to lead to
    one step on (by any move, slips included), where an untried move may lead too."""

    untried: torch.Tensor  # [S, 4] bool: n(s, a) = 0
    seen: torch.Tensor  # [S, K] local cells seen one step from s, -1 padding
    weight: torch.Tensor | None = None  # [S, 4] κ_h/(n + κ_h) with options.hope_visits κ_h > 0; None: untried only


def _acting_transitions(option: Option, counts: Counts) -> Counts:
    """The replay's distinct transitions (s, a, s') from the option's acting states into L^o, as (row of
    s among ``option.states``, a, local s', count)."""
    s, a, s2, n = counts
    local, local_next = option.local[s], option.local[s2]
    row_of = np.full(option.size, -1)
    row_of[option.states.numpy()] = np.arange(len(option.states))
    row = row_of[local.clip(min=0)]
    keep = (local >= 0) & (row >= 0) & (local_next >= 0)
    return row[keep], a[keep], local_next[keep], n[keep]


def _hope(option: Option, tries: np.ndarray, counts: Counts, hope_visits: float = 0.0) -> Hope:
    """The option's :class:`Hope` from the agent's ``tries`` and the replay's distinct transitions
    (cells outside L^o are not counted: the option ends there with value 0); with ``hope_visits``
    κ_h > 0 each pair also hopes with the weight κ_h/(n + κ_h) of its n tries."""
    row, _, local_next, _ = _acting_transitions(option, counts)
    r, nxt = np.divmod(np.unique(row * option.size + local_next), option.size)  # distinct, by row
    width = max(int(np.bincount(r, minlength=1).max()), 1)
    seen = np.full((len(option.states), width), -1, dtype=np.int64)
    seen[r, np.arange(len(r)) - np.searchsorted(r, r)] = nxt
    n = tries[option.cells[option.states.numpy()]]
    weight = torch.from_numpy(hope_visits / (n + hope_visits)).float() if hope_visits > 0 else None
    return Hope(torch.from_numpy(n == 0), torch.from_numpy(seen), weight)


def _stack_hopes(hopes: list[Hope | None]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None] | None:
    """The hopes of a group's options stacked: ``[M, S, 4]`` untried, ``[M, S, K]`` seen cells, ``[M, S, 4]``
    weights (None: untried only); None when off."""
    if not hopes or hopes[0] is None:
        return None
    k = max(h.seen.shape[1] for h in hopes)
    seen = torch.stack([nn.functional.pad(h.seen, (0, k - h.seen.shape[1]), value=-1) for h in hopes])
    weight = None if hopes[0].weight is None else torch.stack([h.weight for h in hopes])
    return torch.stack([h.untried for h in hopes]), seen, weight


def _stack(choices: list[Successors]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The successors of all choices as ``[S, C, K]`` cells and weights (zero-weight padding
    where a choice keeps fewer than K) and ``[S, C]`` availability."""
    k = max(succ.cells.shape[1] for succ in choices)

    def pad(t: torch.Tensor) -> torch.Tensor:
        return nn.functional.pad(t, (0, k - t.shape[1]))

    cells = torch.stack([pad(succ.cells) for succ in choices], 1)
    weights = torch.stack([pad(succ.weights) for succ in choices], 1)
    return cells, weights, torch.stack([succ.available for succ in choices], 1)


# The non-zero successors of every (state, choice) slot of M options, flat: (slot m·S·C + s·C + c,
# successor m·|L| + s', weight), slot by slot in order.
Entries = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


def _choice_entries(choices: list[list[Successors]], size: int) -> tuple[Entries, torch.Tensor]:
    """The successors of every choice of each option of a group (``choices[m]``: option m's, over
    ``size`` local cells) as :data:`Entries`, and ``[M, S, C]`` availability (False where an option
    has fewer than C choices)."""
    c = max(len(mine) for mine in choices)
    available = torch.zeros(len(choices), len(choices[0][0].available), c, dtype=torch.bool)
    slots, successors, weights = [], [], []
    for m, mine in enumerate(choices):
        cells, weight, available[m, :, : len(mine)] = _stack(mine)  # [S, C_m, K_m]
        s, j, k = torch.nonzero(weight, as_tuple=True)
        slots.append((m * available.shape[1] + s) * c + j)
        successors.append(m * size + cells[s, j, k])
        weights.append(weight[s, j, k])
    return (torch.cat(slots), torch.cat(successors), torch.cat(weights)), available


def _choice_values(values: torch.Tensor, entries: Entries, available: torch.Tensor) -> torch.Tensor:
    """Q_o(s, c) = Σ_{s'} w_c(s, s') V_o(s') for every acting state and choice of M options:
    ``[M, S, C]`` (``values``: ``[M, |L|]``), −inf where not available. Summed entry by entry in
    order (a serial ``index_add`` on CPU), so each option's values have the same bits whichever
    options are beside it: a population's runs equal runs on their own."""
    slot, successor, weight = entries
    q = torch.zeros(available.numel()).index_add_(0, slot, weight * values.flatten()[successor])
    return q.view(available.shape).masked_fill(~available, -torch.inf)


class _Group:
    """The options of one subgoal in the option sets that update together (one per member of a
    population: the same local cells L^o and features, each with its own tables and data), whose
    policies are planned as one computation (:meth:`OptionSet._plan`). With one-hot features their
    values θ_o are stacked along a leading member dimension for the sweeps and written back after
    them (:meth:`write_back`); compact ones are read and stepped option by option (a matmul each).
    Their models then learn option by option (:meth:`OptionSet._learn_model`): a TD sweep is work on
    dense rows of U^o, not overhead, and side by side every option would take the slowest one's sweeps."""

    def __init__(self, options: list[Option]):
        self.options = options
        first = options[0]
        self.states, self.size, self.features, self.one_hot = first.states, first.size, first.features, first.one_hot
        if self.one_hot:
            self.values = torch.stack([option.values.rows[:, 0] for option in options])  # [M, |L|]

    def __len__(self) -> int:
        return len(self.options)

    def value_table(self) -> torch.Tensor:
        """:meth:`Option.value_table` of each option: ``[M, |L|]``."""
        return self.values if self.one_hot else torch.stack([option.value_table() for option in self.options])

    def step(self, error: torch.Tensor, lr: float, going: torch.Tensor) -> None:
        """The SGD step (:meth:`FeatureLinear.sgd_step`) of θ_o at the acting states of the options still
        ``going``, with errors ``error`` (``[M, S]``)."""
        if self.one_hot:  # φ(s) = e_s at distinct states: each state's value moves by its error, in place
            self.values[:, self.states] -= lr * (error * going[:, None])  # the others' do not move
            return
        for m in torch.nonzero(going)[:, 0].tolist():
            self.options[m].values.sgd_step(self.states, error[m][:, None], lr)

    def write_back(self) -> None:
        """Each option's own θ_o from the stack (one-hot; compact ones were stepped in place)."""
        if self.one_hot:
            for option, values in zip(self.options, self.values):
                option.values.rows[:, 0] = values


def visit_trust(tries: np.ndarray, kappa: float) -> torch.Tensor:
    """n / (n + κ) for pairs tried n times (``tries``, any shape): how far a plan trusts what the
    model learned of a pair (options.trust_visits, planning.trust_visits); 1 everywhere if κ = 0."""
    n = torch.from_numpy(tries).float()
    return n / (n + kappa) if kappa > 0 else torch.ones_like(n)


# Distinct replayed transitions and how often each occurs: cells, actions, next cells, counts.
Counts = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _count_transitions(cells: np.ndarray, actions: np.ndarray, next_cells: np.ndarray) -> Counts:
    """The distinct (s, a, s') of a replay with their counts: what every option reads once per update."""
    n = int(max(cells.max(initial=0), next_cells.max(initial=0))) + 1
    keys, counts = np.unique((cells * N_ACTIONS + actions) * n + next_cells, return_counts=True)
    pair, s2 = np.divmod(keys, n)
    s, a = np.divmod(pair, N_ACTIONS)
    return s, a, s2, counts.astype(np.float64)


def route_rewards(route_pairs: torch.Tensor, cells: torch.Tensor, pairs: torch.Tensor) -> torch.Tensor:
    """r_o at local cells of options (one option's L^o, or several concatenated) under
    ``options.route_reward=policy``: r(s, a) of the primitive a each one's route takes there
    (``route_pairs``: the pair s · 4 + a in ``pairs`` flattened, ``[..., 4]`` rewards of every pair of one
    run, or of a population indexed by b · n_cells + s), r(s, ·) averaged over actions where it does not
    act (−1; ``cells``: each entry's cell in the same indexing; U^o φ(s) counts those only as a start)."""
    taken = pairs.reshape(-1)[route_pairs.clamp(min=0)]
    return torch.where(route_pairs >= 0, taken, pairs.reshape(-1, N_ACTIONS)[cells].mean(1))


class Option:
    def __init__(self, world: World, name: str, radius: int, features: str = "onehot", gamma: float = 0.99):
        self.name = name
        self.goal = world.subgoals[name]
        self.initiation = initiation_set(world, name, radius)
        inside = np.flatnonzero(self.initiation)
        outside = np.setdiff1d(np.unique(world.move[inside]), inside)
        self.cells = np.union1d(np.union1d(inside, outside), [self.goal])  # L^o, global ids
        self.size = len(self.cells)
        self.local = np.full(world.n_cells, -1, dtype=np.int64)
        self.local[self.cells] = np.arange(self.size)
        terminal = ~self.initiation[self.cells]
        terminal[self.local[self.goal]] = True
        self.states = torch.from_numpy(np.flatnonzero(~terminal))  # local cells where o acts: I^o minus the goal
        # Where the option may start and go on: the states of I^o from which its value says the goal
        # can be reached (V_o >= min_value, see OptionSet._plan); none until it has learned.
        self._starts_at = np.zeros(world.n_cells, dtype=bool)  # over the world's cells (global ids): one read a cell
        # β^o over L^o: 1 at the goal, outside I^o, and (options.stop_where_lost) wherever the option
        # knows no way to its goal, where it hands the decision back; the one source of termination
        # for execution, for the option's model and for the DP check.
        self.beta = torch.from_numpy(terminal.astype(np.float32))
        self.outside = torch.from_numpy(terminal)  # the fixed part of β: the goal and outside I^o
        # φ over L^o (model.features): one-hot, so U^o, P^o and θ_o are tables over L^o, or compact
        # (row ⊕ col ⊕ room of each local cell), so they generalise; memory stays bounded by L^o.
        self.features = make_features(features, world, self.cells)
        self.gamma = gamma  # the discount its models are learned with (OptionSet's)
        self.u = FeatureLinear(self.features, self.size)  # U^o, Eq. 19
        self.p = FeatureLinear(self.features, self.size)  # P^o, Eq. 20
        self.values = FeatureLinear(self.features, 1)  # θ_o: V = 1 at the goal, 0 outside I^o
        # The values where the option ends are fixed (1 at its goal, 0 outside I^o), not approximated.
        self.end_values = torch.zeros(self.size)
        self.end_values[self.local[self.goal]] = 1.0
        # Compact features: what the maps read is clipped (V_o = E[γ^K] and P^o to [0, 1], what they can
        # be; U^o to ±1/(1 − γ), not at 0: its projected fixed point has negative entries). Off-policy
        # expected TD with function approximation may diverge (Baird 1995); on household_2x2 after 1,000
        # steps U^o reached 1,900 and V_o 24 unclipped.
        if self.one_hot:  # a table: the goal's row is the fixed value itself and is never updated
            with torch.no_grad():
                self.values.rows[self.local[self.goal], 0] = 1.0
        self.policy = np.full(self.size, -1, dtype=np.int64)  # choice per local cell, -1 = none yet
        self.route = np.full(self.size, -1, dtype=np.int64)  # none yet (:attr:`route`)
        self.inner: list[str] = []  # choices N_ACTIONS + j call option self.inner[j]
        self.learned = False
        self.stats = OptionStats()
        # How far the last update got (OptionSet._plan, _td): the largest |backup − V_o| and the
        # relative TD residual of U^o, P^o when it stopped, and the sweeps it took (nan, 0 before).
        self.value_residual = self.td_residual = float("nan")
        self.value_sweeps = self.td_sweeps = 0
        self._end_cells: tuple[torch.Tensor, int, torch.Tensor] | None = None  # :meth:`end_cells` of P^o's version

    @property
    def startable(self) -> np.ndarray:
        """Where the option may start, over L^o (a copy; :meth:`set_startable` sets it)."""
        return self._starts_at[self.cells]

    def available(self, cell: int) -> bool:
        """May the option start at ``cell``? (inside I^o, not at its goal, and its learned
        policy knows a way to the goal from there)."""
        return bool(self._starts_at[cell])

    def available_at(self, cells: np.ndarray) -> np.ndarray:
        """:meth:`available` for many cells: a boolean mask."""
        return self._starts_at[cells]

    def terminates(self, cell: int) -> bool:
        """β^o(cell) = 1: at the goal, outside I^o, or where the option knows no way to its goal."""
        local = self.local[cell]
        return bool(local < 0 or self.beta[local] > 0)

    def set_startable(self, startable: np.ndarray, stop_where_lost: bool) -> None:
        """Where the option may start; with ``stop_where_lost`` it also ends wherever it may not."""
        self._starts_at[self.cells] = startable
        beta = self.outside.clone()
        if stop_where_lost:
            beta[self.states] |= torch.from_numpy(~startable[self.states.numpy()])
        self.beta = beta.float()

    def choice(self, cell: int) -> int:
        """π_o(cell): 0..3 a primitive, N_ACTIONS + j the inner option ``inner[j]``."""
        return int(self.policy[self.local[cell]])

    def policy_by_cell(self) -> dict[int, int]:
        """π_o at every cell where the option acts (global cell -> choice)."""
        return {int(self.cells[s]): int(self.policy[s]) for s in self.states.tolist() if self.policy[s] >= 0}

    @property
    def one_hot(self) -> bool:
        return self.features.one_hot

    def value_table(self) -> torch.Tensor:
        """V_o at every local cell, ``[|L|]``: θ_oᵀφ(s) where the option acts, its fixed values where
        it ends (1 at the goal, 0 outside I^o). One-hot: the table itself (no copy)."""
        if self.one_hot:
            return self.values.rows[:, 0]
        approx = (self.features.table @ self.values.rows[:, 0]).clamp(0.0, 1.0)
        return torch.where(self.outside, self.end_values, approx)

    def u_table(self, rows=slice(None)) -> torch.Tensor:
        """U^o φ(s) for the local cells ``rows`` (all: ``[|L|, |L|]``); one-hot: the table itself
        (no copy for all rows), compact: clipped to ±1/(1 − γ)."""
        if self.one_hot:
            return self.u.rows[rows]
        bound = 1.0 / (1.0 - self.gamma)
        return (self.features.table[rows] @ self.u.rows).clamp(-bound, bound)

    def p_table(self, rows=slice(None)) -> torch.Tensor:
        """P^o φ(s) for the local cells ``rows`` (all: ``[|L|, |L|]``); compact: clipped to [0, 1]."""
        if self.one_hot:
            return self.p.rows[rows]
        return (self.features.table[rows] @ self.p.rows).clamp(0.0, 1.0)

    def end_cells(self) -> torch.Tensor:
        """The local cells where the option can end: the columns of P^o with mass at some start cell (P^o φ(s) is 0
        in the others, most of L^o). Read by every plan (:meth:`Population._option_map`) and by the option's own TD;
        found again only when P^o's table has changed since (torch counts every in-place write to a tensor)."""
        rows = self.p.rows
        if self._end_cells is None or self._end_cells[0] is not rows or self._end_cells[1] != rows._version:
            ends = torch.from_numpy(np.flatnonzero((self.p_table().numpy() != 0).any(0)))
            self._end_cells = rows, rows._version, ends
        return self._end_cells[2]

    def route_rewards(self, pairs: torch.Tensor) -> torch.Tensor:
        """r_o over L^o under ``options.route_reward=policy`` (:func:`route_rewards`) from one run's rewards
        of every pair ``pairs`` (``[n_cells, 4]``): ``[|L|]``."""
        return route_rewards(torch.from_numpy(self.route_pairs), torch.from_numpy(self.cells), pairs)

    @property
    def route(self) -> np.ndarray:
        """The primitive an execution deciding at each local cell takes there: the policy's choice, resolved
        through the inner options it calls (:func:`resolve_routes`); -1 where the option does not act. Set as a
        whole (never in place): setting it sets :attr:`route_pairs`."""
        return self._route

    @route.setter
    def route(self, route: np.ndarray) -> None:
        self._route = route
        # The pair (global cell · 4 + a) it takes at each local cell, −1 where the option does not act: read at
        # every decision at a cell new since the last update (:meth:`OptionSet.rows_at`), so kept, not recomputed.
        self.route_pairs = np.where(route >= 0, self.cells * N_ACTIONS + route, -1)

    def model_row(self, local: int) -> tuple[np.ndarray, np.ndarray]:
        """U^o φ(s) and P^o φ(s) at one local cell, as the option uses them: two float32 ``[|L|]``
        arrays (one-hot: the tables' rows, no copy; what a decision reads, every step)."""
        if self.one_hot:
            return self.u.rows.numpy()[local], self.p.rows.numpy()[local]
        return self.u_table(local).numpy(), self.p_table(local).numpy()

    def model_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """The learned U^o φ(s) and P^o φ(s) for every local cell s, as the option uses them: two
        ``[|L|, |L|]`` float64 arrays, rows by local start cell."""
        return self.u_table().double().numpy(), self.p_table().double().numpy()

    def state_dict(self) -> dict:
        return {
            "u": self.u.state_dict(),
            "p": self.p.state_dict(),
            "values": self.values.state_dict(),
            "policy": self.policy.copy(),
            "startable": self.startable,
            "beta": self.beta.clone(),
            "inner": list(self.inner),
            "learned": self.learned,
            "stats": vars(self.stats).copy(),
            "residuals": (self.value_residual, self.td_residual, self.value_sweeps, self.td_sweeps),
        }

    def load_state_dict(self, state: dict) -> None:
        self.u.load_state_dict(state["u"])
        self.p.load_state_dict(state["p"])
        self.values.load_state_dict(state["values"])
        self.policy[:] = state["policy"]
        self._starts_at[self.cells] = state["startable"]
        # Checkpoints from before options.stop_where_lost end only at the goal and outside I^o.
        self.beta = state["beta"].clone() if "beta" in state else self.outside.float()
        self.inner = list(state["inner"])
        self.learned = bool(state["learned"])
        self.stats = OptionStats(**state["stats"])
        if "residuals" in state:  # checkpoints from before options.model_tolerance have none
            self.value_residual, self.td_residual, self.value_sweeps, self.td_sweeps = state["residuals"]


@dataclass
class Frame:
    """One running option on an execution stack and the primitive steps it has taken; the
    outermost frame also holds the execution's own cap (:func:`execution_limit`; the caller's
    ``max_steps`` caps it too). Each frame (the outermost only, without ``options.replan_inner``)
    holds the step at which the options of the stack are next re-planned (``replan_at``,
    ``options.replan_overrun``) and the steps between later re-plans (``replan_every``,
    ``options.replan_again``; inf: twice the steps each time), counted in its own steps."""

    option: Option
    steps: int = 0
    limit: float = math.inf
    replan_at: float = math.inf
    replan_every: float = math.inf


def expected_steps(option: Option, cell: int, gamma: float) -> float:
    """The steps an execution of ``option`` started at ``cell`` expects to take, log V_o(cell) / log γ
    (V_o = E[γ^K] of reaching the goal, so this is the K with γ^K = V_o, at most the mean K by Jensen);
    inf where V_o = 0 (no way known)."""
    value = float(option.value_table()[option.local[cell]])
    return math.log(min(value, 1.0)) / math.log(gamma) if value > 0.0 else math.inf


def execution_limit(expected: float, overrun: float, fewest: int) -> float:
    """``overrun`` times an execution's :func:`expected_steps`, and at least ``fewest`` (``fewest`` where
    none is known); ``overrun`` = 0: inf. The cap of ``options.overrun`` (an option that loops where its
    policy was planned on too few samples hands the decision back after a few times its expected
    length instead of running to the safety cap) and the steps of ``options.replan_overrun`` and
    ``options.replan_again``."""
    if overrun <= 0:
        return math.inf
    if expected == math.inf:
        return float(fewest)
    return float(max(fewest, math.ceil(overrun * expected)))


def next_primitive(
    stack: list[Frame],
    cell: int,
    options: dict[str, Option],
    frame: Callable[[Option, int], Frame] = lambda option, cell: Frame(option),
) -> int:
    """The primitive the running options take at ``cell``: the innermost option's choice, after
    pushing any inner option it calls (call-and-return) as ``frame(option, cell)`` says (by default
    with no re-plan of its own). ``stack`` must not be empty."""
    while True:
        top = stack[-1].option
        choice = top.choice(cell)
        if choice < N_ACTIONS:
            return choice
        stack.append(frame(options[top.inner[choice - N_ACTIONS]], cell))


def pop_terminated(stack: list[Frame], cell: int, max_steps: int) -> list[Frame]:
    """After a primitive step to ``cell``: count it for every running option, then end options
    innermost first while they terminate (β^o(cell) = 1); an option whose inner option ended only
    then checks its own termination. The execution (the outermost frame, which has taken every
    step of the ones inside it) past its cap, its own ``limit`` or the safety cap ``max_steps``,
    ends with every option in it. Returns the ended frames, innermost first."""
    for frame in stack:
        frame.steps += 1
    if stack and stack[0].steps >= min(stack[0].limit, max_steps):
        ended = stack[::-1]
        stack.clear()
        return ended
    return end_terminated(stack, cell)


def end_terminated(stack: list[Frame], cell: int) -> list[Frame]:
    """End the running options at ``cell`` innermost first while they terminate there (β^o(cell) = 1);
    returns the ended frames, innermost first."""
    ended = []
    while stack and stack[-1].option.terminates(cell):
        ended.append(stack.pop())
    return ended


def simulate_option(
    option: Option,
    cell: int,
    options: dict[str, Option],
    world: World,
    rng: np.random.Generator,
    max_steps: int,
    visited: list[int] | None = None,
) -> tuple[int, int]:
    """Run ``option`` from ``cell`` in the true dynamics to its termination, nested options
    included; returns (final cell, primitive steps). ``visited``, if given, receives the cell
    before each primitive step (what a Monte Carlo estimate of the option's occupancy counts)."""
    stack = [Frame(option)]
    while stack:
        if visited is not None:
            visited.append(cell)
        cell = world.step_cell(cell, next_primitive(stack, cell, options), rng)
        steps = stack[0].steps + 1
        pop_terminated(stack, cell, max_steps)
    return cell, steps


class OptionSet:
    """The discovered options, in order of discovery, and how they learn (see module doc)."""

    def __init__(
        self,
        world: World,
        radius: int,
        gamma: float,
        successors: int,
        iterations: int,
        model_iterations: int,
        lr: float,
        min_value: float,
        stop_where_lost: bool = True,
        trust_visits: float = 0.0,
        value_tolerance: float = OptionsConfig.value_tolerance,
        model_tolerance: float = OptionsConfig.model_tolerance,
        model_learning: str = "simulated",  # runs take options.model_learning (replayed); by hand, no replay needed
        call_within: float = OptionsConfig.call_within,
        features: str = "onehot",
        untried_hope: float = OptionsConfig.untried_hope,
        hope_visits: float = OptionsConfig.hope_visits,
        model_solver: str = OptionsConfig.model_solver,
    ):
        if model_learning not in ("replayed", "simulated"):
            raise ValueError(f"model_learning must be replayed or simulated, got {model_learning!r}")
        if model_solver not in ("td", "lstd"):
            raise ValueError(f"model_solver must be td or lstd, got {model_solver!r}")
        self.world = world
        self.radius = radius
        self.gamma = gamma
        self.k = successors
        self.iterations = iterations
        self.model_iterations = model_iterations
        self.lr = lr
        self.min_value = min_value
        self.stop_where_lost = stop_where_lost
        self.trust_visits = trust_visits
        self.value_tolerance = value_tolerance
        self.model_tolerance = model_tolerance
        self.model_learning = model_learning
        self.model_solver = model_solver
        self.features = features  # φ of the options' local cells (model.features)
        self.call_within = call_within
        self.untried_hope = untried_hope
        self.hope_visits = hope_visits
        self.options: dict[str, Option] = {}
        self._available: dict[int, list[Option]] = {}  # cell -> options that may start there, until they change
        self._rows: dict[int, OptionRows] = {}  # cell -> what a decision there reads of them, until they change

    @classmethod
    def from_config(cls, world: World, config: OptionsConfig, gamma: float, features: str = "onehot") -> OptionSet:
        """``features``: the explorer's model.features, which the options take with options.features=explorer."""
        c = config
        features = features if c.features == "explorer" else "onehot"
        return cls(
            world, c.radius, gamma, c.successors, c.iterations, c.model_iterations, c.lr, c.min_value,
            c.stop_where_lost, c.trust_visits, c.value_tolerance, c.model_tolerance, c.model_learning, c.call_within,
            features, c.untried_hope, c.hope_visits, c.model_solver,
        )  # fmt: skip

    def __len__(self) -> int:
        return len(self.options)

    def __iter__(self):
        return iter(self.options.values())

    def available(self, cell: int) -> list[Option]:
        """The options that may start at ``cell`` (:meth:`Option.available`), in order of discovery;
        looked up once per cell between updates (where they may start changes only in :meth:`update`)."""
        found = self._available.get(cell)
        if found is None:
            found = self._available[cell] = [o for o in self.options.values() if o.available(cell)]
        return found

    def rows_at(self, cell: int) -> OptionRows:
        """What a decision at ``cell`` reads of the options :meth:`available` there (:class:`OptionRows`):
        built once per cell between updates, where their tables change."""
        found = self._rows.get(cell)
        if found is None:
            options = self.available(cell)
            rows = [option.model_row(int(option.local[cell])) for option in options]
            found = self._rows[cell] = OptionRows(
                options,
                np.concatenate([u for u, _ in rows] or [np.zeros(0, np.float32)]),
                np.concatenate([p for _, p in rows] or [np.zeros(0, np.float32)]),
                np.concatenate([option.cells for option in options] or [np.zeros(0, np.int64)]),
                np.concatenate([option.route_pairs for option in options] or [np.zeros(0, np.int64)]),
                np.array([option.size for option in options], dtype=np.int64),
            )
        return found

    def _changed(self, names: set[str] | None = None) -> None:
        """Forget what was looked up per cell: the options or their policies and tables change (all of
        them, or those named: what was looked up at the cells of their L^o only)."""
        if names is None:
            self._available.clear()
            self._rows.clear()
            return
        for name in names:
            for cell in self.options[name].cells.tolist():
                self._available.pop(cell, None)
                self._rows.pop(cell, None)

    def discover(self, cell: int) -> Option | None:
        """Create the option of the subgoal at ``cell`` on its first visit (Alg. 1 lines 5–8)."""
        for name, goal in self.world.subgoals.items():
            if goal == cell and name not in self.options:
                self._changed()
                self.options[name] = Option(self.world, name, self.radius, self.features, self.gamma)
                return self.options[name]
        return None

    def discover_all(self) -> OptionSet:
        """Create the option of every subgoal not yet discovered, as if each had been visited (for
        checks and benchmarks that need the whole option set); returns the set."""
        for cell in self.world.subgoals.values():
            self.discover(cell)
        return self

    def usable_inside(self, outer: Option) -> list[Option]:
        """Options outer's policy may call: learned, with initiation set strictly inside I^outer."""
        return [
            c
            for c in self.options.values()
            if c is not outer
            and c.learned
            and c.initiation.sum() < outer.initiation.sum()
            and not (c.initiation & ~outer.initiation).any()
        ]

    # -- learning ------------------------------------------------------------------------------
    def update(
        self,
        model: TransitionModel,
        tries: np.ndarray | None = None,
        transitions: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
        only: set[str] | None = None,
    ) -> None:
        """Intra-option policies, then option models, for every option (Alg. 1 lines 14–16), or for
        the options named in ``only`` (an execution that overran, ``options.replan_overrun``).

        ``tries`` (``[n_cells, 4]``, how often each pair was taken) makes the policies doubt what
        the model says of pairs it has seen little: planning weighs a primitive's successors by
        n / (n + ``trust_visits``). A pair tried once has a next-state distribution learned from
        one sample (all its mass on what happened once, a slip say), and a skill that counts on
        it bumps a wall waiting for that slip. The option's model is still learned without that
        doubt (it predicts what the policy does); None trusts the model fully. With ``tries`` and
        ``transitions`` the policies also hope for the pairs never tried (``untried_hope``).

        ``transitions`` (cells, actions, next cells: the whole replay) are what the option models
        learn from with ``model_learning="replayed"`` (see :meth:`_replayed`); required then.
        The update of one set is :func:`update_together` of one member.
        """
        update_together([self], [model], [tries], [transitions], [only])

    def _successors(
        self, option: Option, model: TransitionModel, tries: np.ndarray | None, counts: Counts | None
    ) -> tuple[list[Successors], list[Successors], list[Option], Hope | None]:
        """What the option's policy may choose from each acting state: the successors to plan with
        (primitives doubted by ``tries``), those to learn the model with, the inner options, and the
        untried primitives the plan hopes for (``untried_hope``; None when off, or without ``tries`` and
        the replay's ``counts``)."""
        usable = self.usable_inside(option)
        inner = [self._inner_successors(option, c) for c in usable]
        if self.model_learning == "simulated" or counts is None:
            primitives = self._primitive_successors(option, model)
        else:
            primitives = self._replayed(option, counts, model)
        planned = primitives if tries is None else self._doubted(option, primitives, tries)
        hope = None
        if self.untried_hope > 0 and tries is not None and counts is not None:
            hope = _hope(option, tries, counts, self.hope_visits)
        return planned + inner, primitives + inner, usable, hope

    def _doubted(self, option: Option, primitives: list[Successors], tries: np.ndarray) -> list[Successors]:
        trust = visit_trust(tries[option.cells[option.states.numpy()]], self.trust_visits)  # [S, 4]
        return [Successors(s.cells, s.weights * trust[:, a, None], s.available) for a, s in enumerate(primitives)]

    def _primitive_successors(
        self, option: Option, model: TransitionModel, need: np.ndarray | None = None
    ) -> list[Successors]:
        """γ·P(s'|s, a) for each primitive a: the model's ``successors`` most likely next cells
        (:meth:`TransitionModel.most_likely`: a one-hot model's of those each pair has shown, so an
        untried pair offers none and ``untried_hope`` values it), at the pairs (action, acting state)
        where ``need`` (``[4, S]`` bool; all if None; the others get no successors).

        Not renormalised: what the model puts elsewhere, or outside L^o, is mass the option
        cannot count on.
        """
        n_states = len(option.states)
        need = np.ones((N_ACTIONS, n_states), dtype=bool) if need is None else need
        actions, where = (torch.from_numpy(a) for a in np.nonzero(need))
        global_states = torch.from_numpy(option.cells[option.states.numpy()])[where]
        k = min(self.k, self.world.n_cells)
        cells = torch.zeros(N_ACTIONS, n_states, k, dtype=torch.int64)
        weights = torch.zeros(N_ACTIONS, n_states, k)
        top, probs = model.most_likely(global_states, actions, k)  # [c, ≤ k], −1 where none
        idx = torch.where(top >= 0, torch.from_numpy(option.local)[top.clamp(min=0)], -1)  # −1 also outside L^o
        cells[actions, where, : idx.shape[1]] = idx.clamp(min=0)
        weights[actions, where, : idx.shape[1]] = probs.masked_fill(idx < 0, 0.0)
        everywhere = torch.ones(n_states, dtype=torch.bool)
        return [Successors(cells[a], self.gamma * weights[a], everywhere) for a in range(N_ACTIONS)]

    def _inner_successors(self, outer: Option, inner: Option) -> Successors:
        """P^c φ(s) and U^c φ(s) of an inner option c, in the outer option's local cells."""
        into_outer = torch.from_numpy(outer.local[inner.cells])  # c's cells all lie in L^outer (I^c ⊂ I^outer)
        states_global = outer.cells[outer.states.numpy()]
        usable = inner.available_at(states_global)
        at = torch.from_numpy(np.flatnonzero(usable))
        rows = torch.from_numpy(inner.local[states_global[usable]])
        # Every cell where P^c puts mass, not only the ``successors`` most likely: a cut would drop
        # mass that the outer option's V_o and U^o then never see. Where the replay holds c's pairs
        # its rows end at its goal alone; where the model fills in, they spread thinly.
        inner_p = inner.p_table()
        ends = torch.from_numpy(np.flatnonzero((inner_p.numpy() > 0).any(0)))
        cells = torch.zeros(len(states_global), max(len(ends), 1), dtype=torch.int64)
        weights = torch.zeros(len(states_global), max(len(ends), 1))
        cells[at, : len(ends)] = into_outer[ends]
        weights[at, : len(ends)] = inner_p[:, ends][rows].clamp(min=0.0)
        inner_u = inner.u_table()

        def occupancy(called: torch.Tensor) -> torch.Tensor:
            out = torch.zeros(len(called), outer.size)
            out[:, into_outer] = inner_u[torch.from_numpy(inner.local[states_global[called.numpy()]])]
            return out

        return Successors(cells, weights, torch.from_numpy(usable), occupancy=occupancy)

    def _plan(self, group: _Group, choices: list[list[Successors]], hopes: list[Hope | None]) -> None:
        """Gradient value iteration over I^o (minus the goal) of each option of ``group`` (``choices``:
        each one's), with the termination values fixed, warm-started, until the largest change max
        |backup − V_o| is at most ``value_tolerance`` (or ``iterations`` sweeps; ``value_residual``
        says where it stopped); an option that has converged takes no more steps while the others go on.
        The option may then start only where V_o ≥ ``min_value`` (a route to the goal is known),
        so it is not launched from states its model cannot navigate; with ``stop_where_lost`` it
        also ends where V_o < ``min_value`` instead of acting there (every choice scores about 0
        there, so its argmax is arbitrary: the robot would bump a wall until the step cap).

        With ``untried_hope`` h > 0, a primitive never taken at an acting state s is worth at least
        h·γ·max V_o(s') over the cells s' seen one step from s (:class:`Hope`): a floor on what the
        model says of it (an untrained one-hot pair: almost nothing; a model that knows it, more).
        With ``hope_visits`` κ_h > 0 a primitive tried n times is worth Q + κ_h/(n + κ_h)·max(0, hope − Q)
        (Q its backup in the replayed frequencies): one slipped try does not make a move worthless."""
        states = group.states
        entries, available = _choice_entries(choices, group.size)
        hoped, worth = _stack_hopes(hopes), self.untried_hope * self.gamma
        going = torch.ones(len(group), dtype=torch.bool)
        for sweep in range(self.iterations + 1):
            values = group.value_table()
            q = _choice_values(values, entries, available)  # [M, S, C]
            if hoped is not None:
                untried, seen, weight = hoped
                seen_values = values.gather(1, seen.clamp(min=0).flatten(1)).view(seen.shape)
                best_seen = seen_values.masked_fill(seen < 0, 0.0).amax(2)  # [M, S]; V_o >= 0
                hoped_q = torch.maximum(q[..., :N_ACTIONS], (worth * best_seen)[..., None])
                if weight is None:
                    q[..., :N_ACTIONS] = torch.where(untried, hoped_q, q[..., :N_ACTIONS])
                else:  # a pair tried n times hopes with the weight κ_h/(n + κ_h) (1 untried: the floor above)
                    q[..., :N_ACTIONS] += weight * (hoped_q - q[..., :N_ACTIONS])
            delta = q.max(2).values - values[:, states]
            largest = delta.abs().amax(1)
            done = going & ((largest <= self.value_tolerance) | (sweep == self.iterations))
            for m in torch.nonzero(done)[:, 0].tolist():
                group.options[m].value_residual, group.options[m].value_sweeps = float(largest[m]), sweep
            going &= ~done
            if not going.any():
                break
            group.step(-delta, self.lr / group.features.active, going)
        # q is of each option's final V_o: an option that stopped took no step after it.
        policy = self._choose(q).numpy()
        startable = (group.value_table()[:, states] >= self.min_value).numpy()
        for option, policy_m, startable_m in zip(group.options, policy, startable):
            where = np.zeros(option.size, dtype=bool)
            where[states.numpy()] = startable_m
            option.set_startable(where, self.stop_where_lost)
            option.policy[states.numpy()] = policy_m

    def _choose(self, q: torch.Tensor) -> torch.Tensor:
        """π_o from the choice values ``[..., C]`` (primitives first, then inner options): the best
        choice, except that an inner option worth at least (1 − ``call_within``) of the best is
        taken instead (the last such, so the widest). In a model as exact as the replay's, calling a
        skill is never strictly better than the primitives it is made of, only as good where its
        route is the outer option's, and the hierarchy of §4.4 step 5 is there to be used then.
        Choices of value −inf (not available, or padding) are never taken."""
        best = q.argmax(-1)
        options = q[..., N_ACTIONS:]
        if options.shape[-1] == 0:
            return best
        near = options >= (1.0 - self.call_within) * q.max(-1, keepdim=True).values
        last = options.shape[-1] - 1 - near.flip(-1).int().argmax(-1)
        return torch.where(near.any(-1), N_ACTIONS + last, best)

    def _learn_model(self, option: Option, choices: list[Successors]) -> None:
        """TD on U^o and P^o (Eqs. 19–20) under the option's policy: the step of each acting state
        is the expected one over the successors of its chosen choice, the ones its policy was
        planned with (the replay's empirical next states, or the model's, see :meth:`update`); a
        call of an inner option c is composed from c's model (occupancy U^c φ(s), successors
        P^c φ(s))."""
        states = option.states
        chosen = torch.from_numpy(option.policy[states.numpy()])
        rows = torch.arange(len(states))
        all_cells, all_weights, _ = _stack(choices)
        cells, weights = all_cells[rows, chosen], all_weights[rows, chosen]  # [S, K]
        occupancy = torch.eye(option.size)[states]
        for j, succ in enumerate(choices[N_ACTIONS:], start=N_ACTIONS):
            calls = torch.nonzero(chosen == j)[:, 0]
            if len(calls):
                occupancy[calls] = succ.occupancy(calls)
        steps, cells, weights = rows.repeat_interleave(cells.shape[1]), cells.flatten(), weights.flatten()
        beta = option.beta[cells]
        where = torch.stack([steps, cells])
        shape = (len(states), option.size)
        continues = torch.sparse_coo_tensor(where, weights * (1 - beta), shape, check_invariants=True).coalesce()
        stops = torch.zeros(shape).index_put_(tuple(where), weights * beta, accumulate=True)
        # P^o is 0 in every column where the option never ends (most of L^o: the TD target there is
        # C·0 + 0), so its TD runs on the others only: where a step stops or P^o already has mass.
        if option.one_hot:
            ends = np.union1d(np.flatnonzero((stops.numpy() != 0).any(0)), option.end_cells().numpy())
        else:  # a step of compact features moves every column it has error in: all of them
            ends = np.arange(option.size)
        self._td(option, occupancy, continues, stops[:, ends], torch.from_numpy(ends))

    def _replayed(self, option: Option, replayed: Counts, model: TransitionModel) -> list[Successors]:
        """Intra-option, off-policy (Sutton, Precup & Singh 1999): every replayed transition
        (s, a, s') from an acting state s is a step of any option whose policy takes a at s,
        whoever was acting; its TD target is Eqs. 19–20 with the sampled s' (one successor of
        weight γ). With the normalised step of :class:`FeatureLinear` a state's update is the mean
        over its transitions, so all of them at once are the backup over the replay's empirical
        next states, weight γ n(s, a, s') / n(s, a). Those replace the model's successors of every
        pair the replay holds, for planning the policy as well as for its model: the policy is
        then the best one for the very dynamics U^o and P^o describe, and the maximum-likelihood
        estimate from all the data is a better model to plan in than the transition model's
        constant-step SGD, which weighs its last few samples most (household 10x10, 50k steps,
        hel-check-options: options planned in the model, with options.trust_visits = 1, took 5–75%
        more steps than the optimal option for their goal; planned in the replay without that
        doubt, the default run's took 0.8–2.4% more).
        Pairs without a replayed transition keep the model's successors (computed for those only)."""
        row, a, local_next, n = _acting_transitions(option, replayed)
        by_action = []
        for action in range(N_ACTIONS):
            mine = a == action
            order = np.argsort(row[mine], kind="stable")
            r = row[mine][order]
            distinct = np.bincount(r, minlength=len(option.states))  # next states per row
            by_action.append((r, local_next[mine][order], n[mine][order], distinct))
        has_data = np.stack([distinct > 0 for *_, distinct in by_action])
        primitives = self._primitive_successors(option, model, need=~has_data)
        out = []
        for model_succ, (r, nxt, cnt, distinct) in zip(primitives, by_action):
            if not len(r):
                out.append(model_succ)
                continue
            total = np.bincount(r, weights=cnt, minlength=len(option.states))
            slot = np.arange(len(r)) - np.searchsorted(r, r)  # position of each next state within its row
            pad = (0, max(int(distinct.max()), model_succ.cells.shape[1]) - model_succ.cells.shape[1])
            cells = nn.functional.pad(model_succ.cells, pad).clone()
            weights = nn.functional.pad(model_succ.weights, pad).clone()
            rows_with_data = torch.from_numpy(distinct > 0)
            cells[rows_with_data], weights[rows_with_data] = 0, 0.0
            cells[r, slot] = torch.from_numpy(nxt)
            weights[r, slot] = torch.from_numpy(self.gamma * cnt / total[r]).float()
            out.append(Successors(cells, weights, model_succ.available))
        return out

    def _td(
        self, option: Option, occupancy: torch.Tensor, continues: torch.Tensor, stops: torch.Tensor, ends: torch.Tensor
    ) -> None:
        """Semi-gradient TD sweeps (Eqs. 19–20 as :func:`uom_targets`; P^o in its columns ``ends``,
        where ``stops`` holds the steps' stopping weights), warm-started from the last
        update, until the residual max_s |target − current| over the acting states, relative to
        the largest |target| entry, is at most ``model_tolerance`` for both U^o and P^o (or
        ``model_iterations`` sweeps). With η = 1 a sweep is one Jacobi step of the linear system
        that option_check solves, so the error left is at most residual / (1 − ρ), ρ < 1 the
        discounted chance of going on; ``option.td_residual`` says where it stopped.

        ``model_solver="lstd"``: where the residual of the tables is above the
        tolerance, they are set to the sweeps' fixed point at once (:func:`uom_fixed_point`) and
        the residual is measured again (``td_sweeps`` 1; 0 where the tables were within it).
        Compact features are swept either way: their targets are clipped (:meth:`Option.u_table`),
        so their fixed point is not that of a linear system."""
        states = option.states

        def largest(t: torch.Tensor) -> float:
            low, high = torch.aminmax(t)
            return max(float(high), -float(low))

        def relative(error: torch.Tensor, target: torch.Tensor) -> float:
            scale = largest(target) if target.numel() else 0.0
            return largest(error) / scale if scale > 0 else 0.0

        # U's targets and errors are [S, |L|] (dense rows): one storage each for every sweep, not one a sweep.
        u_target, u_error = torch.empty(len(states), option.size), torch.empty(len(states), option.size)
        # One-hot: P^o's columns ``ends`` as one block, stepped row by row like U^o's table (the step of
        # FeatureLinear.sgd_step at distinct states, x + (−η·error)) and written back after the sweeps.
        p_block = option.p.rows[:, ends] if option.one_hot else None
        lr = self.lr / option.features.active  # compact: 3 features share a state's step

        def measure(sweep: int) -> torch.Tensor:
            """The TD errors of the tables now (U's in ``u_error``; P's returned); the residual is the option's."""
            nonlocal u_target
            u_table = option.u_table()
            p_table = p_block if option.one_hot else option.p_table()[:, ends]
            u_target, p_target = uom_targets(occupancy, continues, stops, u_table, p_table, u_out=u_target)
            torch.index_select(u_table, 0, states, out=u_error).sub_(u_target)  # U φ(s) − target, in place
            p_error = p_table[states] - p_target
            option.td_residual = max(relative(u_error, u_target), relative(p_error, p_target))
            option.td_sweeps = sweep
            return p_error

        if self.model_solver == "lstd" and option.one_hot:  # the fixed point at once, then its residual
            measure(0)
            if option.td_residual > self.model_tolerance:
                option.u.rows[states], p_block[states] = uom_fixed_point(
                    occupancy, continues, stops, states, option.u.rows, p_block
                )
                measure(1)
        else:
            for sweep in range(self.model_iterations + 1):
                p_error = measure(sweep)
                if option.td_residual <= self.model_tolerance or sweep == self.model_iterations:
                    break
                option.u.sgd_step(states, u_error, lr, distinct=True)
                if option.one_hot:
                    p_block.index_add_(0, states, p_error * -lr)
                else:
                    option.p.sgd_step(states, p_error, lr, distinct=True)
        if option.one_hot:
            option.p.rows[:, ends] = p_block

    # -- checkpoints ---------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {name: option.state_dict() for name, option in self.options.items()}

    def load_state_dict(self, state: dict) -> None:
        self.options = {}
        self._changed()
        for name, option_state in state.items():
            option = Option(self.world, name, self.radius, self.features, self.gamma)
            option.load_state_dict(option_state)
            self.options[name] = option
        resolve_routes(self.options)


def resolve_routes(options: dict[str, Option]) -> None:
    """Each option's ``route`` (after its policy changed): at each local cell where it acts, the primitive
    an execution deciding there takes, its policy's choice resolved through the inner options it calls
    (call-and-return: at the cell of a call the inner option decides, and so on down). Inner options go
    first: their initiation sets are smaller (options with equal sets never call each other)."""
    for option in sorted(options.values(), key=lambda o: (int(o.initiation.sum()), o.name)):
        route = option.policy.copy()
        for j, name in enumerate(option.inner):
            calls = np.flatnonzero(route == N_ACTIONS + j)
            if len(calls):
                inner = options[name]
                local = inner.local[option.cells[calls]]  # a call is made only where the inner option may start
                route[calls] = np.where(local >= 0, inner.route[local], -1)
        option.route = route


@torch.no_grad()
def update_together(
    sets: list[OptionSet],
    models: list[TransitionModel],
    tries: list[np.ndarray | None],
    transitions: list[tuple[np.ndarray, np.ndarray, np.ndarray] | None],
    only: list[set[str] | None] | None = None,
) -> None:
    """:meth:`OptionSet.update` of several option sets at once, each with its own model, counts,
    replay and ``only`` (the members of a population): the policies of one subgoal's options in all
    of them (the same local cells) are planned as one computation, each stopping at its own
    tolerance, then their models learn option by option (:class:`_Group`); each set's numbers are
    those of its update alone. Subgoals go in order of
    increasing initiation set (inner options are current when outer ones use them; options with
    equal sets never call each other). The sets share their settings (a population's members share
    their method's config): the first's are used."""
    first = sets[0]
    only = [None] * len(sets) if only is None else only
    if first.model_learning == "replayed" and any(replay is None for replay in transitions):
        raise ValueError("options.model_learning=replayed: OptionSet.update needs the replayed transitions")
    counts = [None if replay is None else _count_transitions(*replay) for replay in transitions]
    # the routes before a partial update (``only``), to find the options rerouted through the ones it updates
    routes = [None if names is None else {n: o.route for n, o in s.options.items()} for s, names in zip(sets, only)]
    named = {name: option for option_set in sets for name, option in option_set.options.items()}
    for name in sorted(named, key=lambda name: (int(named[name].initiation.sum()), name)):
        members = [b for b, s in enumerate(sets) if name in s.options and (only[b] is None or name in only[b])]
        if not members:
            continue
        group = _Group([sets[b].options[name] for b in members])
        planned, learned, usable, hopes = zip(
            *(sets[b]._successors(sets[b].options[name], models[b], tries[b], counts[b]) for b in members)
        )
        first._plan(group, list(planned), list(hopes))
        group.write_back()
        for option, choices, inner in zip(group.options, learned, usable):
            option.inner = [c.name for c in inner]
            first._learn_model(option, choices)
            option.learned = True
    for option_set, before, names in zip(sets, routes, only):
        resolve_routes(option_set.options)
        if before is None:
            option_set._changed()
        else:  # the options updated, and those whose route went through them (an outer one calling one)
            now = option_set.options
            rerouted = {name for name, route in before.items() if not np.array_equal(route, now[name].route)}
            option_set._changed(set(names) & set(now) | rerouted)
