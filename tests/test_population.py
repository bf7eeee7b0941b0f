"""The population engine: B runs stepped as one batched computation give each run's own numbers.

Every table of a population is indexed by global cells b·n + s and each member keeps its own
generators, so a run's numbers do not depend on the runs beside it: the tests compare them bit for
bit (model logits, values, counts, final metrics), against the same seeds run on their own.
"""

import copy
import hashlib
import json
from dataclasses import astuple
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hel_torch.config import TrainConfig
from hel_torch.configtools import load_config
from hel_torch.envs.world import N_ACTIONS
from hel_torch.experiments.sweep import SweepConfig, batches, execute, plan_runs
from hel_torch.experiments.train import Trainer, batch_of_trainers, take_steps_together
from hel_torch.explorers.agent import ExplorationAgent
from hel_torch.explorers.population import Population
from hel_torch.skills.options import update_together

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"
SMOKE_SWEEP = ROOT / "configs" / "smoke_sweep.yaml"
# Option updates and re-plans within a few hundred steps, so that every part of the engine runs.
FAST = ["options.every=150", "planning.every=25", "eval.images=false", "run.progress=false"]


def config(agent: str, seed: int, *extra: str) -> TrainConfig:
    return load_config(TrainConfig, SMOKE, [f"agent={agent}", f"seed={seed}", *FAST, *extra])


def fingerprint(trainer: Trainer) -> str:
    """Everything a run has learned and done, as one digest."""
    agent = trainer.agent
    parts = [
        agent.model.logits.rows.numpy(),
        agent.values.all_values().numpy(),
        agent.visits,
        agent.tries,
        np.array([trainer.cell, agent.steps, agent.capped_steps, agent.planning_residual]),
        np.array(astuple(agent.trips)),
    ]
    if agent.intrinsic is not None:
        parts.append(agent.intrinsic_table())
    for option in agent.options:
        parts += [option.u.rows.numpy(), option.p.rows.numpy(), option.policy, np.array([option.stats.executions])]
    return hashlib.sha256(b"".join(np.ascontiguousarray(p).tobytes() for p in parts)).hexdigest()


@pytest.mark.parametrize(
    "agent, extra",
    [(agent, ()) for agent in ["surprise_hel", "count", "ex2", "oracle", "random", "surprise"]]
    + [("surprise_hel", ("options.model_solver=lstd",))],
    ids=lambda v: v if isinstance(v, str) else "-".join(v),
)
def test_a_population_gives_each_run_its_own_numbers(agent, extra):
    seeds = [0, 1, 2]
    alone, measured = [], []
    for seed in seeds:
        trainer = Trainer(config(agent, seed, *extra))
        trainer.take_steps(400)
        alone.append(fingerprint(trainer))
        measured.append(trainer.evaluator(trainer.agent.model))
    together = batch_of_trainers([config(agent, seed, *extra) for seed in seeds], [None] * len(seeds))
    take_steps_together(together, 400)
    assert [fingerprint(t) for t in together] == alone
    # What is measured of a member's model (its KL and the part on next states it never showed, read through the
    # member's view of the population's support) is the run's own.
    assert [t.evaluator(t.agent.model) for t in together] == measured
    assert all(m["kl_unseen"] > 0.0 for m in measured)
    assert len(set(alone)) == len(seeds)  # the seeds really differ
    if agent in ("surprise_hel", "count"):
        assert all(
            len(t.agent.options) > 0 and t.agent.planning_residual == t.agent.planning_residual for t in together
        )


