"""Monte-Carlo tree search on the PickPlace task, flat or over the learned options (paper §5.1
second phase, §5.3.2, Figure 5).

One implementation, two planners (:class:`MCTS`):

* **flat**: the actions at every state are the 4 primitives;
* **option-based** (hierarchical): every learned option available at the state
  (:meth:`Option.available`), and the primitives where none is (``mcts.primitives=where_no_option``,
  the options' own SMDP) or everywhere beside them (``always``). Choosing an option runs its intra-option policy in the
  simulator until it terminates (at its goal, outside its initiation set, or after
  ``option_max_steps``), nested options call-and-return exactly as
  :func:`hel_torch.skills.options.next_primitive` / :func:`~hel_torch.skills.options.pop_terminated` execute
  them in the real world, the task ending (object placed) or the horizon ending it early.

The search is UCT (Kocsis & Szepesvári 2006) with a generative model, the true simulator
:class:`~hel_torch.envs.household.PickPlaceSimulator` (the env's own dynamics and reward rule):

* **Selection**: at a node, an untried action first (in an order drawn at the node's creation),
  else the UCB1 maximiser  Q̂(s, a) + c·sqrt(ln N(s) / N(s, a)),  with Q̂ the mean return min-max
  normalised over the whole tree (so ``c`` does not depend on the reward scale; Schrittwieser et
  al. 2020, Appendix B).
* **Chance**: the chosen action is simulated from the node's state; each distinct resulting task
  state is its own child node (closed-loop UCT: primitives have at most 3 outcomes, options few).
  Children are keyed by state only, not by the time elapsed, so an option's random duration does
  not split statistics; each simulation still carries its own clock and stops at the horizon.
* **Expansion + rollout**: the first new child of a simulation (or the node at ``max_depth``)
  is evaluated by a rollout (``mcts.rollout``): uniform random over the planner's own actions
  (options included for the option-based planner: the paper's "rollouts of option based
  hierarchical MCTS sometimes terminate early"), or over primitives, or not at all (value 0);
  or, for the option-based planner, no rollout but the value of the leaf's task state under the
  options' *learned* models (``option_models``: V = max_o U^o r + P^o V by value iteration over the
  options alone, :mod:`hel_torch.planning.option_values`; what the hierarchy learned of its skills
  stands in for the random rollout, and the tree above corrects it with the true simulator). The
  flat planner has no options, so with ``option_models`` it rolls out uniform primitives.
* **SMDP backup** (Sutton, Precup & Singh 1999, Eq. 4 / the option's Bellman equation): an action
  that took k primitive steps with rewards r_0..r_{k-1} contributes
  R = Σ_{i<k} γ^i r_i  and discounts the return after it by γ^k, so going up the path
  G ← R + γ^k G,  and Q(s, a) is the running mean of G over the simulations through (s, a).
  A primitive is the case k = 1. With ``mcts.backup=max`` (the default where leaves are model
  values) the G a node passes up is not the simulation's return but the value of its best action so
  far, max_a Q(s, a): Q(s, a) is then the mean over the sampled outcomes of R + γ^k max_a' Q(s', a')
  (a Bellman backup; Keller & Helmert 2013 call UCT with it MaxUCT).

The chosen action at the root is the most visited (ties: the higher mean). Each decision builds a
fresh tree. All randomness comes from one seeded generator, drawn in blocks: the same seed gives
the same plans.

Speed: the inner loops are plain Python over flat lists (the simulator's outcome tables and the
options' policies precompiled per cell); one uniform per primitive step picks the slip outcome
with World's thresholds and one per rollout decision picks the action. See
``benchmarks/bench_mcts.py`` for the measured rates.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np

from hel_torch.envs.household import PickPlaceSimulator
from hel_torch.envs.world import ACTION_NAMES, N_ACTIONS
from hel_torch.planning.option_values import learned_option_models, task_values
from hel_torch.planning.plan_config import MCTSConfig
from hel_torch.skills.options import Option

# Uniforms drawn from the generator at a time; a rollout or an option execution reserves what it
# may need up front so its inner loop needs no bounds check.
_BLOCK = 1 << 16
# Entries per state in the flat outcome tables: 4 actions x 3 slip outcomes.
_STRIDE = N_ACTIONS * 3


class CompiledOptions:
    """The options' execution rules as per-cell lists, for the simulator's tight loops.

    For option ``j`` (its index in ``options``) and global cell ``c``: ``policy[j][c]`` is the
    choice of π_j at c coded as 0..3 a primitive and 4 + i a call of option ``i`` (-1 where π_j does
    not act), ``terminates[j][c]`` is β_j(c) (at its goal or outside I^j), and ``available[c]``
    lists the codes 4 + j of the options that may start at c (``Option.available``).
    """

    def __init__(self, options: Sequence[Option], n_cells: int):
        self.options = list(options)
        index = {o.name: j for j, o in enumerate(self.options)}
        self.policy: list[list[int]] = []
        self.terminates: list[list[bool]] = []
        for option in self.options:
            policy = [-1] * n_cells
            for cell, choice in option.policy_by_cell().items():
                if choice < N_ACTIONS:
                    policy[cell] = choice
                else:
                    inner = option.inner[choice - N_ACTIONS]
                    if inner not in index:
                        raise ValueError(f"option {option.name} calls option {inner}, which is not in the option set")
                    policy[cell] = N_ACTIONS + index[inner]
            terminates = (~option.initiation).copy()
            terminates[option.goal] = True
            acting = np.flatnonzero(~terminates)
            if option.startable.any() and any(policy[c] < 0 for c in acting):
                raise ValueError(f"option {option.name} has no policy at some cell of its initiation set")
            self.policy.append(policy)
            self.terminates.append(terminates.tolist())
        cells = np.arange(n_cells)
        mask = np.array([o.available_at(cells) for o in self.options]).reshape(len(self.options), n_cells)
        self.available: list[tuple[int, ...]] = [
            tuple(N_ACTIONS + j for j in np.flatnonzero(mask[:, c])) for c in range(n_cells)
        ]

    def __len__(self) -> int:
        return len(self.options)


class Node:
    """A decision node: a task state, its actions and their statistics.

    ``counts[i]`` = N(s, a_i), ``values[i]`` = Q(s, a_i) (mean return of the simulations through
    (s, a_i)), ``children[i]`` maps each sampled next state to its node, ``visits`` = N(s) =
    Σ counts, and ``returns_sum`` / ``returns_count`` accumulate every return backed up *from* this
    node, its creation rollout included (what the SMDP backup passes to the parent).
    """

    __slots__ = ("state", "actions", "counts", "values", "children", "visits", "returns_sum", "returns_count", "leaf")

    def __init__(self, state: int, actions: list[int]):
        self.state = state
        self.actions = actions
        self.counts = [0] * len(actions)
        self.values = [0.0] * len(actions)
        self.children: list[dict[int, Node]] = [{} for _ in actions]
        self.visits = 0
        self.returns_sum = 0.0
        self.returns_count = 0
        self.leaf = -math.inf  # its leaf evaluation, once it has had one

    def best_value(self) -> float:
        """max_a Q(s, a) over the tried actions, and the node's leaf evaluation while some action is
        untried (what a Bellman backup passes up)."""
        tried = [v for v, c in zip(self.values, self.counts) if c]
        if len(tried) < len(self.counts):
            tried.append(self.leaf)
        return max(tried)

    def q(self, action: int) -> float:
        """Q(s, a) of an action code (ValueError if the action is not available here)."""
        return self.values[self.actions.index(action)]

    def n(self, action: int) -> int:
        """N(s, a) of an action code."""
        return self.counts[self.actions.index(action)]


class MCTS:
    """UCT over the primitives (``options`` empty: flat) or primitives + options (hierarchical).

    Args:
        simulator: the true task model.
        config: exploration constant, γ, depth, rollout policy and length.
        options: the learned options (all of them: an option's policy may call any); those
            available at a state are the extra actions there. Empty: the flat planner.
        horizon: the episode's maximal length (400); a simulation stops when its clock reaches it.
        option_max_steps: an option still running after this many steps is stopped (as in
            phase 1, ``options.max_steps`` of the run that learned them).
        seed: seeds the planner's generator.

    Action codes: 0..3 the primitives (up, down, left, right), 4 + j option ``options[j]``.
    """

    def __init__(
        self,
        simulator: PickPlaceSimulator,
        config: MCTSConfig,
        options: Sequence[Option] = (),
        horizon: int = 400,
        option_max_steps: int = 400,
        seed: int | np.random.SeedSequence = 0,
    ):
        self.sim = simulator
        self.config = config
        self.gamma = float(config.gamma)
        self.horizon = int(horizon)
        self.option_max_steps = int(option_max_steps)
        self.compiled = CompiledOptions(options, simulator.n_cells)
        self.options = self.compiled.options
        self.hierarchical = len(self.options) > 0
        self.kind = "options" if self.hierarchical else "flat"
        self.rng = np.random.default_rng(seed)
        self._buf: list[float] = []
        self._i = 0
        self._codes: list[int] = []
        self._ci = 0
        # Flat views of the simulator's tables: index (state * 4 + action) * 3 + outcome.
        self._next = simulator.next_state.reshape(-1).tolist()
        self._reward = simulator.reward.reshape(-1).tolist()
        self._done = simulator.done.reshape(-1).tolist()
        self._cell = (np.arange(simulator.n_states) % simulator.n_cells).tolist()
        self._t1, self._t2 = simulator.thresholds
        self._primitives = list(range(N_ACTIONS))
        self._options_only = config.primitives == "where_no_option"  # primitives where no option may start
        # mcts.rollout=option_models: the leaf value of every task state (placed: 0), planned once;
        # mcts.backup=auto backs up the best action's value where leaves are such values.
        self._leaf_values: list[float] = []
        if config.rollout == "option_models" and self.hierarchical:
            values = task_values(
                simulator.world,
                learned_option_models(self.options),
                simulator.object_cell,
                simulator.destination_cell,
                simulator.rewards,
                self.gamma,
            )
            self._leaf_values = values.reshape(-1).tolist() + [0.0] * simulator.n_cells
        backup = config.backup if config.backup != "auto" else ("max" if self._leaf_values else "mean")
        self.bellman_backup = backup == "max"
        # Counters since construction (or the last reset_counters).
        self.tree_steps = 0
        self.rollout_steps = 0
        self.simulations = 0
        self.search_seconds = 0.0
        self._lo = math.inf
        self._hi = -math.inf

    # -- random draws -----------------------------------------------------------------------------
    def _reserve(self, n: int) -> None:
        """Make sure ``n`` uniforms are left in the buffer (drawing a new block keeps the stream)."""
        if len(self._buf) - self._i < n:
            self._buf = self._buf[self._i :] + self.rng.random(max(_BLOCK, n)).tolist()
            self._i = 0

    def reset_counters(self) -> None:
        self.tree_steps = self.rollout_steps = self.simulations = 0
        self.search_seconds = 0.0

    # -- actions ----------------------------------------------------------------------------------
    def actions_at(self, state: int) -> list[int]:
        """The planner's actions at ``state``: primitives, plus the options available there."""
        if not self.hierarchical:
            return list(self._primitives)
        options = list(self.compiled.available[self._cell[state]])
        if self._options_only and options:
            return options
        return self._primitives + options

    def action_name(self, action: int) -> str:
        return ACTION_NAMES[action] if action < N_ACTIONS else f"o_{self.options[action - N_ACTIONS].name}"

    def _new_node(self, state: int) -> Node:
        actions = self.actions_at(state)
        self._reserve(len(actions))
        buf, i = self._buf, self._i
        for k in range(len(actions) - 1, 0, -1):  # Fisher–Yates: the order untried actions are tried in
            j = int(buf[i] * (k + 1))
            i += 1
            actions[k], actions[j] = actions[j], actions[k]
        self._i = i
        return Node(state, actions)

    # -- the simulator ----------------------------------------------------------------------------
    def step(self, state: int, action: int, limit: int) -> tuple[int, float, float, int, bool]:
        """Simulate one action from ``state`` for at most ``limit`` primitive steps.

        Returns ``(next_state, R, γ^k, k, done)``: R = Σ_{i<k} γ^i r_i over the k primitive steps
        taken (k = 1 for a primitive), and ``done`` when the object was placed.
        """
        if action < N_ACTIONS:
            self._reserve(1)
            u = self._buf[self._i]
            self._i += 1
            j = (state * N_ACTIONS + action) * 3 + (u >= self._t1) + (u >= self._t2)
            self.tree_steps += 1
            return self._next[j], self._reward[j], self.gamma, 1, self._done[j]
        self._reserve(limit)
        out = self._run_option(action - N_ACTIONS, state, limit)
        self.tree_steps += out[3]
        return out

    def _run_option(self, option: int, state: int, limit: int) -> tuple[int, float, float, int, bool]:
        """Call-and-return execution of option ``option`` (nested options included) from ``state``,
        for at most ``limit`` steps, drawing one uniform per primitive step. The caller reserves
        ``limit`` uniforms. Same rule as ``next_primitive`` + ``pop_terminated``: the innermost
        option chooses (pushing any option it calls); after each step every running option has
        taken one more step and options end innermost first while β = 1; once the execution has
        taken ``option_max_steps`` steps it ends with every option in it."""
        policy, terminates, cell_of = self.compiled.policy, self.compiled.terminates, self._cell
        nxt, rew, done = self._next, self._reward, self._done
        t1, t2, gamma, max_steps = self._t1, self._t2, self.gamma, self.option_max_steps
        buf, i = self._buf, self._i
        stack = [option]  # the running options, outermost first
        k, ret, disc, finished = 0, 0.0, 1.0, False
        while True:
            cell = cell_of[state]
            choice = policy[stack[-1]][cell]
            while choice >= N_ACTIONS:  # call-and-return: push the called option
                stack.append(choice - N_ACTIONS)
                choice = policy[choice - N_ACTIONS][cell]
            if choice < 0:
                raise RuntimeError(f"option {self.options[stack[-1]].name} has no choice at cell {cell}")
            u = buf[i]
            i += 1
            j = (state * N_ACTIONS + choice) * 3 + (u >= t1) + (u >= t2)
            ret += disc * rew[j]
            disc *= gamma
            k += 1
            state = nxt[j]
            if done[j]:
                finished = True
                break
            cell = cell_of[state]
            if k >= max_steps:  # the execution's cap ends every option in it
                break
            while stack and terminates[stack[-1]][cell]:
                stack.pop()
            if not stack or k >= limit:
                break
        self._i = i
        return state, ret, disc, k, finished

    def rollout(self, state: int, t: int) -> float:
        """The discounted return of a rollout from ``state`` at time ``t`` (leaf evaluation)."""
        mode = self.config.rollout
        steps_left = min(self.config.rollout_steps, self.horizon - t)
        if mode == "none" or steps_left <= 0:
            return 0.0
        if self._leaf_values:
            return self._leaf_values[state]
        if mode != "uniform" or not self.hierarchical:
            return self._rollout_primitives(state, steps_left)
        self._reserve(2 * steps_left)  # ≤ one choice and one outcome draw per primitive step
        return self._rollout_options(state, steps_left)

    def _reserve_codes(self, n: int) -> None:
        """Make sure ``n`` primitive-rollout codes are left: ``3 a + outcome`` for a uniform action
        a (one uniform) and its slip outcome (another, World's thresholds), computed in numpy a
        block at a time so that the rollout loop is one table lookup per step."""
        if len(self._codes) - self._ci < n:
            u = self.rng.random((max(_BLOCK, n), 2))
            codes = (u[:, 0] * N_ACTIONS).astype(np.int64) * 3 + (u[:, 1] >= self._t1) + (u[:, 1] >= self._t2)
            self._codes = self._codes[self._ci :] + codes.tolist()
            self._ci = 0

    def _rollout_primitives(self, state: int, steps: int) -> float:
        """Uniform random primitives for ``steps`` steps at most (or until the object is placed)."""
        self._reserve_codes(steps)
        nxt, rew, done, gamma = self._next, self._reward, self._done, self.gamma
        codes = self._codes
        start = self._ci
        ret, disc, k = 0.0, 1.0, start
        for k in range(start, start + steps):
            j = state * _STRIDE + codes[k]
            ret += disc * rew[j]
            if done[j]:
                break
            state = nxt[j]
            disc *= gamma
        self._ci = k + 1
        self.rollout_steps += k + 1 - start
        return ret

    def _rollout_options(self, state: int, steps: int) -> float:
        nxt, rew, done = self._next, self._reward, self._done
        available, cell_of = self.compiled.available, self._cell
        t1, t2, gamma = self._t1, self._t2, self.gamma
        ret, disc, left = 0.0, 1.0, steps
        while left > 0:
            extra = available[cell_of[state]]
            pick = int(self._buf[self._i] * (N_ACTIONS + len(extra)))
            self._i += 1
            if pick < N_ACTIONS:
                u = self._buf[self._i]
                self._i += 1
                j = (state * 4 + pick) * 3 + (u >= t1) + (u >= t2)
                ret += disc * rew[j]
                left -= 1
                if done[j]:
                    break
                state = nxt[j]
                disc *= gamma
            else:
                state, r, d, k, finished = self._run_option(extra[pick - N_ACTIONS] - N_ACTIONS, state, left)
                ret += disc * r
                disc *= d
                left -= k
                if finished:
                    break
        self.rollout_steps += steps - left
        return ret

    # -- the search ----------------------------------------------------------------------------------
    def _select(self, node: Node) -> int:
        """Index of the action to try: an untried one, else the UCB1 maximiser."""
        counts = node.counts
        for i, n in enumerate(counts):
            if n == 0:
                return i
        lo, hi = self._lo, self._hi
        scale = 1.0 / (hi - lo) if hi > lo else 0.0
        explore = self.config.exploration * math.sqrt(math.log(node.visits))
        values = node.values
        best, best_score = 0, -math.inf
        for i, n in enumerate(counts):
            score = (values[i] - lo) * scale + explore / math.sqrt(n)
            if score > best_score:
                best, best_score = i, score
        return best

    def _simulate(self, root: Node, t0: int) -> None:
        """One simulation: selection and chance down the tree, expansion, rollout, SMDP backup."""
        node, t, depth = root, t0, 0
        path: list[tuple[Node, int, float, float]] = []  # (node, action index, R, γ^k)
        leaf_node: Node | None = None
        leaf = 0.0
        while True:
            if depth >= self.config.max_depth:
                leaf_node, leaf = node, self.rollout(node.state, t)
                break
            i = self._select(node)
            state, reward, discount, k, finished = self.step(node.state, node.actions[i], self.horizon - t)
            path.append((node, i, reward, discount))
            t += k
            depth += 1
            if finished or t >= self.horizon:  # placed, or truncated by the horizon: nothing follows
                break
            child = node.children[i].get(state)
            if child is None:
                child = node.children[i][state] = self._new_node(state)
                leaf_node, leaf = child, self.rollout(state, t)
                break
            node = child
        if leaf_node is not None:
            leaf_node.returns_sum += leaf
            leaf_node.returns_count += 1
            leaf_node.leaf = leaf
        g = leaf
        best_of_node = self.bellman_backup
        for node, i, reward, discount in reversed(path):
            g = reward + discount * g  # SMDP backup: R + γ^k G
            n = node.counts[i] + 1
            node.counts[i] = n
            q = node.values[i] + (g - node.values[i]) / n
            node.values[i] = q
            if best_of_node:  # what the parent backs up: this node's best value so far, not this return
                g = node.best_value()
            node.visits += 1
            node.returns_sum += g
            node.returns_count += 1
            if q < self._lo:
                self._lo = q
            if q > self._hi:
                self._hi = q
        self.simulations += 1

    def search(self, state: int, t: int, simulations: int) -> Node:
        """Build a tree from task ``state`` at episode time ``t`` with ``simulations`` simulations."""
        start = time.perf_counter()
        self._lo, self._hi = math.inf, -math.inf
        root = self._new_node(state)
        for _ in range(simulations):
            self._simulate(root, t)
        self.search_seconds += time.perf_counter() - start
        return root

    @staticmethod
    def best_action(root: Node) -> int:
        """The most visited root action; ties go to the higher mean return, then to the first."""
        best = max(range(len(root.actions)), key=lambda i: (root.counts[i], root.values[i]))
        return root.actions[best]

    def plan(self, state: int, t: int, simulations: int) -> int:
        """The action code to take at ``state`` (time ``t``) after ``simulations`` simulations."""
        return self.best_action(self.search(state, t, simulations))
