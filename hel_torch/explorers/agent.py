"""The exploring agent: model learning, exploration rewards, options and exploration values.

One :class:`ExplorationAgent` per run, a member of a :class:`Population` of runs of one explorer
on one world that learn as one batched computation (the engine; a run on its own is a population
of one). What it learns from a step is the same for every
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
from hel_torch.configtools import to_flat_dict
from hel_torch.envs.world import N_ACTIONS, World
from hel_torch.explorers.bonuses import CountBonus, Ex2Bonus
from hel_torch.learning.features import make_features
from hel_torch.learning.intrinsic_reward import IntrinsicReward
from hel_torch.learning.replay import ReplayTable
from hel_torch.learning.transition_model import TransitionModel
from hel_torch.learning.value_iteration import LinearValues
from hel_torch.skills.options import (
    Frame,
    Option,
    OptionSet,
    end_terminated,
    execution_limit,
    expected_steps,
    next_primitive,
    pop_terminated,
    route_rewards,
    update_together,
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
            self.stack.append(self.frame(agent, choice, cell, outermost=True))
        return next_primitive(self.stack, cell, agent.options.options, lambda option, at: self.frame(agent, option, at))

    @staticmethod
    def frame(agent: ExplorationAgent, option: Option, cell: int, outermost: bool = False) -> Frame:
        """A frame for ``option`` started at ``cell``: the execution's own cap (``options.overrun``) if it is
        the outermost, and the steps at which it re-plans (``options.replan_overrun``, ``replan_again``),
        all in units of the steps its value expects from ``cell``; an inner one without
        ``options.replan_inner`` runs on its caller's re-plans alone."""
        oc = agent.config.options
        if not (outermost or oc.replan_inner):
            return Frame(option)
        expected = expected_steps(option, cell, agent.config.planning.gamma)
        return Frame(
            option,
            limit=execution_limit(expected, oc.overrun, oc.overrun_min) if outermost else math.inf,
            replan_at=execution_limit(expected, oc.replan_overrun, oc.overrun_min),
            replan_every=execution_limit(expected, oc.replan_again, oc.overrun_min),
        )

    def after_step(self, agent: ExplorationAgent, next_cell: int) -> None:
        ended = pop_terminated(self.stack, next_cell, agent.config.options.max_steps)
        overran = [frame for frame in self.stack if frame.steps >= frame.replan_at]
        if overran:
            # Far longer than its value expects: re-plan what runs on the replay of the steps it took, and again
            # after each options.replan_again x the steps it expects (a re-plan on the first steps of a cycle can keep
            # it, or mend it and leave the next); without, each time it has run twice as long. Each frame counts
            # its own steps: an inner option that cycles overruns its own length long before its caller's.
            for frame in overran:
                frame.replan_at = frame.steps + frame.replan_every if frame.replan_every < math.inf else 2 * frame.steps
            agent.replan([frame.option for frame in self.stack])
            ended += end_terminated(self.stack, next_cell)
        capped = 0  # the steps of the outermost execution the cap stopped (it holds the inner ones')
        for frame in ended:
            stats = frame.option.stats
            stats.executions += 1
            stats.steps += frame.steps
            stats.successes += int(next_cell == frame.option.goal)
            if not frame.option.terminates(next_cell):
                stats.capped_steps += frame.steps
                capped = frame.steps
        agent.capped_steps += capped

    def state_dict(self) -> dict:
        return {"stack": [(f.option.name, f.steps, f.limit, f.replan_at, f.replan_every) for f in self.stack]}

    def load_state_dict(self, state: dict, options: OptionSet) -> None:
        # (name, steps) entries come from checkpoints written before options.overrun: no limit of their own;
        # (name, steps, limit) from before options.replan_overrun: no re-plan; (..., replan_at) from before
        # options.replan_again: re-plans at twice the steps
        self.stack = [Frame(options.options[name], *rest) for name, *rest in state["stack"]]