@pytest.mark.parametrize("agent", ["surprise_hel", "count"])
def test_trip_steps_count_the_steps_option_executions_take(agent, monkeypatch):
    """``options/steps``, ``options/first_tries`` and the override's part of both, counted here by hand step by
    step from each member's execution stack (a frame on it: the step is an option's) and its tries of the pair
    before it learns from the step. A trip crosses known ground (on this map none tries a new pair in 600 steps),
    so halfway every pair is made untried again: the first tries of the executions after it must be counted."""
    trainers = batch_of_trainers([config(agent, seed) for seed in (0, 1)], [None, None])
    expected = [np.zeros(4, dtype=np.int64) for _ in trainers]
    observe = Population.observe

    def counting(self, cells, actions, next_cells):
        for b, (member, cell, action) in enumerate(zip(self.members, cells.tolist(), actions.tolist())):
            if member.explorer.stack:
                first, sent = int(member.tries[cell, action] == 0), getattr(member.explorer, "sent", None) is not None
                expected[b] += [1, first, sent, sent * first]
        return observe(self, cells, actions, next_cells)

    monkeypatch.setattr(Population, "observe", counting)
    take_steps_together(trainers, 300)
    for trainer in trainers:  # every pair untried again: an execution's steps then try pairs for the first time
        trainer.agent.tries[:] = 0
    take_steps_together(trainers, 300)
    counted = [astuple(t.agent.trips) for t in trainers]
    assert counted == [tuple(e.tolist()) for e in expected]
    assert all(0 < c[0] < 600 for c in counted) and any(c[1] > 0 for c in counted)  # options ran, and found pairs
    if agent == "surprise_hel":
        assert any(c[2] > 0 for c in counted)  # the override sent some
    else:
        assert all(c[2] == 0 for c in counted)  # count has no override


def test_members_share_the_population_tables_as_views():
    trainers = batch_of_trainers([config("surprise_hel", seed) for seed in (0, 1)], [None, None])
    population = trainers[0].agent.population
    take_steps_together(trainers, 50)
    second = trainers[1].agent
    n = population.world.n_cells
    assert np.shares_memory(second.model.logits.rows.numpy(), population.model.logits.rows.numpy())
    assert np.array_equal(second.values.all_values().numpy(), population.values.all_values()[n : 2 * n].numpy())
    assert np.array_equal(second.tries, population.tries[1]) and second.tries.sum() == 50


def test_decisions_value_each_option_as_the_plan_does():
    """The values Population.act computes for the options available to the deciding members (one
    computation per option name) and those of the plan's linear map of V (every member's options at
    every state, one sparse product a sweep) are both Q_int(s, o) = r_oᵀ U^o φ(s) + (P^o φ(s))ᵀ θ_int,
    member by member (computed here row by row from the option's tables)."""
    trainers = batch_of_trainers([config("surprise_hel", seed) for seed in (0, 1, 2)], [None] * 3)
    take_steps_together(trainers, 400)
    population = trainers[0].agent.population
    n = population.world.n_cells
    every_cell = [torch.arange(n) for _ in population.members]
    rows, constant, slot, cell, weight = population._option_map(every_cell)
    v_all = population.values.all_values()
    in_plan = constant.index_add(0, slot, weight * v_all[cell])
    plan_values = {}  # (member, cell) -> the plan's values of the options there, in option order
    for row, value in zip(rows.tolist(), in_plan.tolist()):
        plan_values.setdefault(divmod(row, n), []).append(value)
    checked = 0
    for s in range(n):
        members = [b for b, m in enumerate(population.members) if m.available_options(s)]
        available = {b: population.members[b].available_options(s) for b in members}
        now = population.option_values_now(members, np.full(len(members), s))
        for b, values in zip(members, now):
            member = population.members[b]
            r_o = member.intrinsic(torch.arange(n)).mean(1)
            v = member.values.all_values()
            want = []
            for o in available[b]:
                local = o.local[s]
                want.append(float(o.u.rows[local] @ r_o[o.cells] + o.p.rows[local] @ v[o.cells]))
            got = [values[o.name] for o in available[b]]
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)
            np.testing.assert_allclose(sorted(plan_values[b, s]), sorted(want), rtol=1e-5, atol=1e-4)
            checked += len(want)
    assert checked > 10


