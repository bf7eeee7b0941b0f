"""Phase 2 (paper §5.3.2, Figure 5): the task simulator against the env, UCT flat and over
options, the SMDP backup by hand, determinism, and the ``hel-plan`` command.

Maps: a 2x2-room house of 4x4 rooms (68 cells, goals g1-g4, doors D1-D4) written by the tests.
Options: for the planner tests they are learned by the real :class:`OptionSet` (intra-option
value iteration over primitives and inner options) from the *true* transition model (fast and
deterministic); the CLI smoke test learns them with the real ``hel-train`` Trainer instead.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from hel_torch.configtools import load_config
from hel_torch.envs import HELD, NOT_HELD, PickPlaceEnv, PickPlaceSimulator, World, pickplace_rule
from hel_torch.envs.world import N_ACTIONS
from hel_torch.experiments.plan import bootstrap_ci, main, play_episode, run_seeds
from hel_torch.learning.transition_model import TransitionModel
from hel_torch.planning.mcts import MCTS
from hel_torch.planning.option_values import OptionModel, learned_option_models, task_values
from hel_torch.planning.plan_config import MCTSConfig, PlanConfig, budgets, validate
from hel_torch.skills.options import OptionSet, simulate_option

TINY = """\
######
#S..1#
#....#
#2...#
######

