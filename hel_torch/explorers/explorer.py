"""The explorers: what each one decides at a step (``EXPLORERS``, one per name of ``config.Explorer``).

What an agent learns from a step is the same for every explorer (:mod:`hel_torch.explorers.agent`);
the explorer only says which exploration reward drives it and decides what to do next:

* ``surprise_hel``: Surprise-HEL (Alg. 2 lines 1–9): greedy over primitives and options under
  Q_int with the surprise reward r_int (Eqs. 9–11), overridden by the available option whose
  goal area the model knows worst;
* ``surprise``: the flat explorer: greedy over primitives under the same Q_int, no options;
  ``surprise_options``: greedy over primitives and options, without the override;
* ``count_hel``: Surprise-HEL's hierarchy driven by the count bonus instead of r_int;
* ``ex2`` and ``count``: greedy over primitives and options, with r_int replaced by the EX2
  novelty bonus or by β/√n(s, a) (:mod:`hel_torch.explorers.bonuses`);
* ``random``: uniform over primitives and available options;
* ``oracle``: the limit, a generative model that samples the pairs in turn.

Greedy explorers re-plan every K steps (Alg. 1 l. 12). A chosen option runs to termination
(call-and-return, with an execution stack of nested options) whatever the explorer.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from hel_torch.envs.world import N_ACTIONS
from hel_torch.skills.options import (
    Frame,
    Option,
    OptionSet,
    end_terminated,
    execution_limit,
    expected_steps,
    next_primitive,
    pop_terminated,
)

if TYPE_CHECKING:
    from collections.abc import Sequence

    from hel_torch.config import OptionsConfig
    from hel_torch.explorers.agent import ExplorationAgent

# Ties in Q (common early, when many pairs are unvisited) are broken by noise this small.
TIE_BREAK_NOISE = 1e-9


def greedy_pick(q: Sequence[float], draws: Sequence[float], config: OptionsConfig) -> int:
    """The index of the greedy choice among ``q`` (the primitives' Q, then the options'), ties broken by the
    uniform ``draws`` (one per choice). ``options.greedy_ties`` says how the best option and the best primitive
    compare. ``exact``: the largest Q as computed. ``primitives``: the best option only where it is above the
    best primitive by more than ``greedy_tie_tolerance`` · |Q|; ``options``: the best option wherever it is no
    further below. Where every choice is at the optimistic bound, which of an option's and a primitive's values
    rounds higher in float32 says nothing about either; within each group the largest Q as computed, or with
    ``options.near_tie_share`` s > 0 the one of largest draw among those within s · |Q| of the group's best
    (two primitives one float32 step apart at the bound are as tied as two equal ones: which rounds higher
    depends on the option models' last digits when the plan weighs options).
    In Python floats (float64, the first of equal maxima, as np.argmax): a decision weighs a handful of choices."""
    q, draws = list(map(float, q)), list(map(float, draws))
    share = config.near_tie_share
    if config.greedy_ties == "exact" or len(q) <= N_ACTIONS:
        return _best_of(q, draws, range(len(q)), share)
    primitive = _best_of(q, draws, range(N_ACTIONS), share)
    option = _best_of(q, draws, range(N_ACTIONS, len(q)), share)
    margin = config.greedy_tie_tolerance * abs(q[primitive])
    if config.greedy_ties == "primitives":
        return option if q[option] > q[primitive] + margin else primitive
    return option if q[option] >= q[primitive] - margin else primitive


def _best_of(q: list[float], draws: list[float], among: range, share: float) -> int:
    """The largest of ``q`` over the indices ``among``, equal values broken by the largest draw (as a noise of
    TIE_BREAK_NOISE · draw); with ``share`` > 0 every value within ``share`` · |best| of the best is tied."""
    # Not the branch below with 0: the noise also parts values closer than 1e-9, which it ties (the defaults' bits).
    if share == 0.0:
        return max(among, key=lambda i: q[i] + TIE_BREAK_NOISE * draws[i])
    top = max(q[i] for i in among)
    return max((i for i in among if q[i] >= top - share * abs(top)), key=draws.__getitem__)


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
    measures_areas = False  # whether its decisions compare areas (Alg. 2 line 4: the override)

    def __init__(self) -> None:
        self.stack: list[Frame] = []

    @property
    def override_running(self) -> bool:
        """Whether the execution running was sent by the override (Alg. 2 line 4; only Surprise-HEL's has one)."""
        return False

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
        if self.stack:  # the step was an execution's (before the ones it ended are popped)
            agent.trips.count(agent.last_first_try == agent.steps, self.override_running)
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


def _walk(agent: ExplorationAgent, q: np.ndarray) -> int:
    """The primitive of a walking plan's Q (the frontier's, the nearest pair's) at the robot's cell, ties broken at
    random."""
    return int(np.argmax(q + TIE_BREAK_NOISE * agent.rng.random(N_ACTIONS)))


class GreedyExplorer(RandomExplorer):
    """Greedy under Q_int over primitives and available options (Alg. 2 line 2)."""

    plans = True

    def __init__(self, reward: str, uses_options: bool) -> None:
        super().__init__()
        self.reward, self.uses_options = reward, uses_options

    def greedy(self, agent: ExplorationAgent, cell: int, options: list[Option]) -> int | Option:
        # planning.covered_plan=nearest, once every pair is tried: the way to the pair best worth its distance.
        q_nearest = agent.nearest_q(cell)
        if q_nearest is not None:
            return _walk(agent, q_nearest.numpy())
        if agent.config.planning.stall_frontier and agent.stalled:
            # Stuck (planning.stall_frontier): the way to the nearest untried pair, where one is known.
            q_frontier = agent.frontier_q(cell).numpy()
            if q_frontier.max() > 0:
                return _walk(agent, q_frontier)
        q = agent.q_at(cell).tolist()
        if options:
            q += agent.option_values_at(cell, options)
        best = greedy_pick(q, agent.rng.random(len(q)).tolist(), agent.config.options)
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

    measures_areas = True

    def __init__(self, reward: str = "surprise") -> None:
        super().__init__(reward=reward, uses_options=True)
        self.measured: dict[str, float] = {}  # option -> its goal area's surprise when its last override trip ended
        self.sent: str | None = None  # the option the override launched, while it runs
        # The options the override sent while the plan was stuck, in the current stall period (its first step
        # without a pair tried for the first time, and which stall_steps-long stretch of it).
        self.stall_period: tuple[int, int] = (-1, -1)
        self.stall_sent: set[str] = set()

    @property
    def override_running(self) -> bool:
        return self.sent is not None

    def decide(self, agent: ExplorationAgent, cell: int) -> int | Option:
        choice = self.greedy(agent, cell, agent.greedy_options(cell))
        untried = agent.this_step("untried_cells", cell)  # options.area_measure=untried, counted by Population.act
        if untried is not None and not untried.any():  # every pair tried: every area reads 0, none is worth a trip
            return choice
        # An option whose goal lies in the robot's own area shows nothing new: not a candidate.
        here = agent.population.area_set(cell)
        candidates = [o for o in agent.available_options(cell) if o.goal not in here]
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
        worth = surprise[1:]
        if agent.config.options.override_rank == "per_step":  # the area's surprise per step of the trip there
            gamma, area = agent.config.planning.gamma, agent.population.area
            trips = [max(1.0, expected_steps(o, cell, gamma)) for o in candidates]
            worth = [w * len(area(o.goal)) / steps for w, o, steps in zip(worth, candidates, trips)]
        best = max(fresh, key=lambda i: worth[i])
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