def test_decisions_read_what_the_population_computed_for_all_deciding_members():
    """Population.act's inputs of each deciding member (Q_int, option values, Q_f where stuck, the untried pairs
    of the override's areas), computed for all of them at once, equal those computed for that member alone."""
    trainers = batch_of_trainers([config("surprise_hel", seed) for seed in (0, 1, 2)], [None] * 3)
    take_steps_together(trainers, 400)
    population = trainers[0].agent.population
    n = population.world.n_cells
    # Where each member has options to weigh; members 0 and 2 stuck (their frontier plan read), 1 not.
    cells = np.array([next(c for c in range(n) if m.available_options(c)) for m in population.members])
    for b in (0, 2):
        population.members[b].last_first_try = -population.config.options.stall_steps
    population._prepare_decisions([0, 1, 2], cells)
    checked = {"q": 0, "options": 0, "frontier": 0, "areas": 0}
    for b, (member, cell) in enumerate(zip(population.members, cells.tolist())):
        alone_q = population.primitive_q(torch.tensor([b * n + cell]))(population.values.all_values())[0]
        torch.testing.assert_close(member.this_step("q", cell), alone_q, rtol=0, atol=0)
        checked["q"] += 1
        options = member.available_options(cell)
        alone = population.option_values_now([b], np.array([cell]))[0]
        assert member.this_step("options", cell) == alone and len(alone) == len(options)
        checked["options"] += 1
        assert (member.this_step("frontier", cell) is not None) == member.stalled == (b != 1)
        if member.stalled:
            alone_f = population.frontier_q(torch.tensor([b * n + cell]))[0]
            torch.testing.assert_close(member.this_step("frontier", cell), alone_f, rtol=0, atol=0)
            checked["frontier"] += 1
        areas = [cell] + [option.goal for option in member.options]
        read = member.area_surprise(areas)  # with the untried pairs of every cell counted for all members at once
        assert member.this_step("untried_cells", cell) is not None and read.max() > 0
        decided, member._now = member._now, {}
        np.testing.assert_array_equal(read, member.area_surprise(areas))  # counted at the areas' cells alone
        member._now = decided
        checked["areas"] += 1
        assert member.this_step("q", cell + 1) is None  # another cell: nothing computed for it
    assert checked == {"q": 3, "options": 3, "frontier": 2, "areas": 3}


def test_only_the_members_that_tried_every_pair_stop_doubting():
    """planning.covered_doubt=false in a population: a member that has tried every pair plans with the model alone
    (Q_int = r + γ E_P[V]), while the member beside it, with a pair left untried, keeps the doubt of its
    little-tried pairs (κ/(n + κ) V_opt); each member's Q_int equals the hand value of its own case."""
    trainers = batch_of_trainers([config("surprise", seed) for seed in (0, 1)], [None] * 2)
    population = trainers[0].agent.population
    assert not population.config.planning.covered_doubt
    n, cell = population.world.n_cells, 3
    population.tries[0] = 2  # member 0: every pair tried twice; member 1 the same but one pair untried
    population.tries[1] = 2
    population.tries[1, n - 1, 0] = 0
    assert population.covered([0, 1]).tolist() == [True, False]
    with torch.no_grad():
        population.values.theta.rows.fill_(3.0)
    gamma, kappa = population.config.planning.gamma, population.config.planning.trust_visits
    v_opt = population.config.intrinsic.initial / (1.0 - gamma)
    q = population.primitive_q(torch.tensor([cell, n + cell]))(population.values.all_values())
    rewards = population.reward(torch.tensor([cell, n + cell]))
    torch.testing.assert_close(q[0], rewards[0] + gamma * 3.0)
    torch.testing.assert_close(q[1], rewards[1] + gamma * (2 / (2 + kappa) * 3.0 + kappa / (2 + kappa) * v_opt))


def test_the_frontier_targets_of_some_members_are_their_rows_of_everyones():
    """Population.frontier_targets for some members (what a decision and a frontier plan ask) equals their rows of
    the table for all, in each of its cases, each by hand: a member that knows an untried pair walks to it; one
    that has tried every pair where it has been but never visited a cell walks to the least-tried pairs of the
    cells next to that one (planning.stall_border); one that has tried every pair of its world has none."""
    trainers = batch_of_trainers([config("surprise", seed) for seed in (0, 1, 2)], [None] * 3)
    population = trainers[0].agent.population
    p, world = population.config.planning, population.world
    assert p.stall_border and p.stall_below == 0
    population.visits[:], population.tries[:] = 1, 2
    population.tries[0, 5, 2] = 0  # member 0: one untried pair
    hidden = int(np.flatnonzero((world.neighbours >= 0).all(1))[0])  # member 1: a cell never visited
    population.visits[1, hidden], population.tries[1, hidden] = 0, 0
    border = world.neighbours[hidden]
    population.tries[1, border, 1] = 1  # the least-tried pairs next to it
    expected = np.zeros_like(population.tries, dtype=bool)
    expected[0, 5, 2] = True
    expected[1, border, 1] = True
    everyone = population.frontier_targets()
    np.testing.assert_array_equal(everyone, expected)
    for members in ([1], [2, 0], [0, 1, 2]):
        np.testing.assert_array_equal(population.frontier_targets(np.array(members)), everyone[members])
    n = world.n_cells
    cells = torch.tensor([5, n + int(border[0]), 2 * n + 5])
    q = population.frontier_q(cells)
    assert q[0, 2] == 1.0 and q[1, 1] == 1.0 and (q[2] < 1.0).all()