1 goal g1
2 goal g2
"""


@pytest.fixture(scope="module")
def map_file():
    return "household_2x2"  # 2x2 rooms of 4x4 cells, a built-in map


def task(map_file, object_at, destination, slip):
    env = PickPlaceEnv(map_file, slip=slip, object_at=object_at, destination=destination)
    env.reset(seed=0)
    return env, PickPlaceSimulator.from_env(env)


def true_model(world):
    return TransitionModel.exact(world)


def learned_options(world):
    """All subgoal options, learned by OptionSet.update from the true model (γ = 0.99)."""
    options = OptionSet(world, 6, 0.99, successors=6, iterations=40, model_iterations=1, lr=1.0, min_value=0.05)
    options.discover_all().update(true_model(world))
    return options


@pytest.fixture(scope="module")
def options_by_slip(map_file):
    return {slip: learned_options(World.from_map(map_file, slip=slip)) for slip in (0.0, 0.2)}


# -- the simulator is the env's rule -------------------------------------------------------------
def test_rule_is_pure_and_elementwise():
    assert pickplace_rule(5, False, 5, 9) == (True, 9.0, False)  # pickup: -1 + 10
    assert pickplace_rule(9, False, 5, 9) == (False, -1.0, False)  # destination without the object
    assert pickplace_rule(9, True, 5, 9) == (True, 9.0, True)  # place: -1 + 10, ends
    held, reward, placed = pickplace_rule(np.array([5, 9, 9, 3]), np.array([False, False, True, True]), 5, 9)
    np.testing.assert_array_equal(held, [True, False, True, True])
    np.testing.assert_array_equal(reward, [9.0, -1.0, 9.0, -1.0])
    np.testing.assert_array_equal(placed, [False, False, True, False])


def test_simulator_matches_the_env_draw_for_draw(map_file):
    """Same generator state: env.step, the batched simulator step and the outcome tables give
    the same states, rewards and ends, for 5000 random steps (through pickups and placements)."""
    env = PickPlaceEnv(map_file, object_at="g1", destination="g2")
    env.reset(seed=3)
    sim = PickPlaceSimulator.from_env(env)
    rng_batch, rng_table = np.random.default_rng(0), np.random.default_rng(0)

    def sync():
        for rng in (rng_batch, rng_table):
            rng.bit_generator.state = env.np_random.bit_generator.state
        return sim.state_of_env(env)

    state, picked, placed = sync(), 0, 0
    for t, action in enumerate(np.random.default_rng(1).integers(0, 4, size=5000)):
        _, reward, terminated, truncated, _ = env.step(int(action))
        nxt, r, done = sim.step(np.array([state]), np.array([action]), rng_batch)
        outcome = sim.outcome_of(rng_table.random())
        assert (int(nxt[0]), float(r[0]), bool(done[0])) == (
            sim.next_state[state, action, outcome],
            sim.reward[state, action, outcome],
            sim.done[state, action, outcome],
        )
        assert float(r[0]) == reward and bool(done[0]) == terminated
        picked += sim.cell_status(int(nxt[0]))[1] != NOT_HELD and sim.cell_status(state)[1] == NOT_HELD
        placed += terminated
        if terminated or truncated:
            env.reset(seed=t)
            state = sync()
            continue
        state = int(nxt[0])
        assert state == sim.state_of_env(env)
    assert picked > 3 and placed > 2  # the walk went through both rules


def test_optimal_return_by_dynamic_programming(map_file):
    # Deterministic: start (1,1) -> g2 (2,8) in 8 steps, -> g4 (8,8) in 8 more: 20 - 16.
    _, sim = task(map_file, "g2", "g4", 0.0)
    assert sim.optimal_return(sim.state(sim.world.start_cell), 400) == pytest.approx(4.0)
    # The paper's task without slip: 59 steps, 20 - 59.
    env = PickPlaceEnv("household_10x10", slip=0.0, object_at="g5", destination="g9")
    env.reset(seed=0)
    sim = PickPlaceSimulator.from_env(env)
    assert sim.optimal_return(sim.state_of_env(env), 400) == pytest.approx(-39.0)


# -- flat UCT finds the optimum ----------------------------------------------------------------
def test_flat_mcts_with_enough_simulations_finds_the_optimal_return(tmp_path):
    """A one-room 3x4 map without slip: the object g1 at (1,4) is 3 steps from the start (1,1),
    the destination g2 at (3,1) 5 more, so V* = 20 - 8 = 12 (DP agrees). With 1024 simulations a
    decision, flat UCT earns exactly V* in 8 steps for three planner seeds."""
    path = tmp_path / "tiny.txt"
    path.write_text(TINY)
    env, sim = task(str(path), "g1", "g2", 0.0)
    optimum = sim.optimal_return(sim.state(sim.world.start_cell), 400)
    assert optimum == pytest.approx(12.0)
    for seed in range(3):
        planner = MCTS(sim, MCTSConfig(rollout_steps=100), seed=seed)
        ret, steps, *_ = play_episode(env, sim, planner, 1024, env_seed=seed)
        assert (ret, steps) == (optimum, 8)


# -- options in the simulator ----------------------------------------------------------------------
@pytest.mark.parametrize("cap", [400, 3])
def test_option_execution_matches_the_options_module_draw_for_draw(map_file, options_by_slip, cap):
    """The planner's compiled call-and-return execution consumes one uniform per step, exactly as
    simulate_option (next_primitive / pop_terminated on World.step_cell): same end cell and length,
    for every option from many cells, on one generator stream each; with a cap of 3 steps, which
    ends most executions (nested ones included) part-way, the same too."""
    options = options_by_slip[0.2]
    _, sim = task(map_file, "g2", "g4", 0.2)
    planner = MCTS(sim, MCTSConfig(), list(options), seed=11, option_max_steps=cap)
    reference = np.random.default_rng(11)
    by_name = options.options
    compared = 0
    for j, option in enumerate(planner.options):
        for cell in np.flatnonzero(option.initiation)[::3]:
            if not option.available(int(cell)):
                continue
            # Object and destination on one cell is impossible, so no placement can end the run early
            # from a NOT_HELD state unless the option passes g2 then g4; those runs are skipped.
            state, _, _, k, done = planner.step(sim.state(int(cell)), 4 + j, 400)
            end, steps = simulate_option(option, int(cell), by_name, sim.world, reference, cap)
            if done:
                continue
            assert (sim.cell_status(state)[0], k) == (end, steps)
            compared += 1
    assert compared > 50


@pytest.mark.parametrize("cap", [5, 10, 20])
def test_a_nested_execution_cut_by_the_cap_matches_too(map_file, cap):
    """g1 made by hand to call D1 wherever D1 may start, and started where it may not: D1 is
    pushed part-way, so when the cap ends the execution the inner option has taken fewer steps
    than the outer one. Both executions end the whole of it at the cap (outer frame's count), same
    end cell and length draw for draw (an innermost-first cap disagreed on 14 of 18 starts)."""
    world = World.from_map(map_file, slip=0.2)
    options = learned_options(world)
    g1, d1 = options.options["g1"], options.options["D1"]
    g1.inner = [c.name for c in options.usable_inside(g1)]
    calls = [s for s in g1.states.tolist() if d1.available(int(g1.cells[s]))]
    g1.policy[calls] = N_ACTIONS + g1.inner.index("D1")
    starts = [int(c) for c in np.flatnonzero(g1.initiation) if g1.available(int(c)) and not d1.available(int(c))]
    _, sim = task(map_file, "g2", "g4", 0.2)
    planner = MCTS(sim, MCTSConfig(), list(options), seed=11, option_max_steps=cap)
    j = [o.name for o in planner.options].index("g1")
    reference = np.random.default_rng(11)
    compared = capped = 0
    for cell in starts:
        state, _, _, k, done = planner.step(sim.state(cell), N_ACTIONS + j, 400)
        end, steps = simulate_option(g1, cell, options.options, world, reference, cap)
        if done:
            continue
        assert (sim.cell_status(state)[0], k) == (end, steps)
        compared += 1
        capped += steps == cap
    assert compared >= 10 and capped >= 5


def test_smdp_backup_of_an_option_by_hand(map_file, options_by_slip):
    """o_g2 from the start, no slip: 8 steps to g2 = the object. R = -Σ_{i<7} γ^i + γ^7 (−1 + 10),
    continuation discounted by γ^8. In the tree, every backup through (root, o_g2) is R + γ^8 G,
    G the return backed up from its (only) child (g2, held): so N·Q = N·R + γ^8 Σ G exactly."""
    options = options_by_slip[0.0]
    _, sim = task(map_file, "g2", "g4", 0.0)
    gamma = 0.95
    config = MCTSConfig(gamma=gamma, rollout="uniform", primitives="always", rollout_steps=50)  # UCT's mean
    planner = MCTS(sim, config, list(options), seed=0)
    o_g2 = 4 + [o.name for o in planner.options].index("g2")
    start = sim.state(sim.world.start_cell)
    assert o_g2 in planner.actions_at(start)
    g2 = sim.world.subgoals["g2"]
    state, reward, discount, k, done = planner.step(start, o_g2, 400)
    expected = -sum(gamma**i for i in range(7)) + gamma**7 * 9.0
    assert (state, k, done) == (sim.state(g2, HELD), 8, False)
    assert reward == pytest.approx(expected, abs=1e-12) and discount == pytest.approx(gamma**8, abs=1e-15)

    root = planner.search(start, 0, 300)
    i = root.actions.index(o_g2)
    (child,) = root.children[i].values()  # deterministic: one outcome
    assert child.state == sim.state(g2, HELD)
    n = root.counts[i]
    assert n > 5 and child.returns_count == n
    assert n * root.values[i] == pytest.approx(n * expected + gamma**8 * child.returns_sum, abs=1e-9)
    # A primitive is the k = 1 case: R = r, continuation discounted by γ.
    j = root.actions.index(3)  # right
    (right_child,) = root.children[j].values()
    m = root.counts[j]
    assert m * root.values[j] == pytest.approx(m * -1.0 + gamma * right_child.returns_sum, abs=1e-9)


# -- leaves valued by the options' models ---------------------------------------------------------
def test_task_values_by_hand(map_file):
    """Two hand-made option models on the 2x2 house (g2 the object, g4 the destination): from the
    start 3 steps to the object (duration 1 + γ + γ², ends there with γ³), from the object 2 steps to
    the destination (1 + γ, γ²). The pickup and placing bonuses fall on an option's last step, so they
    are discounted by γ^(k−1); a cell where no option starts takes its best primitive (slip 0: a step
    into the destination with the object is −1 + 10)."""
    world = World.from_map(map_file, slip=0.0)
    gamma, start = 0.9, world.start_cell
    obj, dest = world.subgoals["g2"], world.subgoals["g4"]
    to_object = OptionModel(
        np.array([start]), np.array([1 + gamma + gamma**2]), np.array([[gamma**3]]), np.array([obj])
    )
    to_dest = OptionModel(np.array([obj]), np.array([1 + gamma]), np.array([[gamma**2]]), np.array([dest]))
    values = task_values(world, [to_object, to_dest], obj, dest, (-1.0, 10.0, 10.0), gamma)
    held_at_object = -(1 + gamma) + gamma**2 * 10.0 / gamma
    assert values[HELD, obj] == pytest.approx(held_at_object, abs=1e-9)
    assert values[NOT_HELD, start] == pytest.approx(
        -(1 + gamma + gamma**2) + gamma**3 * (10.0 / gamma + held_at_object), abs=1e-9
    )
    next_to_dest = (world.move == dest).any(1)
    next_to_dest[[dest, start, obj]] = False
    beside = int(np.flatnonzero(next_to_dest)[0])
    assert values[HELD, beside] == pytest.approx(9.0, abs=1e-9)


@pytest.fixture(scope="module")
def exact_options(map_file):
    """Slip 0, every option's models TD-converged in the true model: its learned U^o, P^o are exact."""
    world = World.from_map(map_file, slip=0.0)
    options = OptionSet(world, 6, 0.99, 6, 40, 5000, 1.0, 0.05, model_tolerance=1e-9).discover_all()
    options.update(true_model(world))
    return options


@pytest.mark.parametrize("backup", ["max", "mean"])
def test_a_bellman_backup_keeps_every_value_exact_when_the_leaves_are(map_file, exact_options, backup):
    """Slip 0 and exact option models: the leaves (mcts.rollout=option_models) are the options' SMDP
    values V, so with the Bellman backup every root option's Q is exactly R_o + γ^k V(where it ends),
    the best of them V(root). UCT's mean backup averages in the exploratory choices below the root
    and lands below (which is why `backup=auto` takes max with these leaves)."""
    _, sim = task(map_file, "g2", "g4", 0.0)
    config = MCTSConfig(gamma=0.99, rollout="option_models", backup=backup, primitives="where_no_option")
    planner = MCTS(sim, config, list(exact_options), seed=0)
    assert planner.bellman_backup == (backup == "max")
    # backup=auto: max where leaves are model values, UCT's mean for rollouts and the flat planner
    assert MCTS(sim, MCTSConfig(), list(exact_options)).bellman_backup
    assert not MCTS(sim, MCTSConfig(rollout="uniform"), list(exact_options)).bellman_backup
    assert not MCTS(sim, MCTSConfig(), ()).bellman_backup
    values = task_values(
        sim.world, learned_option_models(exact_options), sim.object_cell, sim.destination_cell, sim.rewards, 0.99
    )
    start = sim.state(sim.world.start_cell)
    root = planner.search(start, 0, 200)
    assert all(a >= N_ACTIONS for a in root.actions)  # options only where some may start
    exact = []
    for i, action in enumerate(root.actions):
        (end,) = root.children[i]  # deterministic: one outcome
        state, reward, discount, _, _ = planner.step(start, action, 400)
        assert state == end
        held, cell = divmod(end, sim.n_cells)
        exact.append(reward + discount * values[held, cell])
    if backup == "max":
        np.testing.assert_allclose(root.values, exact, atol=1e-4)  # float32 models
        assert max(root.values) == pytest.approx(values[NOT_HELD, sim.world.start_cell], abs=1e-4)
    else:
        best = int(np.argmax(exact))
        assert root.values[best] < exact[best] - 0.5


def test_option_model_leaves_need_the_models_gamma(map_file, options_run, tmp_path, capsys):
    args = ["--options", str(options_run), f"task.map_file={map_file}", "task.object_at=g2", "task.destination=g4"]
    args += ["mcts.gamma=0.9", "experiment.planners=options", f"experiment.out_dir={tmp_path}"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "mcts.gamma" in err[0] and "planning.gamma=0.99" in err[0], err
    assert not any(tmp_path.iterdir())  # nothing written


# -- option-based vs flat -------------------------------------------------------------------------
def mean_returns(env, sim, options, sims, runs, config):
    out = []
    for run in range(runs):
        env_seed, planner_seed = run_seeds(0, run)
        planner = MCTS(sim, config, options, seed=planner_seed)
        out.append(play_episode(env, sim, planner, sims, env_seed)[0])
    return np.array(out)


def test_option_based_mcts_reaches_the_optimum_with_fewer_simulations_than_flat(map_file, options_by_slip):
    """Slip 0.2, object g2, destination g4, V* ≈ -1.58 (DP). R = 16 episodes per point, fixed
    seeds. "Reaches the optimum": mean return ≥ V* − 2 (2 reward units = 2 steps; the standard
    error of a mean of 16 near-optimal episodes is ≈ 0.9). The option-based planner reaches it at
    some budget B ≤ 64; flat MCTS does not reach it at B nor at 4B, and at 4B its 95% bootstrap
    band lies wholly below the option-based band at B (the statistical margin)."""
    env, sim = task(map_file, "g2", "g4", 0.2)
    optimum = sim.optimal_return(sim.state(sim.world.start_cell), 400)
    config, runs, tolerance = MCTSConfig(rollout_steps=100), 16, 2.0
    options = list(options_by_slip[0.2])
    reached = None
    for sims in (4, 16, 64):
        with_options = mean_returns(env, sim, options, sims, runs, config)
        if with_options.mean() >= optimum - tolerance:
            reached = sims
            break
    assert reached is not None, "option-based MCTS did not reach V* with 64 simulations"
    options_band = bootstrap_ci(with_options, 0.95, 2000, 0)
    for sims in (reached, 4 * reached):
        flat = mean_returns(env, sim, (), sims, runs, config)
        assert flat.mean() < optimum - tolerance, (sims, flat.mean())
    flat_band = bootstrap_ci(flat, 0.95, 2000, 0)
    assert flat_band[1] < options_band[0], (flat_band, options_band)


def test_same_seed_same_plans(map_file, options_by_slip):
    env, sim = task(map_file, "g2", "g4", 0.2)

    def trace(options, seed):
        decisions = []
        planner = MCTS(sim, MCTSConfig(rollout="uniform", primitives="always", rollout_steps=100), options, seed=seed)
        play_episode(env, sim, planner, 32, env_seed=5, trace=decisions)
        return decisions

    for options in ((), list(options_by_slip[0.2])):
        assert trace(options, 1) == trace(options, 1)
        assert trace(options, 1) != trace(options, 2)


# -- the command ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def options_run(map_file, tmp_path_factory):
    """A real hel-train run (Surprise-HEL, 3000 steps) on the four-room map: its options."""
    from hel_torch.experiments.train import main as hel_train

    out = tmp_path_factory.mktemp("train")
    args = ["agent=surprise_hel", f"env.map_file={map_file}", "run.total_steps=3000", "options.every=500"]
    args += ["eval.every=1500", "eval.images=false", "run.progress=false", f"run.out_dir={out}"]
    assert hel_train(args) == 0
    (run_dir,) = out.iterdir()
    return run_dir


def test_cli_writes_the_table_the_figures_and_tensorboard(map_file, options_run, tmp_path, capsys):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    args = ["--options", str(options_run), f"task.map_file={map_file}", "task.object_at=g2", "task.destination=g4"]
    args += ["experiment.runs=3", "experiment.max_log2_simulations=3", "experiment.bootstrap_resamples=200"]
    args += ["experiment.progress=false", "mcts.rollout_steps=50", f"experiment.out_dir={tmp_path}"]
    assert main(args) == 0
    assert "V* =" in capsys.readouterr().err
    (out,) = tmp_path.iterdir()
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert [(r["planner"], int(r["simulations"])) for r in rows] == [
        (p, 2**k) for p in ("options", "flat") for k in range(4)
    ]
    for row in rows:
        assert float(row["return_ci_low"]) <= float(row["return_mean"]) <= float(row["return_ci_high"])
        assert float(row["seconds_per_action_mean"]) > 0 and int(row["runs"]) == 3
    assert len(list(csv.DictReader(open(out / "episodes.csv")))) == 2 * 4 * 3
    for name in ("figure5a.png", "figure5b.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["first_reaching_optimal"]) == {"options", "flat"}
    assert validate(load_config(PlanConfig, out / "config.yaml")).experiment.options_run == str(options_run)
    events = EventAccumulator(str(out))
    events.Reload()
    tags = events.Tags()["scalars"]
    assert {"plan/options/return", "plan/flat/return", "plan/flat/seconds_per_action"} <= set(tags)
    assert [e.step for e in events.Scalars("plan/options/return")] == [0, 1, 2, 3]


def test_the_paper_config_loads():
    config = validate(load_config(PlanConfig, "configs/plan_10x10.yaml"))
    assert (config.task.object_at, config.task.destination, config.task.max_steps) == ("g5", "g9", 400)
    assert budgets(config)[0] == 1 and all(b == 2 ** round(math.log2(b)) for b in budgets(config))


BAD = {
    "out of range": (["experiment.runs=0"], "hel-plan: override: experiment.runs must be >= 1, got 0"),
    "budgets reversed": (
        ["experiment.min_log2_simulations=3", "experiment.max_log2_simulations=2"],
        "must be >= experiment.min_log2_simulations (3), got 2",
    ),
    "unknown key": (["mcts.explore=1"], "unknown key 'mcts.explore' (did you mean 'mcts.exploration'?)"),
    "bad choice": (["mcts.rollout=greedy"], "mcts.rollout must be one of 'uniform', 'primitives', 'none'"),
    "unknown goal": (["experiment.planners=flat", "task.object_at=g11"], "task.object_at: unknown goal 'g11'"),
    "missing map": (["experiment.planners=flat", "task.map_file=/no/such.txt"], "cannot read map file"),
    "no options": ([], "experiment.planners=both needs --options RUN_DIR"),
    "override before --config": (
        ["mcts.explore=1", "--config", str(Path(__file__).resolve().parents[1] / "configs" / "plan_10x10.yaml")],
        "hel-plan: override: unknown key 'mcts.explore'",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_config_is_one_line_and_exit_2(case, tmp_path, capsys):
    args, message = BAD[case]
    assert main([*args, f"experiment.out_dir={tmp_path}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hel-plan: ") and err.count("\n") == 1 and message in err, err
    assert not any(tmp_path.iterdir())  # nothing written


def test_bad_options_run_is_one_line_and_exit_2(options_run, tmp_path, capsys):
    assert main(["--options", str(tmp_path), f"experiment.out_dir={tmp_path / 'out'}"]) == 2
    assert "not a hel-train run directory" in capsys.readouterr().err
    # Options learned on the four-room map cannot serve the household task.
    assert main(["--options", str(options_run), f"experiment.out_dir={tmp_path / 'out'}"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "its options were learned on map" in err, err


def test_an_options_run_on_an_unknown_env_id_is_one_line_and_exit_2(options_run, tmp_path, capsys):
    run = Path(shutil.copytree(options_run, tmp_path / "run"))
    config = yaml.safe_load((run / "config.yaml").read_text())
    config["env"] |= {"id": "CartPole-v1", "map_file": None}
    (run / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    assert main(["--options", str(run), f"experiment.out_dir={tmp_path / 'out'}"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "the run's env.id: 'CartPole-v1' is not a hel_torch world" in err, err