class GreedyExplorer(RandomExplorer):
    """Greedy under Q_int over primitives and available options (Alg. 2 line 2)."""

    plans = True

    def __init__(self, reward: str, uses_options: bool) -> None:
        super().__init__()
        self.reward, self.uses_options = reward, uses_options

    def greedy(self, agent: ExplorationAgent, cell: int, options: list[Option]) -> int | Option:
        if agent.config.planning.stall_frontier and agent.stalled:
            # Stuck (planning.stall_frontier): the way to the nearest untried pair, where one is known.
            q_frontier = agent.frontier_q(cell)
            if q_frontier.max() > 0:
                noise = TIE_BREAK_NOISE * agent.rng.random(N_ACTIONS)
                return int(np.argmax(q_frontier.numpy() + noise))
        q = agent.q_at(cell).tolist()
        if options:
            q += agent.option_values_at(cell, options)
        best = int(np.argmax(np.array(q) + TIE_BREAK_NOISE * agent.rng.random(len(q))))
        return best if best < N_ACTIONS else options[best - N_ACTIONS]

    def decide(self, agent: ExplorationAgent, cell: int) -> int | Option:
        return self.greedy(agent, cell, agent.greedy_options(cell))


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
    steps; a trip to the least known area is then what the hierarchy is for. One trip to each area
    per ``stall_steps`` steps of being stuck, though: with every area a candidate at every decision,
    two areas with a few untried pairs each sent the robot back and forth between them for 11,600
    steps (household 10x10 seed 84, a room never visited), each trip over before the greedy plan
    could try what was left there. Nor, finally, is one whose goal area is known (its surprise at
    most ``options.known_below``).
    """

    def __init__(self, reward: str = "surprise") -> None:
        super().__init__(reward=reward, uses_options=True)
        self.measured: dict[str, float] = {}  # option -> its goal area's surprise when its last override trip ended
        self.sent: str | None = None  # the option the override launched, while it runs
        # The options the override sent while the plan was stuck, in the current stall period (its first step
        # without a pair tried for the first time, and which stall_steps-long stretch of it).
        self.stall_period: tuple[int, int] = (-1, -1)
        self.stall_sent: set[str] = set()

    def decide(self, agent: ExplorationAgent, cell: int) -> int | Option:
        options = agent.available_options(cell)
        choice = self.greedy(agent, cell, agent.greedy_options(cell))
        # An option whose goal lies in the robot's own area shows nothing new: not a candidate.
        here = set(agent.population.area(cell).tolist())
        candidates = [o for o in options if o.goal not in here]
        if not candidates:
            return choice
        current = cell if isinstance(choice, int) else choice.goal
        surprise = agent.area_surprise([current] + [o.goal for o in candidates])
        # Not again to an area a trip has measured, unless it has become more surprising since, or the
        # greedy plan is stuck (no pair tried for the first time in options.stall_steps steps): then once
        # more to each area every options.stall_steps steps.
        stall = agent.config.options.stall_steps
        stalled = agent.stalled
        if stalled:
            period = (agent.last_first_try, (agent.steps - agent.last_first_try) // stall)
            if self.stall_period != period:
                self.stall_period, self.stall_sent = period, set()
            fresh = [i for i, o in enumerate(candidates) if o.name not in self.stall_sent]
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
        if stalled:
            self.stall_sent.add(self.sent)
        return candidates[best]

    def after_step(self, agent: ExplorationAgent, next_cell: int) -> None:
        super().after_step(agent, next_cell)
        if agent.steps % agent.config.planning.every == 0 and agent.config.options.area_measure in ("kl", "surprise"):
            agent.refresh_area_surprise()
        if self.sent is not None and not self.stack:  # the override's trip is over: its area is measured
            self.measured[self.sent] = float(agent.area_surprise([agent.options.options[self.sent].goal])[0])
            self.sent = None

    def state_dict(self) -> dict:
        stall = {"stall_period": self.stall_period, "stall_sent": sorted(self.stall_sent)}
        return {**super().state_dict(), "measured": dict(self.measured), "sent": self.sent, **stall}

    def load_state_dict(self, state: dict, options: OptionSet) -> None:
        super().load_state_dict(state, options)
        self.measured, self.sent = dict(state.get("measured", {})), state.get("sent")
        # Checkpoints from before the once-per-period rule have no stall period yet.
        self.stall_period = tuple(state.get("stall_period", (-1, -1)))
        self.stall_sent = set(state.get("stall_sent", []))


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


def explore_q(rewards: torch.Tensor, next_values, tries: np.ndarray, config: TrainConfig):
    """Q_int(s, a) = r_int(s, a) + γ [n/(n+κ) E_P[V(s')|s, a] + κ/(n+κ) V_opt] over primitives at a
    batch of cells, as a function of V_all (``next_values``: the model's, read once; ``tries``: n of
    each pair, ``[B, 4]``); κ = ``planning.trust_visits``, V_opt = initial / (1 − γ) (θ_int^0), or
    r_int(s, a) / (1 − γ) with ``planning.doubt_value=reward``."""
    p = config.planning
    trust = visit_trust(tries, p.trust_visits)
    optimism = config.intrinsic.initial if p.doubt_value == "initial" else rewards
    unknown = (1.0 - trust) * optimism / (1.0 - p.gamma)
    return lambda v_all: rewards + p.gamma * (trust * next_values(v_all) + unknown)


class ExplorationAgent:
    """One run's agent: member ``index`` of a :class:`Population` (a run on its own is a population
    of one, which ``ExplorationAgent(config, world)`` builds). Its model, exploration reward, values
    and counts are its rows of the population's tables (views: what the population learns, the
    member reads); its replay, generator, options and explorer are its own. It decides here, one
    run at a time; it learns through :meth:`Population.observe`, all members in one step."""

    def __init__(self, config: TrainConfig, world: World, population: Population | None = None, index: int = 0):
        if population is None:  # a run on its own: a population of one
            population = Population([config], world, members=[self])
            return
        self.population, self.index = population, index
        self.config = config
        self.world = world
        n = world.n_cells
        self.features = population.features
        self.model = population.model.member(index)
        self.replay = population.replay.member(index)
        self.explorer = EXPLORERS[config.agent]()
        self.uses_options = self.explorer.uses_options
        self.intrinsic = population.member_reward(self, index)
        self.values = population.values.member(index, self.features)
        self.frontier = population.frontier.member(index, self.features)  # V_f (planning.stall_frontier)
        self.frontier_fallback = population.frontier_fallback[index]
        self.rng = np.random.default_rng(config.seed + 2)
        self.visits = population.visits[index]
        self.tries = population.tries[index]  # how often each pair was taken
        self.surprise_sum = population.surprise_sum[index]
        self.surprise_count = population.surprise_count[index]
        self.steps = 0
        self.last_first_try = 0  # the last step at which a pair was tried for the first time
        self.capped_steps = 0  # environment steps spent in option executions stopped by a cap
        self.replans = 0  # executions whose options were re-planned as they overran (options.replan_overrun)
        self.planning_residual = float("nan")  # largest |TD error| of the last value-iteration sweep
        # What Population.act computed for this step's decision at ``cell``, for all deciding members at once:
        # Q_int over primitives ("q"), of each available option ("options") and Q_f ("frontier", when stuck).
        self._now: dict[str, object] = {}
        self.options = OptionSet.from_config(world, config.options, config.planning.gamma, config.model.features)
        # Per-cell sums and counts of the surprise of a replay sample, refreshed every K steps:
        # what "the area the model knows worst" is measured on (Alg. 2 line 4).
        self.area_surprise_sum = np.zeros(n)
        self.area_surprise_count = np.zeros(n)
        self.unknown_surprise = math.log(n)  # an area with no replayed transition: the untrained model's

    @property
    def stalled(self) -> bool:
        """Stuck: ``options.stall_steps`` steps without a pair tried for the first time (0: never)."""
        stall = self.config.options.stall_steps
        return bool(stall) and self.steps - self.last_first_try >= stall

    def this_step(self, what: str, cell: int):
        """What :meth:`Population.act` computed for this step's decision at ``cell`` (None if nothing)."""
        return self._now.get(what) if self._now.get("cell") == cell else None

    def frontier_q(self, cell: int) -> torch.Tensor:
        """Q_f(s, a) of the frontier plan at one cell, ``[4]`` (:meth:`Population.frontier_q`)."""
        now = self.this_step("frontier", cell)
        if now is not None:
            return now
        return self.population.frontier_q(torch.tensor([self.index * self.world.n_cells + cell]))[0]

    @property
    def seen_next(self) -> dict[tuple[int, int], dict[int, int]]:
        """How often each next state followed each pair (a copy): its keys are the "seen" states of
        Eq. 10's m(s, a); its frequencies are the empirical Q̂ that the area KL of Alg. 2 line 4 uses."""
        return self.population.seen_by_pair(self.index)

    # -- acting --------------------------------------------------------------------------------
    def q_values(self, cells: torch.Tensor) -> torch.Tensor:
        """Q_int(s, a) = r_int(s, a) + γ E_P[V(s')|s, a] over primitives: ``[B, 4]`` (:func:`explore_q`;
        computed by the population, which does it for all deciding members at once in :meth:`Population.act`)."""
        now = self.this_step("q", int(cells[0])) if len(cells) == 1 else None
        if now is not None:
            return now[None]
        population = self.population
        return population.primitive_q(cells + self.index * self.world.n_cells)(population.values.all_values())

    def q_at(self, cell: int) -> torch.Tensor:
        """:meth:`q_values` at one cell: ``[4]``."""
        now = self.this_step("q", cell)
        return self.q_values(torch.tensor([cell]))[0] if now is None else now

    def option_values_at(self, cell: int, options: list[Option]) -> list[float]:
        """Q_int(cell, o) of each of ``options`` (available at ``cell``), as :meth:`Population.act`
        computes them for all deciding members at once."""
        values = self.this_step("options", cell)
        if values is None:
            values = self.population.option_values_now([self.index], np.array([cell]))[0]
        return [values[o.name] for o in options]

    def state_rewards(self) -> torch.Tensor:
        """r_o(s) for every cell: r_int(s, ·) averaged over actions, ``[n_cells]``."""
        return self.intrinsic.every_pair().mean(1)

    def replan(self, options: list[Option]) -> None:
        """Re-plan ``options`` (their policies, then their models) on the current replay, between the
        updates every T steps: what an execution that overran does (``options.replan_overrun``)."""
        self.replans += 1
        self.population.update_options([self.index], [{o.name for o in options}])

    def available_options(self, cell: int) -> list[Option]:
        return self.options.available(cell) if self.uses_options else []

    @property
    def weighs_options(self) -> bool:
        """Whether its greedy choice and exploration plan weigh options beside the primitives
        (``options.in_greedy``; without, the override alone launches options)."""
        return self.uses_options and self.config.options.in_greedy

    def greedy_options(self, cell: int) -> list[Option]:
        """The options the greedy choice weighs at ``cell`` (:attr:`weighs_options`)."""
        return self.available_options(cell) if self.weighs_options else []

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
        areas = [self.population.area(cell) for cell in cells]
        near, starts = np.concatenate(areas), np.cumsum([0] + [len(area) for area in areas[:-1]])

        def area_sums(at_near: np.ndarray) -> np.ndarray:
            """Each area's sum of per-cell values given at its cells (``near``, the areas one after another)."""
            return np.add.reduceat(at_near, starts)

        if measure == "untried":  # counted at the areas' cells only, not the world's
            return area_sums((self.tries[near] == 0).sum(1)) / (N_ACTIONS * np.array([len(area) for area in areas]))
        if measure == "reward":
            return area_sums(self.state_rewards().double().numpy()[near]) / np.array([len(area) for area in areas])
        unvisited = self.visits[near] == 0
        count = area_sums(self.area_surprise_count[near] + unvisited)
        total = area_sums(self.area_surprise_sum[near] + unvisited * self.unknown_surprise)
        return np.where(count > 0, total / np.maximum(count, 1), self.unknown_surprise)

    def act(self, cell: int) -> int:
        return self.explorer.act(self, cell)

    def start(self, cell: int) -> None:
        """The robot is at ``cell`` before the first step."""
        self.visits[cell] += 1

    # -- learning (through the population) -----------------------------------------------------
    def observe(self, cell: int, action: int, next_cell: int) -> float:
        """Learn from one real transition (a population of one); returns its surprise −log P(s'|s, a)
        under the model before it learned from it (SPEC item 2)."""
        self._alone("observe")
        return float(self.population.observe(np.array([cell]), np.array([action]), np.array([next_cell]))[0])

    def _alone(self, what: str) -> None:
        if len(self.population.members) != 1:
            raise RuntimeError(
                f"ExplorationAgent.{what}: one of {len(self.population.members)} members; use Population.{what}"
            )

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
            surprise += np.log(
                self.population.seen_frequency(self.index, cells.numpy(), actions.numpy(), next_cells.numpy())
            )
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
        return self.intrinsic.every_pair().numpy()

    def mean_surprise_by_cell(self) -> np.ndarray:
        return self.surprise_sum / np.maximum(self.surprise_count, 1)

    # -- checkpoints ---------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            # Its rows of the population's tables are views: torch.save would write the whole tables.
            "model": _own(self.model.state_dict()),
            "intrinsic": None if self.intrinsic is None else _own(self.intrinsic.state_dict()),
            "values": _own(self.values.state_dict()),
            "frontier": _own(self.frontier.state_dict()),
            "frontier_fallback": np.flatnonzero(self.frontier_fallback),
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
            "replans": self.replans,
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
        if "frontier" in state:  # older checkpoints: V_f = 0 until the next plan
            self.frontier.load_state_dict(state["frontier"])
        self.frontier_fallback[:] = False  # older checkpoints: none
        self.frontier_fallback.reshape(-1)[state.get("frontier_fallback", [])] = True
        self.replay.load_state_dict(state["replay"])
        self.rng.bit_generator.state = state["rng"]
        seen = {tuple(map(int, key.split(","))): dict(v) for key, v in state["seen_next"].items()}
        self.population.load_seen(self.index, seen)
        self.visits[:] = state["visits"]
        self.tries[:] = state["tries"]
        self.surprise_sum[:] = state["surprise_sum"]
        self.surprise_count[:] = state["surprise_count"]
        self.steps = int(state["steps"])
        self.last_first_try = int(state.get("last_first_try", self.steps))  # older checkpoints: from now on
        self.capped_steps = int(state.get("capped_steps", 0))
        self.replans = int(state.get("replans", 0))
        self.planning_residual = float(state["planning_residual"])
        self.options.load_state_dict(state["options"])
        self.explorer.load_state_dict(state["explorer"], self.options)
        self.area_surprise_sum, self.area_surprise_count = (a.copy() for a in state["area_surprise"])


class Population:
    """B runs of one explorer on one world (their configs differ in ``seed`` and ``run`` only),
    stepped together: the engine of every run (issue 14; a single ``hel-train`` run is B = 1).

    What every member learns from a step is one batched computation over the members: the model
    update on B minibatches, the counts of seen next states, Eq. 10's masses and the r_int update
    (or the count bonus), the counts of visits and tries, and every K steps the value iteration of
    all members over all their replayed states. Tables are indexed by global cells b · n_cells + s
    (:mod:`hel_torch.learning.transition_model`), so each member's rows see only its own samples
    and its numbers are those of a run on its own. What is left per member: drawing its replay
    minibatch (its own generator), its decisions and option executions, and its options' discovery
    and updates (every T steps). The members take the same step count, so they re-plan together.
    """

    def __init__(self, configs: list[TrainConfig], world: World, members: list[ExplorationAgent] | None = None):
        if not configs:
            raise ValueError("a population needs at least one run config")
        _check_same_method(configs)
        config = configs[0]
        self.config, self.world = config, world
        b, n = len(configs), world.n_cells
        self.features = make_features(config.model.features, world)
        self.model = TransitionModel(self.features, n, N_ACTIONS, config.model.lr, config.model.prob_floor, members=b)
        p = config.planning
        optimistic = config.intrinsic.initial / (1.0 - p.gamma) if p.optimistic else 0.0
        self.values = LinearValues(self.features, initial_value=optimistic, members=b)
        # V_f of the frontier plan (planning.stall_frontier): γ^(steps) to the nearest untried pair.
        self.frontier = LinearValues(self.features, initial_value=0.0, members=b)
        # The pairs a stuck member's frontier plan walks to where it can reach none of its targets
        # (planning.stall_unreachable), set at its plans.
        self.frontier_fallback = np.zeros((b, n, N_ACTIONS), dtype=bool)
        self.visits = np.zeros((b, n), dtype=np.int64)
        self.tries = np.zeros((b, n, N_ACTIONS), dtype=np.int64)
        self.replay = ReplayTable(config.replay.capacity, [c.seed + 1 for c in configs])  # every member's replay
        self.surprise_sum = np.zeros((b, n))  # each member's surprise summed by cell it left, and how often
        self.surprise_count = np.zeros((b, n), dtype=np.int64)
        self.is_subgoal = np.zeros(n, dtype=bool)  # where an option may be discovered
        self.is_subgoal[list(world.subgoals.values())] = True
        # The distinct next states seen from each global pair (g·A + a), −1 padded, and how often each.
        self.seen_cells = np.full((b * n * N_ACTIONS, 4), -1, dtype=np.int64)
        self.seen_counts = np.zeros((b * n * N_ACTIONS, 4), dtype=np.int64)
        self.reward = self._exploration_reward(EXPLORERS[config.agent]().reward, b)
        self._areas: dict[tuple, np.ndarray] = {}  # (cell, radius, rooms) -> its area (:meth:`area`)
        if members is None:
            members = [ExplorationAgent.__new__(ExplorationAgent) for _ in configs]
        self.members = members
        for index, (member, member_config) in enumerate(zip(members, configs)):
            ExplorationAgent.__init__(member, member_config, world, self, index)
        self.explorer_plans = members[0].explorer.plans

    def _exploration_reward(self, kind: str | None, b: int) -> IntrinsicReward | CountBonus | None:
        """The population's table of r_int(s, a) (Eqs. 9–11) or of the count bonus; EX2's bonus is
        each member's own (its discriminator learns from the member's replay): None here."""
        n = self.world.n_cells
        if kind == "surprise":
            ic = self.config.intrinsic
            return IntrinsicReward(
                self.features, N_ACTIONS, ic.initial, ic.alpha, ic.threshold, ic.shrink, ic.floor, ic.decay,
                members=b, rule=ic.rule,
            )  # fmt: skip
        if kind == "count":
            return CountBonus(b * n, N_ACTIONS, self.config.count.beta)
        return None

    def member_reward(self, member: ExplorationAgent, index: int) -> IntrinsicReward | CountBonus | Ex2Bonus | None:
        """What r_int(s, a) is for member ``index``: its rows of the population's table, or its own EX2 bonus."""
        n = self.world.n_cells
        if isinstance(self.reward, IntrinsicReward):
            return self.reward.member(index, self.features)
        if isinstance(self.reward, CountBonus):
            return self.reward.member(index, n)
        if member.explorer.reward == "ex2":
            e, config = self.config.ex2, member.config
            return Ex2Bonus(
                self.features, n, N_ACTIONS, member.replay, config.seed + 3,
                e.hidden, e.lr, e.batch_size, e.updates, e.every, e.exemplars, e.window, config.intrinsic.floor,
            )  # fmt: skip
        return None

    def __len__(self) -> int:
        return len(self.members)

    def area(self, cell: int) -> np.ndarray:
        """The area of Alg. 2 line 4 around ``cell``, sorted: the cells within ``options.area_radius``
        steps (Manhattan), with ``options.area_rooms`` only those of the rooms of ``cell`` (its room, or
        the two a doorway joins) and those rooms' doorways. Computed once per cell, for every member."""
        key = (cell, self.config.options.area_radius, self.config.options.area_rooms)
        near = self._areas.get(key)
        if near is None:
            world, rc = self.world, self.world.cell_rc
            within = np.abs(rc - rc[cell]).sum(1) <= self.config.options.area_radius
            if self.config.options.area_rooms and world.n_rooms > 1:
                doors = {world.subgoals[name]: rooms for name, rooms in world.doors.items()}
                rooms = set(doors.get(cell, ())) | {world.room(cell)} - {0}
                inside = np.isin(world.cell_room, sorted(rooms))
                inside[[door for door, joins in doors.items() if rooms & set(joins)]] = True
                within &= inside
            near = self._areas[key] = np.flatnonzero(within)
        return near

    # -- acting --------------------------------------------------------------------------------
    def start(self, cells: np.ndarray) -> None:
        for member, cell in zip(self.members, cells.tolist()):
            member.start(cell)

    def act(self, cells: np.ndarray) -> np.ndarray:
        """Each member's action at its cell: ``[B]``. Q_int at the cells of the members that decide
        now (greedy ones with no option running) is computed for all of them at once."""
        deciding = [b for b, m in enumerate(self.members) if m.explorer.plans and not m.explorer.stack]
        if deciding:
            self._prepare_decisions(deciding, cells)
            if self.config.planning.decision_backup:
                self._back_up_decision_cells(deciding, cells)
        actions = np.array([member.act(cell) for member, cell in zip(self.members, cells.tolist())], dtype=np.int64)
        for b in deciding:
            self.members[b]._now = {}
        return actions

    def _prepare_decisions(self, deciding: list[int], cells: np.ndarray) -> None:
        """What the deciding members' explorers read at their cells (:meth:`ExplorationAgent.this_step`),
        for all of them at once: Q_int over primitives and options, and Q_f where the member is stuck
        (planning.stall_frontier)."""
        n = self.world.n_cells
        members = [self.members[b] for b in deciding]
        at = cells[deciding] + np.array(deciding) * n
        q = self.primitive_q(torch.from_numpy(at))(self.values.all_values())
        for row, (member, cell) in enumerate(zip(members, cells[deciding].tolist())):
            member._now = {"cell": cell, "q": q[row]}
        with_options = [b for b in deciding if self.members[b].weighs_options]
        for b, values in zip(with_options, self.option_values_now(with_options, cells[with_options])):
            self.members[b]._now["options"] = values
        if self.config.planning.stall_frontier:
            stuck = [row for row, member in enumerate(members) if member.stalled]
            if stuck:
                frontier = self.frontier_q(torch.from_numpy(at[stuck]))
                for row, q_f in zip(stuck, frontier):
                    members[row]._now["frontier"] = q_f

    def _back_up_decision_cells(self, deciding: list[int], cells: np.ndarray) -> None:
        """``planning.decision_backup`` (real-time DP between the plans): V(s) of each deciding member's
        cell becomes the best of the Q_int its decision reads there (:meth:`_prepare_decisions`: of the
        rewards and tries of now, primitives and the options it weighs), so a pair the last plan valued
        loses its pull as it is tried. The decision itself reads the Q computed before the backup."""
        best = torch.tensor(
            [
                max(float(now["q"].max()), max(now.get("options", {}).values(), default=-math.inf))
                for now in (self.members[b]._now for b in deciding)
            ]
        )
        at = torch.from_numpy(cells[deciding] + np.array(deciding) * self.world.n_cells)
        self.values.theta.sgd_step(at, (self.values(at) - best)[:, None], self.config.planning.lr, distinct=True)

    def pair_rewards(self) -> torch.Tensor:
        """r(s, a) of every member at every pair: ``[B, n_cells, 4]`` (one read of the population's table;
        EX2's bonus is each member's own)."""
        n = self.world.n_cells
        if self.reward is not None:
            return self.reward.every_pair().view(-1, n, N_ACTIONS)
        return torch.stack(
            [m.intrinsic.every_pair() if m.intrinsic is not None else torch.zeros(n, N_ACTIONS) for m in self.members]
        )

    def state_rewards(self) -> torch.Tensor:
        """r_o(s) of every member at every cell, r_int(s, ·) averaged over actions: ``[B, n_cells]``."""
        return self.pair_rewards().mean(2)

    def option_values_now(self, members: list[int], cells: np.ndarray) -> list[dict[str, float]]:
        """Q_int(s, o) = r_oᵀ U^o φ(s) + (P^o φ(s))ᵀ θ_int (SPEC item 5) of every option available at member
        b's cell, for each of ``members`` ({option name: value}): one sum per (member, option) over its
        local cells, all of them in one product with every member's r_o and V (what each reads of its
        options there: :meth:`OptionSet.rows_at`)."""
        n = self.world.n_cells
        rows = [self.members[b].options.rows_at(cell) for b, cell in zip(members, cells.tolist())]
        sizes = np.concatenate([r.sizes for r in rows] or [np.zeros(0, dtype=np.int64)])
        if not len(sizes):
            return [{} for _ in members]
        offset = np.repeat(np.asarray(members) * n, [len(r.cells) for r in rows])  # member b's cells: b·n + s
        at = torch.from_numpy(np.concatenate([r.cells for r in rows]) + offset)
        u_rows = torch.from_numpy(np.concatenate([r.u for r in rows]))
        p_rows = torch.from_numpy(np.concatenate([r.p for r in rows]))
        if self.config.options.route_reward == "mean":
            rewards = self.state_rewards().flatten()[at]
        else:
            route = np.concatenate([r.route_pairs for r in rows])
            route = torch.from_numpy(np.where(route >= 0, route + offset * N_ACTIONS, -1))
            rewards = route_rewards(route, at, self.pair_rewards())
        terms = u_rows * rewards + p_rows * self.values.all_values()[at]
        slot = torch.repeat_interleave(torch.arange(len(sizes)), torch.from_numpy(sizes))
        values = iter(torch.zeros(len(sizes)).index_add_(0, slot, terms).tolist())
        return [{option.name: next(values) for option in r.options} for r in rows]

    def _option_map(self, per_member: list[torch.Tensor]) -> tuple[torch.Tensor, ...] | None:
        """Q_int(s, o) = r_oᵀ U^o φ(s) + (P^o φ(s))ᵀ θ_int of every member's options at every state of
        the plan where they are available (``per_member[b]``: member b's replayed cells; the plan's
        rows are them in member order), as a linear map of V_all: the rows of its (state, option)
        slots, the constant part r_oᵀ U^o φ(s) of each, and P^o φ(s)'s entries at the cells where
        the option can end as (slot, global cell, weight). Built once a plan, applied every sweep
        (:meth:`plan`); None without options."""
        if not self.members[0].weighs_options:  # the members are runs of one explorer
            return None
        n, r_pairs = self.world.n_cells, self.pair_rewards()
        r_o, by_route = r_pairs.mean(2), self.config.options.route_reward == "policy"
        rows, constant, entries = [], [], []
        start = slots = 0
        for b, (member, states) in enumerate(zip(self.members, per_member)):
            states = states.numpy()
            for option in member.options:
                at = np.flatnonzero(option.available_at(states))
                if not len(at):
                    continue
                local = torch.from_numpy(option.local[states[at]])
                around = torch.from_numpy(option.cells)
                rows.append(torch.from_numpy(start + at))
                u_table, p_table = option.u_table(), option.p_table()
                rewards = option.route_rewards(r_pairs[b]) if by_route else r_o[b, around]
                constant.append((u_table @ rewards)[local])
                # P^o φ(s) is 0 wherever the option cannot end (most of L^o): only those columns.
                ends = torch.from_numpy(np.flatnonzero((p_table.numpy() != 0).any(0)))
                weight = p_table[:, ends][local]  # [R, E]
                slot = torch.arange(slots, slots + len(at))[:, None].expand_as(weight)
                entries.append((slot.flatten(), (b * n + around[ends]).repeat(len(at)), weight.flatten()))
                slots += len(at)
            start += len(states)
        if not rows:
            return None
        slot, cell, weight = (torch.cat(parts) for parts in zip(*entries))
        return torch.cat(rows), torch.cat(constant), slot, cell, weight

    def primitive_q(self, cells: torch.Tensor, dense: bool = True):
        """:func:`explore_q` at global cells (every member's own r_int, model and counts), as a
        function of every member's values V_all (:meth:`LinearValues.all_values`). ``dense``: P's rows
        times V (decisions, a cell per member) or P's support (planning, every replayed state); either
        way the same for any number of members (:meth:`TransitionModel.next_values`)."""
        n = self.world.n_cells
        if self.reward is not None:
            rewards = self.reward(cells)
        else:  # each member's own (EX2)
            member = torch.div(cells, n, rounding_mode="floor")
            rewards = torch.empty(len(cells), N_ACTIONS)
            for b in torch.unique(member).tolist():
                mine = member == b
                rewards[mine] = self.members[b].intrinsic(cells[mine] - b * n)
        tries = self.tries.reshape(-1, N_ACTIONS)[cells.numpy()]
        return explore_q(rewards, self.model.next_values(cells, dense=dense), tries, self.config)

    # -- learning ------------------------------------------------------------------------------
    def observe(self, cells: np.ndarray, actions: np.ndarray, next_cells: np.ndarray) -> np.ndarray:
        """Every member learns from its real transition (s_b, a_b, s'_b); returns each one's surprise
        −log P(s'|s, a) under its model before it learned from it (SPEC item 2): ``[B]``."""
        n, batch = self.world.n_cells, self.config.model.batch_size
        rows = np.arange(len(self.members))
        offset = rows * n
        self.replay.add(cells, actions, next_cells)
        # Alg. 1 line 4 learns "with current experience": the new transition plus replayed ones.
        drawn = self.replay.sample_with_newest(batch)  # [3, B, batch]
        drawn[0] += offset[:, None]  # global cells
        log_likelihood = self.model.learn(*torch.from_numpy(drawn.reshape(3, -1)))
        surprise = -log_likelihood.view(len(self.members), batch)[:, 0].double().numpy()  # the new transitions'
        cells_g = cells + offset  # global cells
        pairs = cells_g * N_ACTIONS + actions
        self._see(pairs, next_cells)
        if isinstance(self.reward, IntrinsicReward):
            seen = self.seen_cells[pairs]
            log_m = np.zeros(len(pairs))
            if self.reward.needs_masses:
                at = torch.from_numpy(cells_g), torch.from_numpy(actions)
                log_m = self.model.log_masses(*at, torch.from_numpy(seen)).double().numpy()
            visits = self.tries[rows, cells, actions] + 1  # this visit included
            self.reward.update_many(cells_g, actions, log_m, visits, (seen >= 0).sum(1))
        elif isinstance(self.reward, CountBonus):
            self.reward.observe_many(cells_g, actions, next_cells)
        self.visits[rows, next_cells] += 1
        self.tries[rows, cells, actions] += 1
        first_try = self.tries[rows, cells, actions] == 1
        self.surprise_sum[rows, cells] += surprise
        self.surprise_count[rows, cells] += 1
        at_subgoal = self.is_subgoal[next_cells]
        for member, cell, action, next_cell, first, subgoal in zip(
            self.members, cells.tolist(), actions.tolist(), next_cells.tolist(), first_try.tolist(), at_subgoal.tolist()
        ):
            if isinstance(member.intrinsic, Ex2Bonus):
                member.intrinsic.observe(cell, action, next_cell)
            member.steps += 1
            if first:
                member.last_first_try = member.steps
                member.frontier.theta.rows.zero_()  # no longer stuck: V_f is planned afresh at the next stall
                member.frontier_fallback[:] = False
            if member.uses_options and subgoal:
                member.options.discover(next_cell)
        # The members take the same steps, so they update their options together (Alg. 1 lines 14–16).
        if self.members[0].uses_options and self.members[0].steps % self.config.options.every == 0:
            self.update_options()
        for member, next_cell in zip(self.members, next_cells.tolist()):
            member.explorer.after_step(member, next_cell)
        if self.explorer_plans and self.members[0].steps % self.config.planning.every == 0:
            self.plan(next_cells)
        return surprise

    def update_options(self, members: list[int] | None = None, only: list[set[str]] | None = None) -> None:
        """Every member's options (or those of ``members``, each only the options named in its entry
        of ``only``) plan their policies and learn their models on its own data, as one batched
        computation over the members (:func:`~hel_torch.skills.options.update_together`)."""
        chosen = [self.members[b] for b in (range(len(self.members)) if members is None else members)]
        update_together(
            [m.options for m in chosen], [m.model for m in chosen], [m.tries for m in chosen],
            [m.replay.transitions() for m in chosen], only,
        )  # fmt: skip

    def _see(self, pairs: np.ndarray, next_cells: np.ndarray) -> None:
        """Count s' as seen from each (distinct) global pair."""
        rows = self.seen_cells[pairs]
        match = rows == next_cells[:, None]
        known = match.any(1)
        if not (known | (rows < 0).any(1)).all():  # a pair with more distinct next states than slots
            self._widen(2 * self.seen_cells.shape[1])
            return self._see(pairs, next_cells)
        slot = np.where(known, match.argmax(1), (rows < 0).argmax(1))
        self.seen_cells[pairs, slot] = next_cells
        self.seen_counts[pairs, slot] += 1

    def _widen(self, width: int) -> None:
        extra = ((0, 0), (0, max(width - self.seen_cells.shape[1], 0)))
        self.seen_cells = np.pad(self.seen_cells, extra, constant_values=-1)
        self.seen_counts = np.pad(self.seen_counts, extra)

    def count_seen(self, index: int, cells: np.ndarray, actions: np.ndarray, next_cells: np.ndarray) -> None:
        """Count each s' as seen from (s, a) by member ``index`` (what :meth:`observe` does for every member)."""
        for pair, next_cell in zip(
            ((index * self.world.n_cells + cells) * N_ACTIONS + actions).tolist(), next_cells.tolist()
        ):
            self._see(np.array([pair]), np.array([next_cell]))

    def seen_frequency(self, index: int, cells: np.ndarray, actions: np.ndarray, next_cells: np.ndarray) -> np.ndarray:
        """Q̂(s'|s, a) of member ``index``'s experience for a batch of transitions it has seen."""
        pairs = (index * self.world.n_cells + cells) * N_ACTIONS + actions
        counts = self.seen_counts[pairs]
        return (counts * (self.seen_cells[pairs] == next_cells[:, None])).sum(1) / counts.sum(1)

    def _member_pairs(self, index: int) -> slice:
        size = self.world.n_cells * N_ACTIONS
        return slice(index * size, (index + 1) * size)

    def seen_by_pair(self, index: int) -> dict[tuple[int, int], dict[int, int]]:
        """Member ``index``'s seen next states: {(s, a): {s': count}}, in the order first seen."""
        cells, counts = self.seen_cells[self._member_pairs(index)], self.seen_counts[self._member_pairs(index)]
        out = {}
        for pair in np.flatnonzero(cells[:, 0] >= 0).tolist():
            known = cells[pair] >= 0
            out[divmod(pair, N_ACTIONS)] = dict(zip(cells[pair][known].tolist(), counts[pair][known].tolist()))
        return out

    def load_seen(self, index: int, seen: dict[tuple[int, int], dict[int, int]]) -> None:
        """Member ``index``'s seen next states from :meth:`seen_by_pair`'s form (a checkpoint)."""
        rows = self._member_pairs(index)
        self.seen_cells[rows], self.seen_counts[rows] = -1, 0
        self._widen(max(map(len, seen.values()), default=0))
        for (s, a), nexts in seen.items():
            pair = rows.start + s * N_ACTIONS + a
            self.seen_cells[pair, : len(nexts)] = list(nexts)
            self.seen_counts[pair, : len(nexts)] = list(nexts.values())

    @torch.no_grad()
    def plan(self, cells: np.ndarray) -> None:
        """Update every member's exploration policy by gradient value iteration over its replayed
        states, over primitives and (for explorers with options) the learned options available at
        each state: one Jacobi sweep over all members' states at once (Alg. 2 lines 11–18), every
        member's options as one linear map of the values (:meth:`_option_map`). ``cells``: where each
        member's robot is (the frontier plan's start, :meth:`plan_frontier`)."""
        p, n = self.config.planning, self.world.n_cells
        per_member = [member.replay.states() for member in self.members]
        states = torch.cat([s + b * n for b, s in enumerate(per_member)])  # global cells
        member_of = torch.repeat_interleave(torch.arange(len(self.members)), torch.tensor([len(s) for s in per_member]))
        primitive = self.primitive_q(states, dense=False)
        options = self._option_map(per_member)

        def q_of_values(v_all: torch.Tensor) -> torch.Tensor:
            q = primitive(v_all)
            if options is None:
                return q
            rows, constant, slot, cell, weight = options
            q_options = constant.index_add(0, slot, weight * v_all[cell])  # Q_int(s, o) of every slot
            best = torch.full((len(states),), -torch.inf).scatter_reduce_(0, rows, q_options, "amax")
            return torch.cat([q, best[:, None]], 1)  # the sweep's target is the max over all choices

        errors = self.values.sweep_errors(states, q_of_values, p.lr, p.iterations)
        largest = torch.zeros(len(self.members)).scatter_reduce(0, member_of, errors, "amax", include_self=False)
        for member, residual in zip(self.members, largest.tolist()):
            member.planning_residual = residual
        if p.stall_frontier:
            self.plan_frontier([b for b, member in enumerate(self.members) if member.stalled], per_member, cells)

    def frontier_q(self, cells: torch.Tensor, dense: bool = True):
        """Q_f(s, a) = 1 for a pair it walks to (:meth:`frontier_targets`), else γ Σ_s' Q̂(s'|s, a) V_f(s')
        in the frequencies of the member's experience (exact for what it saw; the learned model lags
        behind a pair just tried many times, and a plan on it walks in circles), at global cells:
        ``[B, 4]`` (``dense=False``: as a function of V_f over all cells, for the sweeps). A pair into
        a cell never visited is worth γ: every pair there is untried."""
        n, gamma = self.world.n_cells, self.config.planning.gamma
        pairs = cells.numpy()[:, None] * N_ACTIONS + np.arange(N_ACTIONS)  # [B, 4] global pairs
        nexts, counts = self.seen_cells[pairs], self.seen_counts[pairs]  # [B, 4, K], −1 padded
        total = counts.sum(-1)
        offset = (cells.numpy() // n * n)[:, None, None]
        at = torch.from_numpy(np.where(nexts >= 0, nexts + offset, 0))
        weight = torch.from_numpy(counts / np.maximum(total, 1)[..., None]).float()
        targets = torch.from_numpy(self.frontier_targets().reshape(-1, N_ACTIONS)[cells.numpy()])  # walked to
        unvisited = torch.from_numpy(self.visits.reshape(-1) == 0)

        def q(v_all: torch.Tensor) -> torch.Tensor:
            v = torch.where(unvisited, 1.0, v_all)
            return torch.where(targets, 1.0, gamma * (weight * v[at]).sum(-1))

        return q if not dense else q(self.frontier.all_values())

    def frontier_targets(self) -> np.ndarray:
        """The pairs each member's frontier plan walks to, ``[B, n, 4]``, at cells where it has been: the untried
        ones while it knows one; else those tried at most ``planning.stall_below`` times (the little-tried
        ones), or with ``planning.stall_fewest`` while a cell was never visited, the least-tried pairs (a
        pair whose few tries all slipped may be the way to it; the model cannot tell which) — with
        ``planning.stall_border`` only those of cells next to one never visited on the grid (by the cells'
        coordinates, which the areas of Alg. 2 line 4 use too): the only pairs that can lead there. With
        ``planning.stall_unreachable``, also the pairs its last frontier plan chose where its robot could reach
        none of these (:meth:`plan_frontier`)."""
        p = self.config.planning
        visited = self.visits > 0
        untried = (self.tries == 0) & visited[..., None]
        targets = (self.tries <= p.stall_below) & visited[..., None]  # untried ones with stall_below = 0
        if p.stall_fewest or p.stall_border:
            where = visited & self._next_to_unvisited() if p.stall_border else visited
            fewest = np.where(where[..., None], self.tries, np.iinfo(np.int64).max).min((1, 2))
            hidden = (~visited).any(1) & where.any(1)  # a cell never visited, and somewhere to look for it
            targets[hidden] = ((self.tries <= fewest[:, None, None]) & where[..., None])[hidden]
        knows_untried = untried.any((1, 2))
        targets[knows_untried] = untried[knows_untried]
        return targets | self.frontier_fallback

    def _next_to_unvisited(self) -> np.ndarray:
        """``[B, n]``: the cells with a grid neighbour (up, down, left or right) that the member never visited."""
        neighbours = self.world.neighbours
        return ((self.visits[:, neighbours] == 0) & (neighbours >= 0)).any(-1)

    def plan_frontier(self, stalled: list[int], per_member: list[torch.Tensor], cells: np.ndarray) -> None:
        """The frontier plan of the stuck members (planning.stall_frontier), from V_f = 0 over their
        replayed states until no value moves by more than 1e-4 (at most one sweep per state, the
        longest way there can be): V_f(s) is the discounted chance of reaching a pair of
        :meth:`frontier_targets`, so its greedy policy walks the known pairs to the nearest one.

        With ``planning.stall_unreachable``, a member whose robot can reach none of them by the moves it has
        seen (V_f = 0 at its cell of ``cells``: the one try of the way back slipped, say) walks instead to the
        least-tried pairs of the cells that reach none, its robot's among them: the way out must be one of them."""
        self.frontier_fallback[stalled] = False
        for b in stalled:
            self.members[b].frontier.theta.rows.zero_()
        # With no pair to walk to where a member has been, its V_f stays 0 and the greedy plan decides.
        targets = self.frontier_targets().any(2)
        stalled = [b for b in stalled if targets[b].any()]
        self._sweep_frontier(stalled, per_member)
        if not self.config.planning.stall_unreachable or not stalled:
            return
        n = self.world.n_cells
        values = self.frontier.all_values().numpy().reshape(len(self.members), n)
        cut_off = [b for b in stalled if values[b, cells[b]] <= 0.0]
        for b in cut_off:
            region = (self.visits[b] > 0) & (values[b] <= 0.0)
            fewest = self.tries[b][region].min()
            self.frontier_fallback[b] = (self.tries[b] <= fewest) & region[:, None]
        self._sweep_frontier(cut_off, per_member)

    def _sweep_frontier(self, members: list[int], per_member: list[torch.Tensor]) -> None:
        """Jacobi sweeps of V_f over the replayed states of ``members`` to its fixed point (1e-4)."""
        if not members:
            return
        n = self.world.n_cells
        states = torch.cat([per_member[b] + b * n for b in members])
        q = self.frontier_q(states, dense=False)
        for _ in range(max(1, len(states) // 10)):
            if float(self.frontier.sweep_errors(states, q, 1.0, 10).max()) <= 1e-4:
                break


def _own(state: dict) -> dict:
    """A module's state dict with every tensor copied out of the storage it may share."""
    return {key: value.clone() if isinstance(value, torch.Tensor) else value for key, value in state.items()}


def _check_same_method(configs: list[TrainConfig]) -> None:
    """Members of one population may differ in ``seed`` and ``run.*`` (where and how long) only."""

    def method(config: TrainConfig) -> dict[str, object]:
        return {k: v for k, v in to_flat_dict(config).items() if k != "seed" and not k.startswith("run.")}

    first = method(configs[0])
    for config in configs[1:]:
        other = method(config)
        for key, value in first.items():
            if other[key] != value:
                raise ValueError(
                    f"a population's runs differ in {key} ({value!r} and {other[key]!r}); only seed and run.* may"
                )