def test_what_decisions_read_of_the_options_follows_their_updates():
    """OptionSet.rows_at (the rows a decision at a cell reads, looked up once per cell) holds each available
    option's current U^o φ(s), P^o φ(s) and route after the options update, not those of the last lookup."""
    trainers = batch_of_trainers([config("surprise_hel", 0)], [None])
    take_steps_together(trainers, 400)
    agent = trainers[0].agent
    cells = [c for c in range(agent.world.n_cells) if agent.available_options(c)]
    before = {c: agent.options.rows_at(c).u.copy() for c in cells}
    take_steps_together(trainers, 150)  # through the next option update
    changed = 0
    for c in cells:
        rows = agent.options.rows_at(c)
        assert [o.name for o in rows.options] == [o.name for o in agent.available_options(c)]
        local = [int(o.local[c]) for o in rows.options]
        np.testing.assert_array_equal(rows.u, np.concatenate([o.model_row(s)[0] for o, s in zip(rows.options, local)]))
        np.testing.assert_array_equal(rows.p, np.concatenate([o.model_row(s)[1] for o, s in zip(rows.options, local)]))
        np.testing.assert_array_equal(rows.route_pairs, np.concatenate([o.route_pairs for o in rows.options]))
        changed += len(rows.u) != len(before[c]) or not np.array_equal(rows.u, before[c])
    assert changed > 0  # the update moved what some decision reads


def test_a_replan_of_some_options_forgets_what_was_looked_up_at_their_cells_only():
    """An execution's re-plan updates the options it names (``only``): a decision then reads their new rows
    and where they may start, at every cell of their L^o, and what it looked up elsewhere is kept."""
    trainers = batch_of_trainers([config("surprise_hel", 0)], [None])
    take_steps_together(trainers, 540)  # the options update every 150 steps (FAST): the last at 450
    agent = trainers[0].agent
    cells = [c for c in range(agent.world.n_cells) if agent.available_options(c)]
    looked_up = {c: agent.options.rows_at(c) for c in cells}
    name = min(agent.options.options, key=lambda n: agent.options.options[n].size)
    replanned = agent.options.options[name]
    before = replanned.u.rows.clone()
    agent.population.update_options([0], [{name}])
    assert not torch.equal(before, replanned.u.rows)  # the re-plan moved U^o
    inside = set(replanned.cells.tolist())
    kept = 0
    for c in cells:
        rows = agent.options.rows_at(c)
        assert [o.name for o in rows.options] == [
            o for o in agent.options.options if agent.options.options[o].available(c)
        ]
        local = [int(o.local[c]) for o in rows.options]
        np.testing.assert_array_equal(rows.u, np.concatenate([o.model_row(s)[0] for o, s in zip(rows.options, local)]))
        np.testing.assert_array_equal(rows.p, np.concatenate([o.model_row(s)[1] for o, s in zip(rows.options, local)]))
        np.testing.assert_array_equal(rows.route_pairs, np.concatenate([o.route_pairs for o in rows.options]))
        kept += c not in inside and rows is looked_up[c]
    assert kept > 0
    for option in agent.options:  # the columns where P^o has mass (kept between its updates) are its current ones
        ends = np.flatnonzero((option.p_table().numpy() != 0).any(0))
        assert np.array_equal(option.end_cells().numpy(), ends) and len(ends)
    before = replanned.end_cells().numpy()
    never = int(np.setdiff1d(np.arange(replanned.size), before)[0])  # a column where it cannot end
    with torch.no_grad():  # written by hand, not by an update: found again too
        replanned.p.rows[:, never] = 0.5
    assert never in replanned.end_cells().tolist() and never not in before


