"""Options: Eqs. 19–20 by hand, option models against dynamic programming, learned options
reaching their goals in the true world, discovery, nested execution."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from hel_torch.config import OptionsConfig, TrainConfig
from hel_torch.configtools import load_config
from hel_torch.envs import World
from hel_torch.envs.household import PickPlaceSimulator
from hel_torch.experiments.option_check import option_chain_value
from hel_torch.experiments.plan import make_task_env
from hel_torch.experiments.train import Trainer
from hel_torch.learning.features import FeatureLinear, OneHotFeatures
from hel_torch.learning.transition_model import TransitionModel
from hel_torch.planning.plan_config import PlanConfig
from hel_torch.skills.option_model import uom_targets
from hel_torch.skills.options import OptionSet, initiation_set, resolve_routes, simulate_option

# -- Eqs. 19 and 20: one TD step by hand ---------------------------------------------------------
U_ROWS = [[0.5, 0.1, 0.0], [0.2, 0.3, 0.1], [0.0, 0.0, 1.0]]  # U φ(s) for s = 0, 1, 2
P_ROWS = [[0.0, 0.2, 0.1], [0.1, 0.0, 0.4], [0.0, 0.0, 0.0]]


@pytest.mark.parametrize(
    "next_state, beta, expected_u0, expected_p0",
    [
        # s_{t+1} = 1 continues: U target φ0 + 0.9·Uφ1 = [1.18, .27, .09]; P target 0.9·Pφ1 = [.09, 0, .36]
        (1, 0.0, [0.84, 0.185, 0.045], [0.045, 0.1, 0.23]),
        # s_{t+1} = 2 terminates: U target φ0 = [1, 0, 0]; P target 0.9·φ2 = [0, 0, .9]
        (2, 1.0, [0.75, 0.05, 0.0], [0.0, 0.1, 0.5]),
    ],
)
def test_one_td_step_of_eqs_19_and_20(next_state, beta, expected_u0, expected_p0):
    gamma, eta = 0.9, 0.5
    u, p = (FeatureLinear(OneHotFeatures(3), 3) for _ in range(2))
    with torch.no_grad():
        u.rows.copy_(torch.tensor(U_ROWS))
        p.rows.copy_(torch.tensor(P_ROWS))
    s_t = torch.tensor([0])
    at_next = torch.eye(3)[[next_state]]  # the one successor, with weight γ
    u_target, p_target = uom_targets(
        torch.eye(3)[s_t], gamma * (1 - beta) * at_next, gamma * beta * at_next, u.rows, p.rows
    )
    u.sgd_step(s_t, u(s_t) - u_target, eta)
    p.sgd_step(s_t, p(s_t) - p_target, eta)
    torch.testing.assert_close(u.rows[0], torch.tensor(expected_u0))
    torch.testing.assert_close(p.rows[0], torch.tensor(expected_p0))
    torch.testing.assert_close(u.rows[1:], torch.tensor(U_ROWS[1:]))  # only φ(s_t)'s column moves


# -- option models against dynamic programming ---------------------------------------------------
def true_model(world):
    return TransitionModel.exact(world)


@pytest.mark.parametrize("name", ["H1", "H3"])
def test_option_models_match_dynamic_programming(name):
    """FourRooms, the true model: after learning, the option's policy is held fixed and U^o φ(s),
    P^o φ(s) learned by TD equal (I − C)^{-1} φ and (I − C)^{-1} S from DP, within 1e-3."""
    world = World.from_map("fourrooms")
    gamma = 0.9
    options = OptionSet(world, 6, gamma, successors=6, iterations=200, model_iterations=400, lr=1.0, min_value=0.0)
    world_options = options
    assert world_options.discover(world.subgoals[name]) is not None
    options.update(true_model(world))
    option = options.options[name]
    acting = option.states.numpy()
    assert option.startable[acting].all()  # with the true model, every cell of I^o knows the way
    q = world.transition_matrix()[np.ix_(option.cells, range(4), option.cells)]  # [L, 4, L]
    step = gamma * q[acting, option.policy[acting]]  # [A, L]: the fixed policy's γ·Q
    beta = option.beta.numpy()
    continues = step * (1 - beta)[None, :]
    stops = step * beta[None, :]
    inverse = np.linalg.inv(np.eye(len(acting)) - continues[:, acting])
    u_dp = inverse @ np.eye(option.size)[acting]
    p_dp = inverse @ stops
    np.testing.assert_allclose(option.u.rows[acting].numpy(), u_dp, atol=1e-3)
    np.testing.assert_allclose(option.p.rows[acting].numpy(), p_dp, atol=1e-3)
    # The occupancy includes the start (≥ 1 at s), and the termination mass is E[γ^k] < 1.
    assert (np.diag(u_dp[:, acting]) >= 1).all() and (p_dp.sum(1) < 1).all()


def test_initiation_sets():
    world = World.from_map("household_10x10")
    door = initiation_set(world, "D1", radius=6)  # rooms 1 and 4 and their doorways: D1, D2 (1-2), D6 (4-5)
    assert set(np.unique(world.cell_room[door])) == {0, 1, 4} and door.sum() == 200 + 3
    assert {int(c) for c in np.flatnonzero(door & (world.cell_room == 0))} == {
        world.subgoals[d] for d in ("D1", "D2", "D6")
    }
    goal = initiation_set(world, "g5", radius=6)  # room 5 and, one doorway away, rooms 2, 4, 8 (5–6 is solid)
    assert set(np.unique(world.cell_room[goal])) == {0, 2, 4, 5, 8}
    doors_inside = {int(c) for c in np.flatnonzero(goal & (world.cell_room == 0))}
    assert doors_inside == {world.subgoals[d] for d in ("D1", "D2", "D3", "D4", "D6", "D7", "D9", "D10")}
    assert goal.sum() == 4 * 100 + 8
    assert not (door & ~initiation_set(world, "g4", radius=6)).any()  # D1 may be called inside g4
    fourrooms = World.from_map("fourrooms")
    hallway = initiation_set(fourrooms, "H1", 6)  # rooms 1 and 2 and the hallways of either
    assert set(np.unique(fourrooms.cell_room[hallway])) == {0, 1, 2}
    assert set(np.flatnonzero(hallway & (fourrooms.cell_room == 0))) == {25, 51, 62}


@pytest.mark.parametrize("doorways", [True, False])
def test_chains_of_the_exact_options_solve_the_paper_task_optimally(doorways, monkeypatch):
    """Pickup-and-Place on household 10x10 (object at g5, destination g9, from (1, 1)), with every
    option planned in the true model and the options as the only choices: the best chain is worth
    V* = -55.7 (exact DP over primitives), because a door option may start at the doorways of its
    rooms, where the last option ended. With the initiation sets of the reading before (no doorway
    in a door option's) it is about 29 steps worse."""
    config = load_config(PlanConfig, "configs/plan_10x10.yaml")
    env = make_task_env(config)
    env.reset(seed=0)
    world, task = env.world, config.task
    if not doorways:  # the reading before: a door option's two rooms; a goal's rooms and its own room's doorways

        def rooms_only(world, name, radius):
            home = world.room(world.subgoals[name])
            links = [d for d, linked in world.doors.items() if home in linked]
            rooms = world.doors[name] if name in world.doors else {r for d in links for r in world.doors[d]}
            mask = np.isin(world.cell_room, sorted(rooms))
            if name not in world.doors:
                mask[[world.subgoals[d] for d in links]] = True
            return mask

        monkeypatch.setattr("hel_torch.skills.options.initiation_set", rooms_only)
    options = OptionSet.from_config(world, OptionsConfig(model_learning="simulated"), 0.99)
    options.discover_all().update(TransitionModel.exact(world))
    start = world.start_cell
    values = option_chain_value(options, world.subgoals[task.object_at], world.subgoals[task.destination], -1.0, 10.0)
    simulator = PickPlaceSimulator.from_env(env)
    optimal = simulator.optimal_return(simulator.state_of_env(env), task.max_steps)
    assert optimal == pytest.approx(-55.75, abs=0.01)
    if doorways:
        assert values[0, start] == pytest.approx(optimal, abs=0.1)
    else:
        assert values[0, start] < optimal - 25


# -- learning in the world -----------------------------------------------------------------------
def train(env_id, steps, seed=0, agent="surprise_hel", overrides=()):
    """Run an explorer, recording at each step the options that exist and the execution stack."""
    overrides = [f"env.id={env_id}", f"agent={agent}", f"seed={seed}", "run.progress=false", *overrides]
    config = load_config(TrainConfig, None, overrides)
    trainer = Trainer(config)
    agent, cell = trainer.agent, trainer.cell
    world = trainer.world
    record = {"first_visit": {}, "created": {}, "stacks": [], "cells": [cell], "frames": []}
    for step in range(1, steps + 1):
        action = agent.act(cell)
        record["stacks"].append(tuple(id(f) for f in agent.explorer.stack))
        record["frames"].extend(agent.explorer.stack)  # kept alive, so an id names one frame
        cell, *_ = trainer.env.step(action)
        agent.observe(record["cells"][-1], action, cell)
        record["cells"].append(cell)
        for name, goal in world.subgoals.items():
            if goal == cell:
                record["first_visit"].setdefault(name, step)
        for name in agent.options.options:
            record["created"].setdefault(name, step)
    agent.options.update(agent.model, agent.tries, agent.replay.transitions())
    return trainer, record


@pytest.fixture(scope="module")
def household():
    return train("hel_torch/HouseholdExplore-10x10-v0", 15_000)


@pytest.fixture(scope="module")
def household_random():
    """Random launches an option at a decision with probability |O| / (4 + |O|), so nested executions
    are many; Surprise-HEL's override launches an option only to an area it has not measured.
    Seed 1: on seed 0 the walk never leaves the room of g2 in 8,000 steps (random launches g2, which
    brings it back, at about one decision in five there), so no door option is ever on its way."""
    return train("hel_torch/HouseholdExplore-10x10-v0", 8_000, seed=1, agent="random")


@pytest.fixture(scope="module")
def fourrooms_run():
    return train("hel_torch/FourRooms-v0", 5_000)


@pytest.mark.parametrize("run", ["fourrooms_run", "household"])
def test_learned_options_reach_their_goals(run, request):
    """Each option, from every cell where it may start, 10 executions in the true world (slip
    0.2, nested options included). Every execution ends where β^o = 1 (at the goal, outside I^o,
    or where the option knows no way and hands back), never at the step cap. From the cells where
    the option is confident (V_o ≥ 0.5: by its model it reaches the goal, discounted, with at
    least that), ≥ 90% end at the goal for each option and ≥ 97% over all options. An option may
    also start where V_o is lower (down to ``options.min_value``): there it is a long shot by its
    own account (on household seed 0, g4 from cells of V_o ≈ 0.06–0.24 succeeds 84% of the time),
    so there we ask only that it does not do worse than its value says, less 0.1. We also ask
    that, over all options, the cells where options may start cover most (≥ 60%) of the
    initiation-set cells the agent has visited: the bar is not met by shrinking options."""
    trainer, _ = request.getfixturevalue(run)
    agent, world = trainer.agent, trainer.world
    rng = np.random.default_rng(0)
    assert len(agent.options) >= 4
    covered = visited_total = 0
    confident_successes = []
    for option in agent.options:
        visited = [c for c in np.flatnonzero(option.initiation) if agent.visits[c] > 0 and c != option.goal]
        starts = [int(c) for c in visited if option.available(int(c))]
        covered, visited_total = covered + len(starts), visited_total + len(visited)
        if not starts:
            continue
        value = option.values.rows[option.local[starts], 0].numpy()
        runs = [simulate_option(option, c, agent.options.options, world, rng, 400) for c in starts for _ in range(10)]
        assert all(option.terminates(end) and steps < 400 for end, steps in runs), option.name
        success = (np.array([end for end, _ in runs]) == option.goal).reshape(len(starts), 10).mean(1)
        assert success.mean() >= value.mean() - 0.1, (option.name, success.mean(), value.mean())
        if (value >= 0.5).any():
            confident = success[value >= 0.5].mean()
            assert confident >= 0.9, (option.name, confident)
            confident_successes.append(confident)
    assert np.mean(confident_successes) >= 0.97
    assert covered >= 0.6 * visited_total, (covered, visited_total)


def test_each_option_is_created_once_at_the_first_visit_of_its_subgoal(household):
    trainer, record = household
    assert record["created"] == record["first_visit"]
    unvisited = set(trainer.world.subgoals) - set(record["first_visit"])
    assert not unvisited & set(trainer.agent.options.options)
    assert len(trainer.agent.options) == len(record["first_visit"]) > 0


def test_options_call_options_and_nested_execution_ends_cleanly(household_random):
    """Some goal option's policy calls a doorway option; nested executions happened; every
    execution's length equals the steps it spent on the stack; the stack empties."""
    trainer, record = household_random
    agent = trainer.agent
    callers = [o for o in agent.options if any(c >= 4 for c in o.policy_by_cell().values())]
    assert callers, "no option's policy calls another option"
    stacks = record["stacks"]
    assert max(len(s) for s in stacks) >= 2, "no nested execution happened"
    # Frame ids on the stack at each step: a frame's steps are the steps it was on the stack.
    lifetimes: dict[int, int] = {}
    for stack in stacks:
        for frame in stack:
            lifetimes[frame] = lifetimes.get(frame, 0) + 1
    executions = sum(o.stats.executions for o in agent.options)
    running = len(agent.explorer.stack)
    assert len(lifetimes) == executions + running
    assert sum(lifetimes.values()) == sum(o.stats.steps for o in agent.options) + sum(
        f.steps for f in agent.explorer.stack
    )
    # Nothing lost or counted twice: every step was taken either by the top-level policy or
    # inside exactly one outermost option execution.
    outermost = sum(1 for s in stacks if s)
    primitive_steps = sum(1 for s in stacks if not s)
    assert outermost + primitive_steps == len(stacks) == agent.steps


def test_initiation_set_on_a_map_without_rooms():
    from hel_torch.envs import parse_map

    text = "#######\n#S....#\n#.....#\n#...1.#\n#######\n\n1 goal g1\n"
    world = World(parse_map(text, name="open.txt"))
    assert world.n_rooms == 1
    mask = initiation_set(world, "g1", radius=2)
    goal_rc = world.cell_rc[world.subgoals["g1"]]
    distance = np.abs(world.cell_rc - goal_rc).sum(1)
    np.testing.assert_array_equal(mask, distance <= 2)


def test_routes_resolve_calls_of_calls_by_hand():
    """resolve_routes on three hand-made options over global cells 0–5: A calls B at cells 1–2, B calls C
    at cell 2, C takes primitives. A's route is the primitive the innermost running option takes at each
    cell (at cell 2 C's, through B); -1 where A does not act. Given in any order, inner options resolve first."""

    def option(name, cells, policy, inner):
        cells = np.array(cells)
        local = np.full(6, -1)
        local[cells] = np.arange(len(cells))
        initiation = np.zeros(6, dtype=bool)
        initiation[cells] = True
        return SimpleNamespace(name=name, cells=cells, local=local, initiation=initiation,
                               policy=np.array(policy), inner=inner, route=None)  # fmt: skip

    a = option("A", [0, 1, 2, 3, 4], [0, 4, 4, 3, -1], ["B"])
    b = option("B", [1, 2, 3], [2, 4, 1], ["C"])
    c = option("C", [2, 3], [3, 0], [])
    resolve_routes({"A": a, "B": b, "C": c})
    assert c.route.tolist() == [3, 0]
    assert b.route.tolist() == [2, 3, 1]  # at cell 2 B calls C, which goes 3
    assert a.route.tolist() == [0, 2, 3, 3, -1]  # cell 1: B's 2; cell 2: B calls C: 3


@pytest.mark.parametrize("hope", [0.0, 0.9])
def test_an_untried_move_is_hoped_to_lead_where_the_state_was_seen_to_lead(hope):
    """options.untried_hope by hand, on a room without walls inside, g1's goal G at (4, 6), γ = 0.99,
    a replay of two pairs: at a = (3, 6) 'up' was taken 4 times, 3 to c = (2, 6) and once, a slip,
    into G; at d = (3, 5) 'right' once, to a; nothing else was tried. With h = 0.9, a's three untried
    moves are worth at least h·γ·max(V(c), V(G)) = hγ (G was seen from a; the untrained model's guess is
    less) against γ(¾V(c) + ¼) ≈ γ/4 for 'up' (V(c) ≈ 0: nothing was tried there, nothing seen from
    it, so only the model's guess, near nothing), so V(a) = hγ and the policy takes the first untried move
    (down); at d the tried move is worth γV(a) = hγ² against h·γ·V(a) = h²γ² for the untried ones: it
    is kept. Without hope (h = 0) the untried pairs get the untrained model's guess, near nothing:
    the policy at a waits for the slip (up), V(a) ≈ γ/4. Either way U^o and P^o learn what the policy
    does in the model, where an untried move leads nowhere it knows."""
    from hel_torch.envs import parse_map

    rows = ["S" + "." * 11] + ["." * 12] * 2 + ["." * 5 + "1" + "." * 6] + ["." * 12] * 4
    text = "\n".join(["#" * 14, *(f"#{row}#" for row in rows), "#" * 14]) + "\n\n1 goal g1\n"
    world = World(parse_map(text, name="open.txt"))  # 96 cells: an untrained model guesses 1/96 each
    gamma = 0.99
    goal, a, c, d = world.subgoals["g1"], world.cell(3, 6), world.cell(2, 6), world.cell(3, 5)
    cells = np.array([a, a, a, a, d])
    actions = np.array([0, 0, 0, 0, 3])
    next_cells = np.array([c, c, c, goal, a])
    tries = np.zeros((world.n_cells, 4), dtype=np.int64)
    np.add.at(tries, (cells, actions), 1)
    config = OptionsConfig(radius=2, iterations=500, model_iterations=2000, value_tolerance=1e-9,
                           model_tolerance=1e-9, untried_hope=hope)  # fmt: skip
    options = OptionSet.from_config(world, config, gamma)  # the setting as a run passes it
    options.discover(goal)
    option = options.options["g1"]
    model = TransitionModel(OneHotFeatures(world.n_cells), world.n_cells, 4, lr=1.0)  # untrained: uniform
    options.update(model, tries=tries, transitions=(cells, actions, next_cells))
    value = option.value_table().numpy()
    at = option.local
    if hope:
        assert value[at[a]] == pytest.approx(hope * gamma, abs=1e-6)
        assert option.policy[at[a]] == 1  # the first of the untried moves
        assert value[at[d]] == pytest.approx(hope * gamma**2, abs=1e-6)
        assert option.policy[at[d]] == 3
        assert value[at[c]] == pytest.approx(0.0, abs=0.02)
    else:
        assert value[at[a]] == pytest.approx(gamma / 4, abs=0.02)
        assert option.policy[at[a]] == 0
        assert value[at[d]] == pytest.approx(gamma**2 / 4, abs=0.02)
    p_goal = option.p_table()[at[a], at[goal]].item()
    assert p_goal == pytest.approx(gamma / 4 if not hope else 0.0, abs=0.02)


@pytest.mark.parametrize("kappa", [0.0, 1.0])
def test_a_move_tried_once_keeps_part_of_the_hope(kappa):
    """options.hope_visits κ_h by hand, on the room of the test above (G at (4, 6), γ = 0.99, h = 0.9):
    at a = (3, 6), right above G, every move was tried: down, the direct move, once, and it slipped to
    d = (3, 5); up once, to c = (2, 6); right once, to e = (3, 7); left 4 times, 3 to d and once, a slip,
    into G. Nothing was tried at c, d, e (V ≈ 0 there). With κ_h = 0 no pair is untried, so nothing
    hopes: V(a) = γ(¾V(d) + ¼) ≈ γ/4 and the policy waits for left's slip. With κ_h = 1 a move tried n
    times is worth Q + 1/(n + 1)·max(0, hγ − Q) (G was seen from a): each of the three tried once
    ≈ ½hγ, left γ/4 + ⅕(hγ − γ/4); so V(a) ≈ ½hγ and the policy tries a move it has tried once."""
    from hel_torch.envs import parse_map

    rows = ["S" + "." * 11] + ["." * 12] * 2 + ["." * 5 + "1" + "." * 6] + ["." * 12] * 4
    text = "\n".join(["#" * 14, *(f"#{row}#" for row in rows), "#" * 14]) + "\n\n1 goal g1\n"
    world = World(parse_map(text, name="open.txt"))
    gamma, hope = 0.99, 0.9
    goal, a = world.subgoals["g1"], world.cell(3, 6)
    c, d, e = world.cell(2, 6), world.cell(3, 5), world.cell(3, 7)
    assert world.move[a, 1] == goal and world.move[a, 2] == d
    cells = np.array([a] * 7)
    actions = np.array([1, 0, 3, 2, 2, 2, 2])
    next_cells = np.array([d, c, e, d, d, d, goal])
    tries = np.zeros((world.n_cells, 4), dtype=np.int64)
    np.add.at(tries, (cells, actions), 1)
    config = OptionsConfig(radius=2, iterations=500, model_iterations=2000, value_tolerance=1e-9,
                           model_tolerance=1e-9, untried_hope=hope, hope_visits=kappa)  # fmt: skip
    options = OptionSet.from_config(world, config, gamma)
    options.discover(goal)
    option = options.options["g1"]
    model = TransitionModel(OneHotFeatures(world.n_cells), world.n_cells, 4, lr=1.0)  # untrained: uniform
    options.update(model, tries=tries, transitions=(cells, actions, next_cells))
    value = option.value_table()[option.local[a]].item()
    if kappa:
        assert value == pytest.approx(hope * gamma / 2, abs=0.02)
        assert option.policy[option.local[a]] in (0, 1, 3)  # one of the moves tried once
    else:
        assert value == pytest.approx(gamma / 4, abs=0.02)
        assert option.policy[option.local[a]] == 2  # waits for left's slip


def test_the_hope_never_lowers_what_the_model_knows():
    """The hope is a floor, not a replacement: on household 2x2 with the exact model, no pair tried and
    an empty replay (nothing seen from anywhere, so every hope is 0), every option's values and policy
    are those planned without hope, though every pair is untried."""
    world = World.from_map("household_2x2", slip=0.2)
    empty = (np.zeros(0, dtype=np.int64),) * 3
    tries = np.zeros((world.n_cells, 4), dtype=np.int64)
    planned = []
    for hope in (0.0, 0.9):
        options = OptionSet(world, 6, 0.99, 6, 200, 5, 1.0, 0.05, untried_hope=hope).discover_all()
        options.update(TransitionModel.exact(world), tries=tries, transitions=empty)
        planned.append({o.name: (o.value_table().clone(), o.policy.copy()) for o in options})
    for name, (values, policy) in planned[0].items():
        assert torch.equal(planned[1][name][0], values) and np.array_equal(planned[1][name][1], policy)
    assert max(float(v.max()) for v, _ in planned[0].values()) > 0.5  # the exact model does know ways
