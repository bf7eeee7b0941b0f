"""The exploring agent: model learning, exploration rewards, options and exploration values.

One :class:`ExplorationAgent` per run. What it learns from a step is the same for every
explorer (Alg. 1 line 4: the transition model learns every step; options are discovered and
learned alike); the explorer (``EXPLORERS``) only says which exploration reward drives it and
decides what to do next:

* ``surprise_hel``: Surprise-HEL (Alg. 2 lines 1–9): greedy over primitives and options under
  Q_int with the surprise reward r_int (Eqs. 9–11), overridden by the available option whose
  goal area the model knows worst;
* ``surprise``: the flat explorer: greedy over primitives under the same Q_int, no options;
* ``ex2`` and ``count``: greedy over primitives and options, with r_int replaced by the EX2
  novelty bonus or by β/√n(s, a) (:mod:`hel_torch.explorers.bonuses`);
* ``random``: uniform over primitives and available options.

Greedy explorers re-plan every K steps (Alg. 1 l. 12). A chosen option runs to termination
(call-and-return, with an execution stack of nested options) whatever the explorer.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from hel_torch.config import TrainConfig
from hel_torch.envs.world import N_ACTIONS, World
from hel_torch.explorers.bonuses import CountBonus, Ex2Bonus
from hel_torch.learning.features import make_features
from hel_torch.learning.intrinsic_reward import IntrinsicReward
from hel_torch.learning.replay import ReplayBuffer
from hel_torch.learning.transition_model import TransitionModel
from hel_torch.learning.value_iteration import LinearValues
from hel_torch.skills.options import (
    Frame,
    Option,
    OptionSet,
    execution_limit,
    next_primitive,
    pop_terminated,
    visit_trust,
)

# Ties in Q (common early, when many pairs are unvisited) are broken by noise this small.
TIE_BREAK_NOISE = 1e-9


class RandomExplorer:
    """Uniform over the primitives and the options available here; never plans.

    The base of every explorer: it runs a chosen option to termination (its policy may call an
    inner option, which runs to its own termination before the caller chooses again); an option
    stops at its goal, outside its initiation set, where it knows no way (``options.stop_where_lost``),
    after ``options.overrun`` (if > 0) times the steps its value expects from where it started, or after
    ``options.max_steps`` steps.
    """

    uses_options = True  # whether the agent discovers and learns options for this explorer
    reward: str | None = None  # the exploration reward the agent learns: surprise, count, ex2
    plans = False  # whether the agent re-plans Q_int every K steps
    generative = False  # whether it draws its transitions from a generative model instead of walking

    def __init__(self) -> None:
        self.stack: list[Frame] = []

    def decide(self, agent: ExplorationAgent, cell: int) -> int | Option:
        options = agent.available_options(cell)
        pick = int(agent.rng.integers(N_ACTIONS + len(options)))
        return pick if pick < N_ACTIONS else options[pick - N_ACTIONS]

    def act(self, agent: ExplorationAgent, cell: int) -> int:
        if not self.stack:
            choice = self.decide(agent, cell)
            if isinstance(choice, int):
                return choice
            oc = agent.config.options
            limit = execution_limit(choice, cell, agent.config.planning.gamma, oc.overrun, oc.overrun_min)
            self.stack.append(Frame(choice, limit=limit))
        return next_primitive(self.stack, cell, agent.options.options)

    def after_step(self, agent: ExplorationAgent, next_cell: int) -> None:
        capped = 0  # the steps of the outermost execution the cap stopped (it holds the inner ones')
        for frame in pop_terminated(self.stack, next_cell, agent.config.options.max_steps):
            stats = frame.option.stats
            stats.executions += 1
            stats.steps += frame.steps
            stats.successes += int(next_cell == frame.option.goal)
            if not frame.option.terminates(next_cell):
                stats.capped_steps += frame.steps
                capped = frame.steps
        agent.capped_steps += capped
        if self.plans and agent.steps % agent.config.planning.every == 0:
            agent.plan()

    def state_dict(self) -> dict:
        return {"stack": [(frame.option.name, frame.steps, frame.limit) for frame in self.stack]}

    def load_state_dict(self, state: dict, options: OptionSet) -> None:
        # (name, steps) entries come from checkpoints written before options.overrun: no limit of their own
        self.stack = [Frame(options.options[name], *rest) for name, *rest in state["stack"]]


class GreedyExplorer(RandomExplorer):
    """Greedy under Q_int over primitives and available options (Alg. 2 line 2)."""

    plans = True

    def __init__(self, reward: str, uses_options: bool) -> None:
        super().__init__()
        self.reward, self.uses_options = reward, uses_options

    def greedy(self, agent: ExplorationAgent, cell: int, options: list[Option]) -> int | Option:
        cells = torch.tensor([cell])
        q = agent.q_values(cells)[0].tolist()
        if options:
            v_all = agent.values.all_values()
            state_reward = agent.state_rewards()
            q += [float(agent.option_q(o, cells, state_reward)(v_all)[0]) for o in options]
        best = int(np.argmax(np.array(q) + TIE_BREAK_NOISE * agent.rng.random(len(q))))
        return best if best < N_ACTIONS else options[best - N_ACTIONS]

    def decide(self, agent: ExplorationAgent, cell: int) -> int | Option:
        return self.greedy(agent, cell, agent.available_options(cell))


class HierarchicalExplorer(GreedyExplorer):
    """Surprise-HEL's choice (Alg. 2 lines 1–9).

    At a decision (no option running) the default is the greedy choice under Q_int over
    primitives and available options; every available option o_i then replaces it when the mean
    surprise of replayed transitions around o_i's goal exceeds that around the current choice
    (around the robot for a primitive, around the goal for an option); an option whose goal is
    inside the robot's own area is not a candidate, since going there shows nothing new (without
    this rule the robot steps off a goal and the override sends it straight back). Nor is one that
    the override has already sent the robot with, unless its goal area has become more surprising
    than when that trip ended (with the default measure, the share of untried pairs, it never
    does): one trip measures an area; what the robot left there is the greedy plan's, which weighs
    it against everything else. Without this rule the two fight: the greedy plan walks off towards
    the frontier, the override pulls the robot back to the one untried pair of the area it has
    just left, and so on for thousands of steps. That memory is set aside while the greedy plan is
    stuck (``options.stall_steps`` steps without a pair tried for the first time): where the plan's
    optimism is spread over every little-tried pair, untried pairs a few steps away weigh no more
    than the known ones around the robot, and the robot may wander known rooms for thousands of
    steps; a trip to the least known area is then what the hierarchy is for. Nor, finally, is one
    whose goal area is known (its surprise at most ``options.known_below``).
    """

    def __init__(self, reward: str = "surprise") -> None:
        super().__init__(reward=reward, uses_options=True)
        self.measured: dict[str, float] = {}  # option -> its goal area's surprise when its last override trip ended
        self.sent: str | None = None  # the option the override launched, while it runs

    def decide(self, agent: ExplorationAgent, cell: int) -> int | Option:
        options = agent.available_options(cell)
        choice = self.greedy(agent, cell, options)
        here = agent.world.cell_rc[cell]
        radius = agent.config.options.area_radius
        # An option whose goal area is where the robot already is shows nothing new: not a candidate.
        candidates = [o for o in options if np.abs(agent.world.cell_rc[o.goal] - here).sum() > radius]
        if not candidates:
            return choice
        current = cell if isinstance(choice, int) else choice.goal
        surprise = agent.area_surprise([current] + [o.goal for o in candidates])
        # Not again to an area a trip has measured, unless it has become more surprising since, or the
        # greedy plan is stuck: no pair tried for the first time in options.stall_steps steps.
        stall = agent.config.options.stall_steps
        if stall and agent.steps - agent.last_first_try >= stall:
            fresh = list(range(len(candidates)))
        else:
            fresh = [i for i, o in enumerate(candidates) if surprise[1 + i] > self.measured.get(o.name, -np.inf)]
        if not fresh:
            return choice
        best = max(fresh, key=lambda i: surprise[1 + i])
        # A known area (surprise below options.known_below) is not worth a trip, however it compares:
        # once everything within an option's reach is known, the greedy plan over the whole map decides.
        if surprise[1 + best] <= max(surprise[0], agent.config.options.known_below):
            return choice
        self.sent = candidates[best].name
        return candidates[best]

    def after_step(self, agent: ExplorationAgent, next_cell: int) -> None:
        super().after_step(agent, next_cell)
        if agent.steps % agent.config.planning.every == 0 and agent.config.options.area_measure in ("kl", "surprise"):
            agent.refresh_area_surprise()
        if self.sent is not None and not self.stack:  # the override's trip is over: its area is measured
            self.measured[self.sent] = float(agent.area_surprise([agent.options.options[self.sent].goal])[0])
            self.sent = None

    def state_dict(self) -> dict:
        return {**super().state_dict(), "measured": dict(self.measured), "sent": self.sent}

    def load_state_dict(self, state: dict, options: OptionSet) -> None:
        super().load_state_dict(state, options)
        self.measured, self.sent = dict(state.get("measured", {})), state.get("sent")


class OracleExplorer(RandomExplorer):
    """The limit of every explorer: not an explorer that walks but a generative model that
    samples the state–action pairs in turn (each pass over all pairs in a fresh random order),
    one per step, s' from the true dynamics. The agent learns from what it draws exactly as it
    learns from a walk, so at equal steps no explorer can feed the learner better data."""

    uses_options = False
    generative = True  # the trainer puts the robot at ``cell`` before each step

    def __init__(self) -> None:
        super().__init__()
        self.order = np.zeros(0, dtype=np.int64)  # the current pass over the pairs: s·A + a
        self.drawn = 0
        self.cell = -1

    def act(self, agent: ExplorationAgent, cell: int) -> int:
        if self.drawn == len(self.order):
            self.order, self.drawn = agent.rng.permutation(agent.world.n_cells * N_ACTIONS), 0
        self.cell, action = divmod(int(self.order[self.drawn]), N_ACTIONS)
        self.drawn += 1
        agent.visits[self.cell] += 1  # it stood there
        return action

    def state_dict(self) -> dict:
        return {"order": self.order.copy(), "drawn": self.drawn, "cell": self.cell}

    def load_state_dict(self, state: dict, options: OptionSet) -> None:
        self.order, self.drawn, self.cell = state["order"].copy(), int(state["drawn"]), int(state["cell"])


# What each explorer name of config.Explorer builds. Ablations of Surprise-HEL: ``surprise_options``
# drops the override (greedy over primitives and options), ``surprise`` the options too;
# ``count_hel`` is Surprise-HEL's hierarchy driven by the count bonus instead of r_int.
EXPLORERS = {
    "surprise_hel": HierarchicalExplorer,
    "surprise_options": lambda: GreedyExplorer(reward="surprise", uses_options=True),
    "surprise": lambda: GreedyExplorer(reward="surprise", uses_options=False),
    "count_hel": lambda: HierarchicalExplorer(reward="count"),
    "ex2": lambda: GreedyExplorer(reward="ex2", uses_options=True),
    "count": lambda: GreedyExplorer(reward="count", uses_options=True),
    "random": RandomExplorer,
    "oracle": OracleExplorer,
}


class ExplorationAgent:
    def __init__(self, config: TrainConfig, world: World):
        self.config = config
        self.world = world
        n = world.n_cells
        self.features = make_features(config.model.features, world)
        self.model = TransitionModel(self.features, n, N_ACTIONS, config.model.lr, config.model.prob_floor)
        self.replay = ReplayBuffer(config.replay.capacity, seed=config.seed + 1)
        self.explorer = EXPLORERS[config.agent]()
        self.uses_options = self.explorer.uses_options
        self.intrinsic = self._exploration_reward(self.explorer.reward)
        p = config.planning
        optimistic = config.intrinsic.initial / (1.0 - p.gamma) if p.optimistic else 0.0
        self.values = LinearValues(self.features, initial_value=optimistic)
        self.rng = np.random.default_rng(config.seed + 2)
        # How often each next state followed each pair: its keys are the "seen" states of Eq. 10's
        # m(s, a); its frequencies are the empirical Q̂ that the area KL of Alg. 2 line 4 uses.
        self.seen_next: dict[tuple[int, int], dict[int, int]] = {}
        self.visits = np.zeros(n, dtype=np.int64)
        self.tries = np.zeros((n, N_ACTIONS), dtype=np.int64)  # how often each pair was taken
        self.surprise_sum = np.zeros(n)
        self.surprise_count = np.zeros(n, dtype=np.int64)
        self.steps = 0
        self.last_first_try = 0  # the last step at which a pair was tried for the first time
        self.capped_steps = 0  # environment steps spent in option executions stopped by a cap
        self.planning_residual = float("nan")  # largest |TD error| of the last value-iteration sweep
        oc = config.options
        self.options = OptionSet.from_config(world, oc, p.gamma)
        # Per-cell sums and counts of the surprise of a replay sample, refreshed every K steps:
        # what "the area the model knows worst" is measured on (Alg. 2 line 4).
        self.area_surprise_sum = np.zeros(n)
        self.area_surprise_count = np.zeros(n)
        self.unknown_surprise = math.log(n)  # an area with no replayed transition: the untrained model's

    def _exploration_reward(self, kind: str | None) -> IntrinsicReward | CountBonus | Ex2Bonus | None:
        """What r_int(s, a) is for this explorer: the surprise reward of Eqs. 9–11 or a baseline's."""
        n = self.world.n_cells
        if kind == "surprise":
            ic = self.config.intrinsic
            decay = ic.decay if ic.rule == "visits" else 0.0
            return IntrinsicReward(
                self.features, N_ACTIONS, ic.initial, ic.alpha, ic.threshold, ic.shrink, ic.floor, decay
            )
        if kind == "count":
            return CountBonus(n, N_ACTIONS, self.config.count.beta)
        if kind == "ex2":
            e = self.config.ex2
            return Ex2Bonus(
                self.features, n, N_ACTIONS, self.replay, self.config.seed + 3,
                e.hidden, e.lr, e.batch_size, e.updates, e.every, e.exemplars, e.window, self.config.intrinsic.floor,
            )  # fmt: skip
        return None

    # -- acting --------------------------------------------------------------------------------
    def q_values(self, cells: torch.Tensor) -> torch.Tensor:
        """Q_int(s, a) = r_int(s, a) + γ E_P[V(s')|s, a] over primitives: ``[B, 4]``."""
        return self._primitive_q(cells)(self.values.all_values())

    def _primitive_q(self, cells: torch.Tensor):
        """Q_int(s, a) at a batch of cells as a function of V_all (the model's rows read once).

        With κ = ``planning.trust_visits`` > 0 the model of a pair tried n times is trusted by
        n / (n + κ), and the rest of its mass leads to the optimistic value initial / (1 − γ) (θ_int^0,
        what an unvisited state is worth): E[V(s')] = n/(n+κ) E_P[V(s')] + κ/(n+κ) V_opt. A pair
        tried once has all its learned mass on what happened once (a slip against a doorway, say),
        and without the doubt the plan forgets that the doorway was ever there."""
        p = self.config.planning
        rewards, next_values = self.intrinsic(cells), self.model.next_values(cells)
        trust = visit_trust(self.tries[cells.numpy()], p.trust_visits)
        unknown = (1.0 - trust) * self.config.intrinsic.initial / (1.0 - p.gamma)  # V_opt, as θ_int^0
        return lambda v_all: rewards + p.gamma * (trust * next_values(v_all) + unknown)

    def option_q(self, option: Option, cells: torch.Tensor, state_reward: torch.Tensor):
        """Q_int(s, o) = r_oᵀ U^o φ(s) + (P^o φ(s))ᵀ θ_int (SPEC item 5), as a function of V_all;
        ``state_reward`` is r_o for every cell: the intrinsic reward averaged over actions."""
        local = torch.from_numpy(option.local[cells.numpy()])
        around = torch.from_numpy(option.cells)
        reward = option.u.rows[local] @ state_reward[around]
        p_rows = option.p.rows[local]
        return lambda v_all: reward + p_rows @ v_all[around]

    def state_rewards(self) -> torch.Tensor:
        """r_o(s) for every cell: r_int(s, ·) averaged over actions, ``[n_cells]``."""
        return self.intrinsic(torch.arange(self.world.n_cells)).mean(1)

    def available_options(self, cell: int) -> list[Option]:
        return [o for o in self.options if o.available(cell)] if self.uses_options else []

    def area_surprise(self, cells: list[int]) -> np.ndarray:
        """How little the model knows the area around each of ``cells`` (Alg. 2 l. 4): the cells
        within ``options.area_radius`` steps, measured as ``options.area_measure`` says.

        * ``untried`` (default): the share of the area's state–action pairs the model was never
          trained on (a cell never visited counts its four). There the model's P is still its
          uniform start, so its expected surprise is log n_cells, far above that of any trained
          pair: the share is what the area's mean surprise is made of, up to a small remainder.
          Exact and live: no sampling, so a small area far from the robot is not rated by the
          few transitions a replay sample happens to hold there, and it never rises;
        * ``reward``: the mean exploration reward r_int(s, a) over the area's pairs, read live
          (an untried pair reads its initial value);
        * ``kl`` and ``surprise``: the mean over a replay sample's transitions from the area
          (:meth:`refresh_area_surprise`). A cell never visited has no transition to measure;
          the model knows it least of all, so it counts as one transition with the surprise of
          the untrained model, log n_cells; an area with no sampled transition reads that too.
        """
        measure = self.config.options.area_measure
        if measure == "untried":
            per_cell, weight = (self.tries == 0).mean(1), None
        elif measure == "reward":
            per_cell, weight = self.state_rewards().numpy(), None
        else:
            unvisited = self.visits == 0
            per_cell = self.area_surprise_sum + unvisited * self.unknown_surprise
            weight = self.area_surprise_count + unvisited
        rc = self.world.cell_rc
        out = np.empty(len(cells))
        for i, cell in enumerate(cells):
            near = np.abs(rc - rc[cell]).sum(1) <= self.config.options.area_radius
            if weight is None:
                out[i] = per_cell[near].mean()
            else:
                count = weight[near].sum()
                out[i] = per_cell[near].sum() / count if count else self.unknown_surprise
        return out

    def act(self, cell: int) -> int:
        return self.explorer.act(self, cell)

    # -- learning ------------------------------------------------------------------------------
    def observe(self, cell: int, action: int, next_cell: int) -> float:
        """Learn from one real transition; returns its surprise −log P(s'|s, a) under the model
        before it learned from it (SPEC item 2)."""
        self.replay.add(cell, action, next_cell)
        # Alg. 1 line 4 learns "with current experience": the new transition plus replayed ones.
        log_likelihood = self.model.learn(*self.replay.sample_with_newest(self.config.model.batch_size))
        surprise = -float(log_likelihood[0])  # the new transition's, before the model learned from it
        seen = self.seen_next.setdefault((cell, action), {})
        seen[next_cell] = seen.get(next_cell, 0) + 1
        if isinstance(self.intrinsic, IntrinsicReward):
            self.intrinsic.update(cell, action, self.model.log_mass(cell, action, list(seen)))
        elif self.intrinsic is not None:
            self.intrinsic.observe(cell, action, next_cell)
        self.visits[next_cell] += 1
        self.tries[cell, action] += 1
        self.surprise_sum[cell] += surprise
        self.surprise_count[cell] += 1
        self.steps += 1
        if self.tries[cell, action] == 1:
            self.last_first_try = self.steps
        if self.uses_options:
            self.options.discover(next_cell)
            if self.steps % self.config.options.every == 0:
                self.options.update(self.model, self.tries, self.replay.transitions())
        self.explorer.after_step(self, next_cell)
        return surprise

    def start(self, cell: int) -> None:
        """The robot is at ``cell`` before the first step."""
        self.visits[cell] += 1

    @torch.no_grad()
    def plan(self) -> None:
        """Update the exploration policy by gradient value iteration over replayed states, over
        primitives and (for explorers with options) the learned options available at each state."""
        p = self.config.planning
        states = self.replay.states()
        primitive = self._primitive_q(states)
        with_options = []
        state_reward = self.state_rewards()
        for option in self.options if self.uses_options else []:
            at = torch.from_numpy(option.available_at(states.numpy()))
            if at.any():
                with_options.append((at, self.option_q(option, states[at], state_reward)))

        def q_of_values(v_all: torch.Tensor) -> torch.Tensor:
            q = primitive(v_all)
            if not with_options:
                return q
            extra = torch.full((len(states), len(with_options)), -torch.inf)
            for j, (at, option_q) in enumerate(with_options):
                extra[at, j] = option_q(v_all)
            return torch.cat([q, extra], 1)

        self.planning_residual = self.values.sweep(states, q_of_values, p.lr, p.iterations)

    @torch.no_grad()
    def refresh_area_surprise(self) -> None:
        """Per-cell sums of the surprise of a replay sample (``options.area_measure``):

        * ``surprise``: −log P(s'|s, a), Alg. 2 line 4 to the letter. In a slippery world it
          never falls below the entropy of Q, so once areas are learned their comparison is
          decided by how slippery they are, not by what the model knows;
        * ``kl`` (default): log Q̂(s'|s, a) − log P(s'|s, a) with Q̂ the empirical frequencies of
          the agent's experience: a sample of the surprise of Eq. 5, KL(Q‖P), which goes to 0
          where the model is right.
        """
        cells, actions, next_cells = self.replay.sample(self.config.options.area_samples)
        surprise = -self.model.log_prob(cells, actions, next_cells).double().numpy()
        if self.config.options.area_measure == "kl":
            empirical = []
            for c, a, s2 in zip(cells.tolist(), actions.tolist(), next_cells.tolist()):
                counts = self.seen_next[(c, a)]
                empirical.append(counts[s2] / sum(counts.values()))
            surprise += np.log(empirical)
        n = self.world.n_cells
        self.area_surprise_sum = np.bincount(cells.numpy(), weights=surprise, minlength=n)
        self.area_surprise_count = np.bincount(cells.numpy(), minlength=n).astype(np.float64)

    # -- what is logged ------------------------------------------------------------------------
    def visited_states(self) -> int:
        return int((self.visits > 0).sum())

    def untried_pairs(self) -> int:
        """State–action pairs of the world never taken (pairs at unvisited cells included)."""
        return int((self.tries == 0).sum())

    @torch.no_grad()
    def intrinsic_table(self) -> np.ndarray | None:
        """r_int(s, a) for every pair, ``[n_cells, 4]``; None for an explorer without one."""
        if self.intrinsic is None:
            return None
        return self.intrinsic(torch.arange(self.world.n_cells)).numpy()

    def mean_surprise_by_cell(self) -> np.ndarray:
        return self.surprise_sum / np.maximum(self.surprise_count, 1)

    # -- checkpoints ---------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "model": self.model.state_dict(),
            "intrinsic": None if self.intrinsic is None else self.intrinsic.state_dict(),
            "values": self.values.state_dict(),
            "replay": self.replay.state_dict(),
            "rng": self.rng.bit_generator.state,
            "seen_next": {f"{s},{a}": dict(nxt) for (s, a), nxt in self.seen_next.items()},
            "visits": self.visits.copy(),
            "tries": self.tries.copy(),
            "surprise_sum": self.surprise_sum.copy(),
            "surprise_count": self.surprise_count.copy(),
            "steps": self.steps,
            "last_first_try": self.last_first_try,
            "capped_steps": self.capped_steps,
            "planning_residual": self.planning_residual,
            "options": self.options.state_dict(),
            "explorer": self.explorer.state_dict(),
            "area_surprise": (self.area_surprise_sum.copy(), self.area_surprise_count.copy()),
        }

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        if self.intrinsic is not None:
            self.intrinsic.load_state_dict(state["intrinsic"])
        self.values.load_state_dict(state["values"])
        self.replay.load_state_dict(state["replay"])
        self.rng.bit_generator.state = state["rng"]
        self.seen_next = {tuple(map(int, key.split(","))): dict(v) for key, v in state["seen_next"].items()}
        self.visits[:] = state["visits"]
        self.tries[:] = state["tries"]
        self.surprise_sum[:] = state["surprise_sum"]
        self.surprise_count[:] = state["surprise_count"]
        self.steps = int(state["steps"])
        self.last_first_try = int(state.get("last_first_try", self.steps))  # older checkpoints: from now on
        self.capped_steps = int(state.get("capped_steps", 0))
        self.planning_residual = float(state["planning_residual"])
        self.options.load_state_dict(state["options"])
        self.explorer.load_state_dict(state["explorer"], self.options)
        self.area_surprise_sum, self.area_surprise_count = (a.copy() for a in state["area_surprise"])