def test_a_run_that_has_tried_every_pair_decides_as_if_it_computed_what_it_skips(monkeypatch):
    """Once a member has tried every pair, its decisions skip two computations whose result is known:
    Q_f of the frontier plan (no pair to walk to, V_f = 0: it is 0) and the share of untried pairs of
    every area (0). Both are 0 when computed, and the runs are the same to the bit without the skips."""

    def run(skip: bool) -> list[Trainer]:
        trainers = batch_of_trainers([config("surprise_hel", seed) for seed in (0, 1)], [None, None])
        if not skip:
            monkeypatch.setattr(Population, "_nowhere_to_walk", lambda self, members: [False] * len(members))
            counted = ExplorationAgent.area_surprise

            def counted_anew(self, cells):  # from the tries at the areas' cells, not the decision's counts
                self._now.pop("untried_cells", None)
                return counted(self, cells)

            monkeypatch.setattr(ExplorationAgent, "area_surprise", counted_anew)
        take_steps_together(trainers, 2200)  # every pair tried by about 1,500 steps; stuck 200 steps later
        monkeypatch.undo()
        return trainers

    skipped = run(skip=True)
    population = skipped[0].agent.population
    assert population.covered([0, 1]).all() and all(t.agent.stalled for t in skipped)
    assert population._nowhere_to_walk([0, 1]) == [True, True]
    every_cell = torch.arange(2 * population.world.n_cells)
    assert torch.equal(population.frontier_q(every_cell), torch.zeros(len(every_cell), 4))
    agent = skipped[0].agent
    agent._now = {}
    assert not agent.area_surprise(list(range(agent.world.n_cells))).any()
    assert [fingerprint(t) for t in run(skip=False)] == [fingerprint(t) for t in skipped]


def test_option_sets_updated_together_equal_each_updated_alone():
    """update_together over members with different option sets, data and ``only``: every option's
    tables, policy and where it may start equal those of its set updated on its own."""
    agents = []
    for seed in (0, 1, 2):
        trainer = Trainer(config("surprise_hel", seed))
        trainer.take_steps(300)
        agents.append(trainer.agent)
    agents[1].options.discover_all()  # more options than the others, some never learned
    only = [None, None, {name for name in list(agents[2].options.options)[:1]}]
    copies = [copy.deepcopy(agent.options) for agent in agents]
    for agent, options, names in zip(agents, copies, only):
        options.update(agent.model, agent.tries, agent.replay.transitions(), only=names)
    update_together(
        [a.options for a in agents], [a.model for a in agents], [a.tries for a in agents],
        [a.replay.transitions() for a in agents], only,
    )  # fmt: skip
    compared = 0
    for agent, alone in zip(agents, copies):
        for name, option in agent.options.options.items():
            other = alone.options[name]
            for mine, theirs in [(option.u.rows, other.u.rows), (option.p.rows, other.p.rows),
                                 (option.values.rows, other.values.rows)]:  # fmt: skip
                assert torch.equal(mine, theirs), name
            assert np.array_equal(option.policy, other.policy) and np.array_equal(option.startable, other.startable)
            compared += option.learned
    assert compared >= 5


def test_a_members_checkpoint_holds_its_own_rows_only(tmp_path):
    """A member's tables are views of the population's: its checkpoint must copy its rows, not
    save the storage of all members (25 members made every checkpoint 25 times too large)."""
    alone = Trainer(config("surprise", 0), tmp_path / "alone")
    together = batch_of_trainers(
        [config("surprise", seed) for seed in range(4)], [tmp_path / f"m{i}" for i in range(4)]
    )
    for t in [alone, *together]:
        t.run_dir.mkdir()
    alone.take_steps(50)
    take_steps_together(together, 50)
    alone.checkpoint()
    together[2].checkpoint()
    single, member = ((t.run_dir / "checkpoint.pt").stat().st_size for t in (alone, together[2]))
    assert member < 1.2 * single


def test_a_members_cut_off_plans_go_through_its_checkpoint_to_its_own_row():
    """explore/cut_off_plans is a population array read per member: a member's checkpoint holds its own count and
    loading it sets that member's row alone (and an older checkpoint without it reads 0)."""
    source = batch_of_trainers([config("surprise", seed) for seed in (0, 1)], [None, None])
    source[0].agent.population.cut_off_plans[:] = [2, 5]
    state = source[1].agent.state_dict()
    target = batch_of_trainers([config("surprise", seed) for seed in (0, 1)], [None, None])
    target[0].agent.load_state_dict(state)
    assert target[0].agent.population.cut_off_plans.tolist() == [5, 0]
    del state["cut_off_plans"]
    target[1].agent.population.cut_off_plans[1] = 7
    target[1].agent.load_state_dict(state)
    assert target[1].agent.cut_off_plans == 0 and target[0].agent.cut_off_plans == 5


