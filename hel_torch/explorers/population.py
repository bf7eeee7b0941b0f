"""The engine: a :class:`Population` of B runs of one explorer on one world, stepped and learning
as one batched computation (a run on its own is a population of one)."""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from hel_torch.config import TrainConfig
from hel_torch.configtools import to_flat_dict
from hel_torch.envs.world import N_ACTIONS, World
from hel_torch.explorers.agent import ExplorationAgent, explore_q
from hel_torch.explorers.bonuses import CountBonus, Ex2Bonus
from hel_torch.explorers.explorer import EXPLORERS
from hel_torch.learning.features import make_features
from hel_torch.learning.intrinsic_reward import IntrinsicReward
from hel_torch.learning.replay import ReplayTable
from hel_torch.learning.transition_model import TransitionModel
from hel_torch.learning.value_iteration import LinearValues
from hel_torch.skills.options import (
    route_rewards,
    update_together,
)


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
        # How many of each member's frontier plans found its robot cut off from every target (the fallback's plans).
        self.cut_off_plans = np.zeros(b, dtype=np.int64)
        # planning.covered_plan=nearest: γ^d(s, c), d the fewest moves each member's experience knows from s to c
        # (built when first needed from the seen next states, then kept up to date move by move: :meth:`move_discounts`;
        # not checkpointed: the seen next states it is built from are), and d itself (n where it knows no way).
        self.discounts: list[np.ndarray | None] = [None] * b
        self.move_steps: list[np.ndarray | None] = [None] * b
        self.new_moves: list[list[tuple[int, int]]] = [[] for _ in range(b)]  # moves seen since, not yet in d
        # γ_n^k for k = 0 .. n − 1 as float32 (computed in float64), and 0 at k = n (no way known).
        self.gamma_powers = np.append(self.walk_gamma ** np.arange(n, dtype=np.float64), 0.0).astype(np.float32)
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
        # The most distinct next states any pair of each member has shown (intrinsic.support=pooled or capped only).
        self.most_outcomes = np.ones(b, dtype=np.int64)
        self.reward = self._exploration_reward(EXPLORERS[config.agent]().reward, b)
        self._areas: dict[tuple, tuple] = {}  # (cell, radius, rooms) -> its area, as cells and as a set (:meth:`area`)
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
                members=b, rule=ic.rule, support=ic.support, prior_counts=ic.prior_counts,
                covered_rule=ic.covered_rule,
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
        return self._area(cell)[0]

    def area_set(self, cell: int) -> frozenset[int]:
        """:meth:`area` as a set (what a decision asks: is a goal in the robot's area?)."""
        return self._area(cell)[1]

    def _area(self, cell: int) -> tuple[np.ndarray, frozenset[int]]:
        key = (cell, self.config.options.area_radius, self.config.options.area_rooms)
        found = self._areas.get(key)
        if found is None:
            world, rc = self.world, self.world.cell_rc
            within = np.abs(rc - rc[cell]).sum(1) <= self.config.options.area_radius
            if self.config.options.area_rooms and world.n_rooms > 1:
                doors = {world.subgoals[name]: rooms for name, rooms in world.doors.items()}
                rooms = set(doors.get(cell, ())) | {world.room(cell)} - {0}
                inside = np.isin(world.cell_room, sorted(rooms))
                inside[[door for door, joins in doors.items() if rooms & set(joins)]] = True
                within &= inside
            near = np.flatnonzero(within)
            found = self._areas[key] = near, frozenset(near.tolist())
        return found

    # -- acting --------------------------------------------------------------------------------
    def start(self, cells: np.ndarray) -> None:
        for member, cell in zip(self.members, cells.tolist()):
            member.start(cell)

    def act(self, cells: np.ndarray) -> np.ndarray:
        """Each member's action at its cell: ``[B]``. Q_int at the cells of the members that decide
        now (greedy ones with no option running) is computed for all of them at once."""
        deciding = [b for b, m in enumerate(self.members) if m.explorer.plans and not m.explorer.stack]
        if deciding:
            planning = self._prepare_decisions(deciding, cells)
            if self.config.planning.decision_backup and planning:
                self._back_up_decision_cells(planning, cells)
        actions = np.array([member.act(cell) for member, cell in zip(self.members, cells.tolist())], dtype=np.int64)
        for b in deciding:
            self.members[b]._now = {}
        return actions

    def _prepare_decisions(self, deciding: list[int], cells: np.ndarray) -> list[int]:
        """What the deciding members' explorers read at their cells (:meth:`ExplorationAgent.this_step`),
        for all of them at once: Q_int over primitives and options, Q_f where the member is stuck
        (planning.stall_frontier), and for the override the untried pairs of each cell (``options.area_measure``);
        a member that walks by Q_n (:meth:`walks_nearest`) reads that alone. Returns the members that read Q_int."""
        n = self.world.n_cells
        for b in deciding:
            self.members[b]._now = {"cell": int(cells[b])}
        if self.members[deciding[0]].explorer.measures_areas and self.config.options.area_measure == "untried":
            for b, untried in zip(deciding, self.untried_by_cell(deciding)):  # for the override's areas
                self.members[b]._now["untried_cells"] = untried
        walks = self.walks_nearest(deciding).tolist()
        walkers = [b for b, walking in zip(deciding, walks) if walking]
        if walkers:
            for b, q_n in zip(walkers, self.nearest_q(cells[walkers] + np.array(walkers) * n)):
                self.members[b]._now["nearest"] = q_n
            deciding = [b for b, walking in zip(deciding, walks) if not walking]
            if not deciding:
                return deciding
        members = [self.members[b] for b in deciding]
        at = cells[deciding] + np.array(deciding) * n
        q = self.primitive_q(torch.from_numpy(at))(self.values.all_values())
        for member, q_here in zip(members, q):
            member._now["q"] = q_here
        with_options = [b for b in deciding if self.members[b].weighs_options]
        for b, values in zip(with_options, self.option_values_now(with_options, cells[with_options])):
            self.members[b]._now["options"] = values
        if self.config.planning.stall_frontier:
            stuck = [row for row, member in enumerate(members) if member.stalled]
            walking = []
            for row, nowhere in zip(stuck, self._nowhere_to_walk([deciding[row] for row in stuck])):
                if nowhere:
                    members[row]._now["frontier"] = torch.zeros(N_ACTIONS)  # Q_f = 0: the greedy plan decides
                else:
                    walking.append(row)
            if walking:
                for row, q_f in zip(walking, self.frontier_q(torch.from_numpy(at[walking]))):
                    members[row]._now["frontier"] = q_f
        return deciding

    def walks_nearest(self, members: list[int] | None = None) -> np.ndarray:
        """Whether each of ``members`` (default: all) decides by Q_n alone (:meth:`nearest_q`): with
        ``planning.covered_plan=nearest``, once it has tried every pair. Its Q_int is read no more, so neither
        its decisions nor its plans compute it (nor the values of its options, nor its frontier plan)."""
        if self.config.planning.covered_plan != "nearest":
            return np.zeros(len(self.members) if members is None else len(members), dtype=bool)
        return self.covered(members)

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
        # Each member's own bonus (EX2: a table of the cells, refreshed every ex2.every steps), one copy of each.
        own = [torch.zeros(n, N_ACTIONS) if m.intrinsic is None else m.intrinsic.every_pair() for m in self.members]
        return torch.stack(own)

    def rewards_at(self, cells: torch.Tensor) -> torch.Tensor:
        """r(s, ·) of each member at global cells: ``[len(cells), 4]`` (:meth:`pair_rewards`' rows there)."""
        if self.reward is not None:
            return self.reward(cells)
        return self.pair_rewards().view(-1, N_ACTIONS)[cells]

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
            rewards = self.rewards_at(at).mean(1)  # r_o(s), read at the options' cells only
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
                ends = option.end_cells()  # P^o φ(s) is 0 wherever the option cannot end (most of L^o): those only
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
        rewards = self.rewards_at(cells)
        tries = self.tries.reshape(-1, N_ACTIONS)[cells.numpy()]
        trusted = None
        if not self.config.planning.covered_doubt:  # one scan of the tries a call: ~30 µs at B = 25 on 10x10
            trusted = self.covered()[cells.numpy() // n]
        return explore_q(rewards, self.model.next_values(cells, dense=dense), tries, self.config, trusted)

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
            outcomes = (seen >= 0).sum(1)
            if self.reward.pools_support:
                grew = np.flatnonzero(outcomes > self.most_outcomes)
                self.most_outcomes[grew] = outcomes[grew]
            covered = self.covered() if self.reward.covered_rule != "same" else None
            self.reward.update_many(cells_g, actions, log_m, visits, outcomes, self.most_outcomes, covered)
        elif isinstance(self.reward, CountBonus):
            self.reward.observe_many(cells_g, actions, next_cells)
        self.visits[rows, next_cells] += 1
        self.tries[rows, cells, actions] += 1
        first_try = self.tries[rows, cells, actions] == 1
        if isinstance(self.reward, IntrinsicReward) and self.reward.pools_support:
            reset = grew.tolist()  # K grew: every pair the member has tried is worth what the new K says
            if self.reward.covered_rule != "same":  # and so is every pair of a member that just tried its last one
                first = np.flatnonzero(first_try)
                reset = sorted(set(reset) | set(first[self.covered(first)].tolist()))
            for b in reset:
                self._reset_pooled(b)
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

    def _reset_pooled(self, index: int) -> None:
        """r_int of every pair member ``index`` has tried, set anew from its counts after its K of
        ``intrinsic.support=pooled`` or ``capped`` grew, or it tried its last untried pair (``covered_rule``)."""
        n = self.world.n_cells
        s, a = np.nonzero(self.tries[index] > 0)
        outcomes = (self.seen_cells[(index * n + s) * N_ACTIONS + a] >= 0).sum(1)
        most, covered = np.full(len(s), self.most_outcomes[index]), np.repeat(self.covered([index]), len(s))
        self.reward.update_many(index * n + s, a, np.zeros(len(s)), self.tries[index][s, a], outcomes, most, covered)

    def untried_by_cell(self, members: list[int]) -> np.ndarray:
        """How many of each cell's pairs each of ``members`` never tried: ``[len(members), n_cells]`` int64."""
        untried = (self.tries[members] == 0).view(np.uint8)  # summed action by action: 3-4x a sum over the short axis
        counts = untried[..., 0].astype(np.int64)
        for action in range(1, N_ACTIONS):
            counts += untried[..., action]
        return counts

    def covered(self, members: np.ndarray | list[int] | None = None) -> np.ndarray:
        """Whether each of ``members`` (default: all) has tried every pair of its world (``intrinsic.covered_rule``):
        ``[len]``."""
        tries = self.tries.reshape(len(self.members), -1)
        return (tries if members is None else tries[members]).min(1) > 0

    def _see(self, pairs: np.ndarray, next_cells: np.ndarray) -> None:
        """Count s' as seen from each (distinct) global pair."""
        rows = self.seen_cells[pairs]
        match = rows == next_cells[:, None]
        known = match.any(1)
        if not (known | (rows < 0).any(1)).all():  # a pair with more distinct next states than slots
            self._widen(2 * self.seen_cells.shape[1])
            return self._see(pairs, next_cells)
        slot = np.where(known, match.argmax(1), (rows < 0).argmax(1))
        if self.config.planning.covered_plan == "nearest" and not known.all():
            self._note_new_moves(pairs[~known], next_cells[~known])
        self.seen_cells[pairs, slot] = next_cells
        self.seen_counts[pairs, slot] += 1

    def _note_new_moves(self, pairs: np.ndarray, next_cells: np.ndarray) -> None:
        """Before global ``pairs`` first show ``next_cells``: a member with :meth:`move_discounts` built notes each
        that is a move its cell had not shown (a bump, or a cell another action of it reaches, is no new way)."""
        n = self.world.n_cells
        for pair, next_cell in zip(pairs.tolist(), next_cells.tolist()):
            b, cell = pair // (n * N_ACTIONS), pair // N_ACTIONS
            if self.discounts[b] is not None and next_cell != cell % n:
                if not (self.seen_cells[cell * N_ACTIONS : (cell + 1) * N_ACTIONS] == next_cell).any():
                    self.new_moves[b].append((cell % n, next_cell))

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
        self.most_outcomes[index] = max(1, max(map(len, seen.values()), default=0))
        self.discounts[index] = self.move_steps[index] = None
        self.new_moves[index] = []

    @torch.no_grad()
    def plan(self, cells: np.ndarray) -> None:
        """Update every member's exploration policy by gradient value iteration over its replayed
        states, over primitives and (for explorers with options) the learned options available at
        each state: one Jacobi sweep over all members' states at once (Alg. 2 lines 11–18), every
        member's options as one linear map of the values (:meth:`_option_map`). ``cells``: where each
        member's robot is (the frontier plan's start, :meth:`plan_frontier`)."""
        p, n = self.config.planning, self.world.n_cells
        walking = self.walks_nearest()  # no plan: they decide by Q_n alone
        per_member = [
            torch.zeros(0, dtype=torch.int64) if walks else member.replay.states()
            for member, walks in zip(self.members, walking.tolist())
        ]
        for b in np.flatnonzero(walking).tolist():
            self.members[b].planning_residual = math.nan
        if walking.all():
            return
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
        for member, residual, walks in zip(self.members, largest.tolist(), walking.tolist()):
            if not walks:
                member.planning_residual = residual
        if p.stall_frontier:
            stalled = [b for b, (m, walks) in enumerate(zip(self.members, walking.tolist())) if m.stalled and not walks]
            self.plan_frontier(stalled, per_member, cells)

    def frontier_q(self, cells: torch.Tensor, dense: bool = True):
        """Q_f(s, a) = 1 for a pair it walks to (:meth:`frontier_targets`), else γ Σ_s' Q̂(s'|s, a) V_f(s')
        in the frequencies of the member's experience (exact for what it saw; the learned model lags
        behind a pair just tried many times, and a plan on it walks in circles), at global cells:
        ``[B, 4]`` (``dense=False``: as a function of V_f over all cells, for the sweeps). A pair into
        a cell never visited is worth γ: every pair there is untried."""
        n, gamma = self.world.n_cells, self.config.planning.gamma
        at, weight = self._experience_successors(cells)
        members = np.unique(cells.numpy() // n)  # the targets of these members only (each a scan of its tables)
        row = np.searchsorted(members, cells.numpy() // n)
        targets = torch.from_numpy(self.frontier_targets(members)[row, cells.numpy() % n])  # walked to
        unvisited = torch.from_numpy(self.visits.reshape(-1) == 0)

        def q(v_all: torch.Tensor) -> torch.Tensor:
            v = torch.where(unvisited, 1.0, v_all)
            return torch.where(targets, 1.0, gamma * (weight * v[at]).sum(-1))

        return q if not dense else q(self.frontier.all_values())

    def _experience_successors(self, cells: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Q̂(s'|s, a) in the frequencies of each member's experience at global cells: the global next cells
        ``[B, 4, K]`` (0 where padded) and their weights (0 there)."""
        n = self.world.n_cells
        pairs = cells.numpy()[:, None] * N_ACTIONS + np.arange(N_ACTIONS)  # [B, 4] global pairs
        nexts, counts = self.seen_cells[pairs], self.seen_counts[pairs]  # [B, 4, K], −1 padded
        total = counts.sum(-1)
        offset = (cells.numpy() // n * n)[:, None, None]
        at = torch.from_numpy(np.where(nexts >= 0, nexts + offset, 0))
        return at, torch.from_numpy(counts / np.maximum(total, 1)[..., None]).float()

    def nearest_q(self, cells: np.ndarray) -> torch.Tensor:
        """``planning.covered_plan=nearest`` at global cells, ``[B, 4]``: Q_n(s, a) = max(r(s, a), γ Σ_s' Q̂(s'|s, a)
        V_n(s')), V_n(x) = max_c γ^d(x, c) max_a r(c, a), Q̂ the frequencies of the member's experience and d the
        fewest moves its experience knows from x to c (:meth:`move_discounts`): try the pair here, or walk on to the
        pair best worth its distance. Read with r of now, so a pair just tried loses its pull at once. γ here is
        :attr:`walk_gamma` (``planning.walk_gamma``, by default γ)."""
        n, gamma = self.world.n_cells, self.walk_gamma
        at, weight = self._experience_successors(torch.from_numpy(cells))  # [B, 4, K]
        best = self.pair_rewards().amax(2).numpy()  # [members, n]: the best pair of each cell
        onward = np.zeros(at.shape, dtype=np.float32)
        for row, (cell, successors) in enumerate(zip(cells.tolist(), at.numpy())):
            b = cell // n
            local = np.maximum(successors - b * n, 0)  # padded slots (weight 0) read cell 0
            onward[row] = (self.move_discounts(b)[local] * best[b]).max(-1)
        rewards = self.rewards_at(torch.from_numpy(cells)).float()
        return torch.maximum(rewards, gamma * (weight * torch.from_numpy(onward)).sum(-1))

    @property
    def walk_gamma(self) -> float:
        """The discount of the late walk's distances (``planning.walk_gamma``, by default γ)."""
        p = self.config.planning
        return p.gamma if p.walk_gamma is None else p.walk_gamma

    def move_discounts(self, b: int) -> np.ndarray:
        """γ_n^d(x, c) for member ``b`` (γ_n: :attr:`walk_gamma`), ``[n, n]`` float32: d the fewest moves from x to c
        over the next states its experience has shown (0 where it knows no way). Built by breadth-first search when
        first asked, then brought up to date with each move x → y it has shown since (:meth:`_note_new_moves`):
        a fewest-moves way that uses the new move uses it once, so d(s, c) becomes min(d(s, c), d(s, x) + 1 + d(y, c)),
        exactly what a new search would find (integer steps, the same γ_n^d table), at a fraction of its cost
        (household 10x10, one core: about 2 ms a move against 60–110 ms a search)."""
        n = self.world.n_cells
        if self.discounts[b] is None:
            pairs = slice(b * n * N_ACTIONS, (b + 1) * n * N_ACTIONS)
            nexts = self.seen_cells[pairs]
            start = np.repeat(np.arange(n), N_ACTIONS)[:, None].repeat(nexts.shape[1], 1)
            edge = (nexts >= 0) & (nexts != start)
            graph = csr_matrix((np.ones(int(edge.sum())), (start[edge], nexts[edge])), shape=(n, n))
            steps = shortest_path(graph, directed=True, unweighted=True)
            self.move_steps[b] = np.where(np.isfinite(steps), steps, n).astype(move_steps_dtype(n))  # n: no way known
            self.discounts[b] = self.gamma_powers[self.move_steps[b]]
            self.new_moves[b] = []
        steps, discounts = self.move_steps[b], self.discounts[b]
        for here, there in self.new_moves[b]:
            through = steps[:, here, None] + (1 + steps[there])  # by the new move: at least n + 1 where no way
            shorter = through < steps
            steps[shorter] = through[shorter]
            discounts[shorter] = self.gamma_powers[through[shorter]]
        self.new_moves[b] = []
        return discounts

    def _nowhere_to_walk(self, members: list[int]) -> list[bool]:
        """Whether each of ``members`` has no pair its frontier plan walks to and V_f = 0 everywhere, so that
        its Q_f is 0 at every cell without computing it: a member that has tried every pair with
        ``planning.stall_below`` = 0 (every cell visited, no untried or little-tried pair: its targets are
        its fallback's, :meth:`frontier_targets`), no fallback, and V_f still the 0 its last first try set."""
        if not members or self.config.planning.stall_below:
            return [False] * len(members)
        values = self.frontier.all_values().view(len(self.members), -1)[members]
        visited = (self.visits[members] > 0).all(1)  # a pair into a cell never visited is worth γ
        none = self.covered(members) & visited & ~self.frontier_fallback[members].any((1, 2)) & ~values.any(1).numpy()
        return none.tolist()

    def frontier_targets(self, members: np.ndarray | None = None) -> np.ndarray:
        """The pairs the frontier plan of each of ``members`` (all: None) walks to, ``[M, n, 4]``, at cells where it
        has been: the untried ones while it knows one; else those tried at most ``planning.stall_below`` times (the
        little-tried ones), or with ``planning.stall_fewest`` while a cell was never visited, the least-tried pairs (a
        pair whose few tries all slipped may be the way to it; the model cannot tell which) — with
        ``planning.stall_border`` only those of cells next to one never visited on the grid (by the cells'
        coordinates, which the areas of Alg. 2 line 4 use too): the only pairs that can lead there. With
        ``planning.stall_unreachable``, also the pairs its last frontier plan chose where its robot could reach
        none of these (:meth:`plan_frontier`)."""
        p = self.config.planning
        chosen = slice(None) if members is None else members
        tries, visits = self.tries[chosen], self.visits[chosen]
        visited = visits > 0
        untried = (tries == 0) & visited[..., None]
        knows_untried = untried.any((1, 2))
        targets = (tries <= p.stall_below) & visited[..., None]  # untried ones with stall_below = 0
        if p.stall_fewest or p.stall_border:
            # Only where it counts: a member that knows an untried pair walks to those, one that has visited
            # every cell has nothing hidden to look for.
            look = np.flatnonzero(~knows_untried & (~visited).any(1))
            if len(look):
                seen, taken = visited[look], tries[look]
                where = seen & self._next_to_unvisited(visits[look]) if p.stall_border else seen
                fewest = np.where(where[..., None], taken, np.iinfo(np.int64).max).min((1, 2))
                hidden = where.any(1)  # somewhere to look for it
                targets[look[hidden]] = ((taken <= fewest[:, None, None]) & where[..., None])[hidden]
        targets[knows_untried] = untried[knows_untried]
        return targets | self.frontier_fallback[chosen]

    def _next_to_unvisited(self, visits: np.ndarray) -> np.ndarray:
        """``[M, n]``: the cells with a grid neighbour (up, down, left or right) that a member, of the visit counts
        ``visits`` (``[M, n]``), never visited."""
        neighbours = self.world.neighbours
        return ((visits[:, neighbours] == 0) & (neighbours >= 0)).any(-1)

    def plan_frontier(self, stalled: list[int], per_member: list[torch.Tensor], cells: np.ndarray) -> None:
        """The frontier plan of the stuck members (planning.stall_frontier), from V_f = 0 over their
        replayed states until no value moves by more than 1e-4 (at most one sweep per state, the
        longest way there can be): V_f(s) is the discounted chance of reaching a pair of
        :meth:`frontier_targets`, so its greedy policy walks the known pairs to the nearest one.

        With ``planning.stall_unreachable``, a member whose robot can reach none of them by the moves it has
        seen (V_f = 0 at its cell of ``cells``: the one try of the way back slipped, say) walks instead to the
        least-tried pairs of the cells that reach none, its robot's among them: the way out must be one of them.
        With ``planning.stall_border`` (which reads the floor plan) only to the least-tried of the pairs there
        aimed at a cell outside them, the moves that can lead out."""
        self.frontier_fallback[stalled] = False
        for b in stalled:
            self.members[b].frontier.theta.rows.zero_()
        # With no pair to walk to where a member has been, its V_f stays 0 and the greedy plan decides.
        targets = self.frontier_targets(np.array(stalled, dtype=np.int64)).any((1, 2))
        stalled = [b for b, some in zip(stalled, targets.tolist()) if some]
        self._sweep_frontier(stalled, per_member)
        if not self.config.planning.stall_unreachable or not stalled:
            return
        n = self.world.n_cells
        values = self.frontier.all_values().numpy().reshape(len(self.members), n)
        cut_off = [b for b in stalled if values[b, cells[b]] <= 0.0]
        self.cut_off_plans[cut_off] += 1
        neighbours = self.world.neighbours
        for b in cut_off:
            region = (self.visits[b] > 0) & (values[b] <= 0.0)
            where = np.repeat(region[:, None], N_ACTIONS, 1)
            if self.config.planning.stall_border:
                # Only the moves aimed out of the region (at a grid neighbour outside it) can leave it: with the
                # whole region's least-tried pairs DeadEnds seed 27 evened out the tries of 339 cells from step 5,524 to
                # 12k-14k before its one way out, tried 3 times and slipped each time, got a 4th.
                leaving = where & (neighbours >= 0) & ~region[np.maximum(neighbours, 0)]
                if leaving.any():  # (always, on a connected map whose targets the sweep reached)
                    where = leaving
            fewest = self.tries[b][where].min()
            self.frontier_fallback[b] = (self.tries[b] <= fewest) & where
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


def move_steps_dtype(n_cells: int) -> type:
    """The integer type of :meth:`Population.move_steps` on a map of ``n_cells``: int16 where a way through a new move,
    at most 2 · n_cells + 1 steps (no way known: n_cells), fits it, else int32."""
    return np.int16 if 2 * n_cells + 1 <= np.iinfo(np.int16).max else np.int32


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
