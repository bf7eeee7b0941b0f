"""The exploring agent: model learning, exploration rewards, options and exploration values.

One :class:`ExplorationAgent` per run, a member of a :class:`~hel_torch.explorers.population.Population`
of runs of one explorer on one world that learn as one batched computation (the engine; a run on its
own is a population of one). What it learns from a step is the same for every explorer (Alg. 1
line 4: the transition model learns every step; options are discovered and learned alike); its
explorer (:mod:`hel_torch.explorers.explorer`) says which exploration reward drives it and decides
what to do next. :func:`explore_q` is the exploration plan's Q_int over primitives.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from hel_torch.config import TrainConfig
from hel_torch.envs.world import N_ACTIONS, World
from hel_torch.explorers.explorer import EXPLORERS

if TYPE_CHECKING:
    from hel_torch.explorers.population import Population
from hel_torch.skills.options import (
    Option,
    OptionSet,
    visit_trust,
)


def explore_q(
    rewards: torch.Tensor, next_values, tries: np.ndarray, config: TrainConfig, trusted: np.ndarray | None = None
):
    """Q_int(s, a) = r_int(s, a) + γ [n/(n+κ) E_P[V(s')|s, a] + κ/(n+κ) V_opt] over primitives at a
    batch of cells, as a function of V_all (``next_values``: the model's, read once; ``tries``: n of
    each pair, ``[B, 4]``); κ = ``planning.trust_visits``, V_opt = initial / (1 − γ) (θ_int^0), or
    r_int(s, a) / (1 − γ) with ``planning.doubt_value=reward``. ``trusted`` (``[B]`` bool): rows read with
    κ = 0, the model alone (``planning.covered_doubt=false``: cells of a run that has tried every pair)."""
    p = config.planning
    trust = visit_trust(tries, p.trust_visits)
    if trusted is not None:
        trust[torch.from_numpy(trusted)] = 1.0
    optimism = config.intrinsic.initial if p.doubt_value == "initial" else rewards
    unknown = (1.0 - trust) * optimism / (1.0 - p.gamma)
    return lambda v_all: rewards + p.gamma * (trust * next_values(v_all) + unknown)


@dataclass
class TripSteps:
    """Where a run's steps went (cumulative): the environment steps taken by option executions and the pairs
    they tried for the first time, and the part of both in executions the override sent (Alg. 2 line 4).
    Beside ``explore/untried_pairs`` they say how much of the new ground the options' trips found and at what
    cost in steps; a trip re-crosses known pairs on its way, the greedy plan's steps go where it values most."""

    steps: int = 0
    first_tries: int = 0
    override_steps: int = 0
    override_first_tries: int = 0

    def count(self, first_try: bool, override: bool) -> None:
        """One step of an option execution (``override``: one the override sent)."""
        self.steps += 1
        self.first_tries += first_try
        if override:
            self.override_steps += 1
            self.override_first_tries += first_try


class ExplorationAgent:
    """One run's agent: member ``index`` of a :class:`Population` (a run on its own is a population
    of one, which ``ExplorationAgent(config, world)`` builds). Its model, exploration reward, values
    and counts are its rows of the population's tables (views: what the population learns, the
    member reads); its replay, generator, options and explorer are its own. It decides here, one
    run at a time; it learns through :meth:`Population.observe`, all members in one step."""

    def __init__(self, config: TrainConfig, world: World, population: Population | None = None, index: int = 0):
        if population is None:  # a run on its own: a population of one
            from hel_torch.explorers.population import Population  # the engine imports the agent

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
        self.trips = TripSteps()
        self.planning_residual = float("nan")  # largest |TD error| of the last value-iteration sweep
        # What Population.act computed for this step's decision at ``cell``, for all deciding members at once:
        # Q_int over primitives ("q"), of each available option ("options") and Q_f ("frontier", when stuck), or
        # Q_n ("nearest") alone for a member that walks by it.
        self._now: dict[str, object] = {}
        self.options = OptionSet.from_config(world, config.options, config.planning.gamma, config.model.features)
        # Per-cell sums and counts of the surprise of a replay sample, refreshed every K steps:
        # what "the area the model knows worst" is measured on (Alg. 2 line 4).
        self.area_surprise_sum = np.zeros(n)
        self.area_surprise_count = np.zeros(n)
        self.unknown_surprise = math.log(n)  # an area with no replayed transition: the untrained model's

    @property
    def cut_off_plans(self) -> int:
        """Frontier plans (planning.stall_frontier) that found the robot cut off from every pair they walk to, so
        that planning.stall_unreachable's fallback chose where to go: how often the run was shut in a part of its
        world by the moves it had seen."""
        return int(self.population.cut_off_plans[self.index])

    @cut_off_plans.setter
    def cut_off_plans(self, value: int) -> None:
        self.population.cut_off_plans[self.index] = value

    @property
    def stalled(self) -> bool:
        """Stuck: ``options.stall_steps`` steps without a pair tried for the first time (0: never)."""
        stall = self.config.options.stall_steps
        return bool(stall) and self.steps - self.last_first_try >= stall

    def this_step(self, what: str, cell: int):
        """What :meth:`Population.act` computed for this step's decision at ``cell`` (None if nothing)."""
        return self._now.get(what) if self._now.get("cell") == cell else None

    def nearest_q(self, cell: int) -> torch.Tensor | None:
        """Q_n(s, a) at one cell, ``[4]``, if the member decides by it (:meth:`Population.walks_nearest`), else None."""
        if self._now.get("cell") == cell:
            return self._now.get("nearest")  # Population.act prepared this decision and found which it reads
        if not self.population.walks_nearest([self.index])[0]:
            return None
        return self.population.nearest_q(np.array([self.index * self.world.n_cells + cell]))[0]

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

        if measure == "untried":  # counted at the areas' cells only, unless the decision's count is at hand
            # (Population.act's, for all deciding members at once; once every pair is tried the decision measures none)
            untried = self._now.get("untried_cells")
            at_near = (self.tries[near] == 0).sum(1) if untried is None else untried[near]
            return area_sums(at_near) / (N_ACTIONS * np.array([len(area) for area in areas]))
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
            "cut_off_plans": self.cut_off_plans,
            "replans": self.replans,
            "trips": asdict(self.trips),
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
        self.cut_off_plans = int(state.get("cut_off_plans", 0))  # older checkpoints: counted from now on
        self.replans = int(state.get("replans", 0))
        self.trips = TripSteps(**state.get("trips", {}))  # older checkpoints: counted from now on
        self.planning_residual = float(state["planning_residual"])
        self.options.load_state_dict(state["options"])
        self.explorer.load_state_dict(state["explorer"], self.options)
        self.area_surprise_sum, self.area_surprise_count = (a.copy() for a in state["area_surprise"])


def _own(state: dict) -> dict:
    """A module's state dict with every tensor copied out of the storage it may share."""
    return {key: value.clone() if isinstance(value, torch.Tensor) else value for key, value in state.items()}