def test_a_population_refuses_runs_of_different_methods_in_one_line():
    with pytest.raises(ValueError, match=r"differ in model\.lr .*only seed and run\.\* may"):
        batch_of_trainers([config("surprise", 0), config("surprise", 1, "model.lr=0.5")], [None, None])
    world = Trainer(config("surprise", 0)).world
    with pytest.raises(ValueError, match="needs one-hot features"):
        Population([config("surprise", s, "model.features=compact") for s in (0, 1)], world)


def test_a_member_of_a_larger_population_does_not_learn_alone():
    trainers = batch_of_trainers([config("surprise", seed) for seed in (0, 1)], [None, None])
    with pytest.raises(RuntimeError, match="use Population.observe"):
        trainers[0].agent.observe(trainers[0].cell, 0, trainers[0].cell)
    with pytest.raises(ValueError, match="every member of the population, in order"):
        take_steps_together(trainers[::-1], 1)


def sweep_runs(out: Path, explorer: str, seeds: int):
    overrides = [
        f"sweep.out_dir={out}", f"sweep.seeds={seeds}", f"sweep.explorers=[{explorer}]",
        "train.run.total_steps=400", "train.run.checkpoint_every=200", "train.eval.every=100",
        "train.options.every=150", "train.eval.images=false",
    ]  # fmt: skip
    return plan_runs(load_config(SweepConfig, SMOKE_SWEEP, overrides))


def test_batches_go_seed_block_by_seed_block_over_the_explorers(tmp_path):
    """Batches hold one explorer each, and the first batch of every explorer comes before the second
    of any, so that a sweep stopped early has the same seeds of every explorer."""
    overrides = [f"sweep.out_dir={tmp_path}", "sweep.seeds=3", "sweep.explorers=[count,random]"]
    runs = plan_runs(load_config(SweepConfig, SMOKE_SWEEP, overrides))
    work = batches(runs, 2)
    assert [[(r.explorer, r.seed) for r in batch] for batch in work] == [
        [("count", 0), ("count", 1)], [("random", 0), ("random", 1)], [("count", 2)], [("random", 2)]
    ]  # fmt: skip


def final_metrics(runs) -> list[dict]:
    return [json.loads((Path(run.run_dir) / "final_metrics.json").read_text()) for run in runs]


def test_a_killed_batch_resumes_exactly_even_with_its_members_at_different_steps(tmp_path):
    """A batch of three killed after its checkpoints at step 200 goes on from them; one member whose
    checkpoint is lost starts again alone, as a batch of its own: every run ends as the same runs
    on their own end."""
    alone = sweep_runs(tmp_path / "alone", "surprise_hel", 3)
    for run in alone:
        execute([run])
    expected = final_metrics(alone)

    runs = sweep_runs(tmp_path / "batched", "surprise_hel", 3)
    assert batches(runs, 2) == [runs[:2], runs[2:]]

    class Killed(Exception):
        pass

    def kill_at_300(name, start, step):
        if step == 300:
            raise Killed

    with pytest.raises(Killed):
        execute(runs, kill_at_300)
    assert all((Path(run.run_dir) / "checkpoint.pt").exists() for run in runs)
    assert not any((Path(run.run_dir) / "final_metrics.json").exists() for run in runs)
    (Path(runs[1].run_dir) / "checkpoint.pt").unlink()  # this one starts over
    seen = []
    assert execute(runs, lambda name, start, step: seen.append((name, start, step))) == expected
    assert final_metrics(runs) == expected
    starts = {name: start for name, start, _ in seen}
    assert starts == {runs[0].name: 200, runs[1].name: 0, runs[2].name: 200}


@pytest.mark.parametrize("walk_gamma", [None, 0.9])
def test_the_nearest_plan_walks_to_the_pair_best_worth_its_distance(walk_gamma):
    """planning.covered_plan=nearest by hand: a member that has tried every pair of FourRooms, each seen to go only
    where the world's move goes, with r at the floor everywhere but one pair (0.5): its discounts are γ^d, d the
    fewest moves between cells (breadth-first on world.move), Q_n(s, a) is γ^(1 + d(s', target)) · 0.5 for the
    cell s' a move leads to, the greedy choice steps along a shortest way from every cell, and once the pair is
    tried its pull is gone at once (Q_n reads r of now). γ is planning.walk_gamma where set (0.9), else γ = 0.99."""
    setting = "null" if walk_gamma is None else walk_gamma
    trainers = batch_of_trainers(
        [config("surprise", 0, "planning.covered_plan=nearest", f"planning.walk_gamma={setting}")], [None]
    )
    population = trainers[0].agent.population
    world, floor = population.world, population.config.intrinsic.floor
    gamma = 0.99 if walk_gamma is None else walk_gamma  # by hand: planning.gamma is 0.99
    assert population.config.planning.gamma == 0.99
    n = world.n_cells
    population.visits[:], population.tries[:] = 1, 1
    population.seen_cells[:], population.seen_counts[:] = -1, 0
    population.seen_cells[:, 0], population.seen_counts[:, 0] = world.move.reshape(-1), 1
    population.discounts[0] = None  # the tables were set by hand
    target, action = 40, int(np.flatnonzero(world.move[40] != 40)[0])  # a move out of the target cell
    table = population.reward.table
    bias = table.linear.bias.detach()
    with torch.no_grad():
        table.rows[:] = floor - bias
        table.rows[target, action] = 0.5 - bias[action]
    distance = np.full(n, n)  # the fewest moves from each cell to the target
    distance[target] = 0
    for _ in range(n):
        distance = np.minimum(distance, distance[world.move].min(1) + 1)
    np.testing.assert_allclose(population.move_discounts(0)[:, target], gamma**distance, rtol=1e-5)
    far = int(np.argmax(distance))
    q = population.nearest_q(np.array([far]))[0].numpy()
    np.testing.assert_allclose(q, 0.5 * gamma ** (1 + distance[world.move[far]]), rtol=1e-5)
    for cell in np.flatnonzero(distance > 0):  # from every cell, one step closer (a chance choice would stray)
        chosen = int(population.act(np.array([cell]))[0])
        assert distance[world.move[cell, chosen]] == distance[cell] - 1, cell
    step = int(population.act(np.array([far]))[0])
    assert int(population.act(np.array([target]))[0]) == action
    after = int(world.move[target, action])
    population.observe(np.array([target]), np.array([action]), np.array([after]))
    assert population.discounts[0] is not None  # a move it knew: no new way, the discounts stand
    population.count_seen(0, np.array([far]), np.array([step]), np.array([far]))  # a bump: no new way either
    assert population.discounts[0] is not None
    population.count_seen(0, np.array([far]), np.array([step]), np.array([target]))  # a way it did not know
    assert population.new_moves[0] == [(far, target)]
    assert population.move_discounts(0)[far, target] == pytest.approx(gamma)
    assert float(population.reward.every_pair()[target, action]) < 0.5
    assert float(population.nearest_q(np.array([after])).max()) < 0.5 * gamma**2 * 0.01


@settings(max_examples=25, deadline=None)
@given(st.data())
def test_the_walks_discounts_kept_up_move_by_move_are_those_of_a_new_search(data):
    """Population.move_discounts brought up to date with each move a member shows after they were built equals, to
    the bit, a breadth-first search over every move shown, for any moves in any order: a few known first (each cell's
    own move out, a chain with ways unknown between its parts), then moves to any cell (slips, one-way shortcuts)."""
    trainers = batch_of_trainers([config("surprise", 0, "planning.covered_plan=nearest")], [None])
    population = trainers[0].agent.population
    world, n = population.world, population.world.n_cells
    population.seen_cells[:], population.seen_counts[:] = -1, 0
    cell = st.integers(0, n - 1)
    first = data.draw(st.lists(st.tuples(cell, st.integers(0, N_ACTIONS - 1)), min_size=1, max_size=60))
    for s, a in first:
        population.count_seen(0, np.array([s]), np.array([a]), np.array([world.move[s, a]]))
    population.move_discounts(0)  # built by a search
    move = st.tuples(cell, st.integers(0, N_ACTIONS - 1), cell).filter(lambda m: m[0] != m[2])
    later = data.draw(st.lists(move, min_size=1, max_size=30))
    for s, a, to in later:
        population.count_seen(0, np.array([s]), np.array([a]), np.array([to]))
        if data.draw(st.booleans()):  # read between moves, or after several
            population.move_discounts(0)
    kept_up, steps = population.move_discounts(0).copy(), population.move_steps[0].copy()
    population.discounts[0] = None
    np.testing.assert_array_equal(population.move_discounts(0), kept_up)
    np.testing.assert_array_equal(population.move_steps[0], steps)
    assert (kept_up > 0).sum() > n  # some ways are known


def test_each_member_walks_to_its_own_nearest_pair(monkeypatch):
    """planning.covered_plan=nearest (the default) in a population: members that have tried every pair walk by their
    own experience's discounts and rewards (global cells b·n + s), so two runs stepped together past the step at
    which both tried every pair end with the numbers each has alone — and the walk really decided their steps."""
    seeds, steps = [0, 1], 2200  # every pair tried by about 1,500 steps (the run above)
    alone = []
    for seed in seeds:
        trainer = Trainer(config("surprise", seed))
        trainer.take_steps(steps)
        alone.append(fingerprint(trainer))
    together = batch_of_trainers([config("surprise", seed) for seed in seeds], [None] * len(seeds))
    walked = []
    nearest_q = Population.nearest_q

    def spied(self, cells):
        walked.extend((np.asarray(cells) // self.world.n_cells).tolist())
        return nearest_q(self, cells)

    monkeypatch.setattr(Population, "nearest_q", spied)
    take_steps_together(together, steps)
    assert together[0].agent.population.covered().all()
    assert walked.count(0) > 100 and walked.count(1) > 100  # both members' late steps went by the walk
    assert [fingerprint(t) for t in together] == alone


def test_a_member_that_walks_to_the_nearest_pair_is_planned_no_more(monkeypatch):
    """planning.covered_plan=nearest: once a member has tried every pair it decides by Q_n alone, so a population's
    decisions compute Q_int, option values and the decision backup only for the members that have not (member 1 of
    two, here), and its plans sweep only their values: member 0's V stays as it was (its residual reads NaN: no plan),
    member 1's moves. A covered member whose option ended within its step (no decision prepared) walks by Q_n too."""
    trainers = batch_of_trainers([config("surprise_hel", seed) for seed in (0, 1)], [None, None])
    take_steps_together(trainers, 300)  # options learned (options.every = 150 here)
    population = trainers[0].agent.population
    world, n = population.world, population.world.n_cells
    population.visits[0], population.tries[0] = 1, 1  # member 0 has tried every pair (by hand)
    pairs = slice(0, n * 4)
    population.seen_cells[pairs], population.seen_counts[pairs] = -1, 0
    population.seen_cells[pairs, 0], population.seen_counts[pairs, 0] = world.move.reshape(-1), 1
    assert population.walks_nearest().tolist() == [True, False]
    read_q, read_options, walked = [], [], []
    primitive_q, option_values_now, nearest_q = (
        Population.primitive_q,
        Population.option_values_now,
        Population.nearest_q,
    )

    def spied_q(self, cells, dense=True):
        read_q.extend(np.unique(cells.numpy() // n).tolist())
        return primitive_q(self, cells, dense)

    def spied_options(self, members, cells):
        read_options.extend(members)
        return option_values_now(self, members, cells)

    def spied_walk(self, cells):
        walked.extend((np.asarray(cells) // n).tolist())
        return nearest_q(self, cells)

    monkeypatch.setattr(Population, "primitive_q", spied_q)
    monkeypatch.setattr(Population, "option_values_now", spied_options)
    monkeypatch.setattr(Population, "nearest_q", spied_walk)
    population.members[1].options.discover_all()
    population.update_options()
    cell = next(c for c in range(n) if population.members[1].available_options(c))  # member 1 weighs options there
    cells = np.array([cell, cell])
    values_before = population.values.all_values().clone()
    population.act(cells)
    assert set(read_q) == {1} and read_options == [1] and walked == [0]
    after_decision = population.values.all_values()
    assert torch.equal(after_decision[:n], values_before[:n])  # no backup of member 0's decision
    with torch.no_grad():
        population.values.theta.rows.zero_()  # both members' V from 0: a plan moves the values it sweeps
    zeroed = population.values.all_values().clone()
    population.plan(cells)
    after_plan = population.values.all_values()
    assert torch.equal(after_plan[:n], zeroed[:n]) and not torch.equal(after_plan[n:], zeroed[n:])
    assert np.isnan(population.members[0].planning_residual) and np.isfinite(population.members[1].planning_residual)
    walker, planner = population.members
    walker._now, planner._now = {}, {}
    q_n = walker.nearest_q(int(cells[0]))
    assert q_n is not None and torch.equal(q_n, population.nearest_q(cells[:1])[0])
    assert planner.nearest_q(int(cells[1])) is None
