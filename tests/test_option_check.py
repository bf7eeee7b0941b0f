"""``hel-check-options``: the exact option models against Monte Carlo rollouts and hand
calculations, the option learning rule against the exact models, and the command on a real run.

Map: ``household_2x2`` (2x2 rooms of 4x4 cells, 68 cells; goals g1-g4, doors D1-D4). Its goal
options call the door options of their neighbouring rooms, so the checks compose inner models.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from hel_torch.envs import World
from hel_torch.experiments.option_check import (
    METRICS,
    check_option,
    check_options,
    exact_option_model,
    expected_steps,
    main,
    optimal_policy,
    replay_dynamics,
)
from hel_torch.experiments.plan import load_option_set
from hel_torch.learning.transition_model import TransitionModel
from hel_torch.skills.options import OptionSet, simulate_option

GAMMA = 0.99


def option_set(world: World) -> OptionSet:
    """Every subgoal option of ``world``, not yet learned: 30 value and 5 TD sweeps an update,
    all of them (tolerance 0), so that 10 updates are the 50 sweeps the tests below count on."""
    return OptionSet(
        world, 6, GAMMA, successors=6, iterations=30, model_iterations=5, lr=1.0, min_value=0.05,
        value_tolerance=0.0, model_tolerance=0.0,
    ).discover_all()  # fmt: skip


@pytest.fixture(scope="module")
def world():
    return World.from_map("household_2x2", slip=0.2)


@pytest.fixture(scope="module")
def learned(world):
    """The options after 10 updates (50 TD sweeps) in the true model: converged (see the test below)."""
    options = option_set(world)
    model = TransitionModel.exact(world)
    for _ in range(10):
        options.update(model)
    return options


# -- the exact solve against Monte Carlo rollouts of simulate_option --------------------------------
@pytest.mark.parametrize(
    "name, row, col",
    [
        ("g1", 1, 9),  # its policy calls the inner option D1 here
        ("g1", 8, 2),  # ... and D2 here
        ("g1", 9, 2),  # primitives first, D2 on the way
        ("D1", 4, 1),  # an option over primitives only
    ],
)
def test_exact_model_matches_monte_carlo(learned, world, name, row, col):
    """E[γᵏ], E[k] and the discounted occupancy and termination distributions from rollouts in
    the true world agree with the exact solve within 4 standard errors (fixed seed)."""
    option, options = learned.options[name], learned.options
    start = world.cell(row, col)
    s = option.local[start]
    if (row, col) != (9, 2):
        assert option.policy[s] >= 4 if name == "g1" else option.policy[s] < 4  # the case it claims to test
    u_true, p_true = exact_option_model(option, options, world, GAMMA)
    steps_true = expected_steps(option, options, world)[s]
    rng = np.random.default_rng(0)
    n = 3000
    occupancy, termination, steps = np.zeros((n, option.size)), np.zeros((n, option.size)), np.zeros(n)
    called_inner = False
    for i in range(n):
        visited: list[int] = []
        end, steps[i] = simulate_option(option, start, options, world, rng, max_steps=10**6, visited=visited)
        assert len(visited) == steps[i]
        np.add.at(occupancy[i], option.local[visited], GAMMA ** np.arange(len(visited)))
        termination[i, option.local[end]] = GAMMA ** steps[i]
        called_inner |= any(option.policy[option.local[c]] >= 4 for c in visited)
    assert called_inner == (name == "g1")

    def agrees(samples: np.ndarray, exact: np.ndarray) -> None:
        """Within 4 standard errors, entry by entry where at least 50 rollouts saw the entry (so the
        mean is near normal); the entries fewer saw, by their sum."""
        samples, exact = samples.reshape(n, -1), np.reshape(exact, -1)
        seen = (samples != 0).sum(0) >= 50
        samples = np.column_stack([samples[:, seen], samples[:, ~seen].sum(1)])
        exact = np.append(exact[seen], exact[~seen].sum())
        spread = samples.std(0)  # where no rollout saw a value: that of an event of probability |exact|
        error, se = np.abs(samples.mean(0) - exact), np.where(spread > 0, spread, np.sqrt(np.abs(exact))) / np.sqrt(n)
        assert (error <= 4 * se).all(), (error / se).max()

    agrees(termination.sum(1), p_true[s].sum())  # E[γᵏ]
    agrees(steps, steps_true)
    agrees(occupancy, u_true[s])
    agrees(termination, p_true[s])
    assert u_true[s, s] >= 1 and 0 < p_true[s].sum() < 1


# -- the undiscounted solve, the optimal option, by hand --------------------------------------------
def test_a_policy_that_may_never_end_has_inf_steps_but_a_discounted_model():
    """No slip, option D1 (rooms 1 and 2, goal the doorway (2, 5)) with "left" everywhere: in room 2
    the cells of row 2 walk left into the doorway (k = col − 5), every other cell ends against a
    wall forever. Undiscounted: k or inf; discounted: P = γᵏ at the doorway, U sums to (1 − γᵏ)/(1 − γ),
    and 1/(1 − γ) where it never ends."""
    world = World.from_map("household_2x2", slip=0.0)
    options = option_set(world)
    door = options.options["D1"]
    door.policy[door.states.numpy()] = 2  # left
    steps = expected_steps(door, options.options, world)
    u, p = exact_option_model(door, options.options, world, GAMMA)
    goal = door.local[door.goal]
    for s in door.states.tolist():
        row, col = world.rc(int(door.cells[s]))
        if row == 2 and col > 5:
            k = col - 5
            assert steps[s] == pytest.approx(k)
            assert p[s, goal] == pytest.approx(GAMMA**k) and p[s].sum() == pytest.approx(GAMMA**k)
            assert u[s].sum() == pytest.approx((1 - GAMMA**k) / (1 - GAMMA))
        else:
            assert steps[s] == np.inf
            assert p[s].sum() == 0 and u[s].sum() == pytest.approx(1 / (1 - GAMMA))


def test_optimal_option_takes_the_shortest_route_without_slip():
    """No slip: the optimal door option's expected steps are the shortest-path distances to the
    doorway (breadth-first search inside I^o by hand)."""
    world = World.from_map("household_2x2", slip=0.0)
    options = option_set(world)
    door = options.options["D1"]
    steps = expected_steps(door, options.options, world, optimal_policy(door, world, GAMMA))
    distance = {door.goal: 0}
    frontier = [door.goal]
    while frontier:
        nxt = []
        for cell in frontier:
            for neighbour in world.move[cell]:
                if door.initiation[neighbour] and int(neighbour) not in distance:
                    distance[int(neighbour)] = distance[cell] + 1
                    nxt.append(int(neighbour))
        frontier = nxt
    for s in door.states.tolist():
        assert steps[s] == pytest.approx(distance[int(door.cells[s])])


# -- the learning rule against the exact models -----------------------------------------------------
def test_learning_rule_converges_to_the_exact_models(learned):
    """OptionSet.update in the true model, 10 times (50 TD sweeps): U^o and P^o within 1e-2 relative
    L1 of the exact models for every option (measured: below 1e-7, float32), E[γᵏ] within 1e-4, and
    the policies as fast as the optimal options (measured: ratio 1 to 1e-15)."""
    checks = check_options(learned)
    assert set(checks) == set(learned.options)
    for name, check in checks.items():
        assert check["u_rel_l1"] < 1e-2 and check["p_rel_l1"] < 1e-2, (name, check)
        assert check["gamma_k_error"] < 1e-4 and check["u_max_abs"] < 1e-3, (name, check)
        assert check["step_ratio"] == pytest.approx(1.0, abs=1e-6), (name, check)


def test_errors_are_measured_on_the_learned_rows(learned, world):
    """Moving one learned entry of U by 0.5 and scaling one row of P by 0.9 shows up exactly in
    u_max_abs, u_rel_l1 and gamma_k_error."""
    option = learned.options["g2"]
    s = int(option.states[3])
    u_true, p_true = exact_option_model(option, learned.options, world, GAMMA)
    u_saved, p_saved = option.u.rows.clone(), option.p.rows.clone()
    try:
        with torch.no_grad():
            option.u.rows[s, s] += 0.5
            option.p.rows[s] *= 0.9
        check = check_option(option, learned.options, world, GAMMA)
    finally:
        with torch.no_grad():
            option.u.rows.copy_(u_saved)
            option.p.rows.copy_(p_saved)
    acting = option.states.numpy()
    assert check["u_max_abs"] == pytest.approx(0.5, abs=1e-5)
    assert check["u_rel_l1"] == pytest.approx(0.5 / np.abs(u_true[acting]).sum(), rel=1e-3)
    assert check["gamma_k_error"] == pytest.approx(0.1 * p_true[s].sum(), abs=1e-5)
    assert option.model_rows()[0][s, s] == pytest.approx(u_true[s, s], abs=1e-5)  # restored


# -- the command on a real run ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A real hel-train run: Surprise-HEL, 3000 steps on household_2x2."""
    from hel_torch.experiments.train import main as hel_train

    out = tmp_path_factory.mktemp("train")
    args = ["agent=surprise_hel", "env.map_file=household_2x2", "run.total_steps=3000", "options.every=500"]
    args += ["eval.every=1500", "eval.images=false", "run.progress=false", f"run.out_dir={out}"]
    assert hel_train(args) == 0
    (path,) = out.iterdir()
    return path


def test_cli_json_has_every_learned_option_with_finite_errors(run_dir, capsys):
    assert main([str(run_dir), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    checks = report["options"]
    assert set(checks) <= {f"g{i}" for i in range(1, 5)} | {f"D{i}" for i in range(1, 5)} and checks
    for name, check in checks.items():
        assert set(METRICS) <= set(check), name
        for key in METRICS:
            assert isinstance(check[key], float) and np.isfinite(check[key]) and check[key] >= 0, (name, key)
        assert check["own_steps"] >= 1 and check["optimal_steps"] >= 1 and check["initiation"] > 0


def test_cli_table_has_one_row_per_learned_option(run_dir, capsys):
    assert main([str(run_dir), "--json"]) == 0
    names = list(json.loads(capsys.readouterr().out)["options"])
    assert main([str(run_dir)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "u_rel_l1" in lines[1] and "step_ratio" in lines[1]
    blank = lines.index("")
    assert [line.split()[0] for line in lines[2:blank]] == names
    # what the replay allows: a header, then one row per option again
    assert "u_rel_l1_data" in lines[blank + 2] and "step_ratio_data" in lines[blank + 2]
    assert [line.split()[0] for line in lines[blank + 3 : -1]] == names
    # and how many pairs the replay never holds (its world takes the true Q there)
    world = World.from_map("household_2x2", slip=0.2)
    untried = replay_dynamics(run_dir, world).untried
    assert lines[-1].startswith(f"(the replay never holds {untried} of the {world.n_cells * 4} pairs")


def test_cli_bad_run_directory_is_one_line_and_exit_2(run_dir, tmp_path, capsys):
    assert main([str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hel-check-options: ") and err.count("\n") == 1 and "not a hel-train run directory" in err
    half = tmp_path / "half"
    half.mkdir()
    (half / "config.yaml").write_text((run_dir / "config.yaml").read_text())
    assert main([str(half)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no checkpoint.pt" in err, err
    (half / "checkpoint.pt").write_bytes(b"not a checkpoint")
    assert main([str(half), "--json"]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") == 1
    assert "checkpoint.pt: not a hel_torch checkpoint" in captured.err


# -- options on the compact features (model.features=compact options.features=explorer) ----------
@pytest.fixture(scope="module")
def compact_learned(world):
    """The options on row ⊕ col ⊕ room features of their local cells, learned in the true model."""
    options = OptionSet(
        world, 6, GAMMA, successors=6, iterations=200, model_iterations=200, lr=1.0, min_value=0.05,
        features="compact",
    ).discover_all()  # fmt: skip
    model = TransitionModel.exact(world)
    for _ in range(2):
        options.update(model)
    return options


def test_compact_options_are_linear_maps_of_their_features(compact_learned, world):
    """Memory bounded by L^o: U^o, P^o, θ_o are [dim, |L|] maps of the 3-hot φ (not |L| x |L|
    tables), and V_o takes its fixed values where the option ends, not the approximation's."""
    for option in compact_learned:
        assert not option.one_hot and option.features.active == 3
        assert option.u.rows.shape == option.p.rows.shape == (option.features.dim, option.size)
        assert option.features.dim < option.size
        values = option.value_table()
        assert values[option.local[option.goal]] == 1.0
        ends = option.outside.clone()
        ends[option.local[option.goal]] = False
        assert (values[ends] == 0.0).all()


def test_compact_options_plan_good_policies_and_stop_at_the_projected_fixed_point(compact_learned, world):
    """With compact features the policies still reach their goals nearly as fast as the optimal
    option (V_o is close to separable in row, col and room) and P^o is within 2%; U^o(s, ·), a
    distribution peaked along the route from s, is not expressible by three features of s, so its
    TD stops near the projected fixed point: a relative residual far from 0 that another update
    leaves about where it is (bounded, not diverging), and a large error against the exact U^o."""
    checks = check_options(compact_learned)
    assert len(checks) == 8
    for name, c in checks.items():
        assert c["step_ratio"] <= 1.02 and c["worst_step_ratio"] <= 1.1, (name, c)
        assert c["p_rel_l1"] <= 0.02 and c["gamma_k_error"] <= 0.03, (name, c)
        assert c["u_rel_l1"] > 0.5, (name, c)  # the features' limit, reported by hel-check-options
    before = {o.name: (o.u_table().clone(), o.td_residual) for o in compact_learned}
    compact_learned.update(TransitionModel.exact(world))
    for option in compact_learned:
        u, residual = before[option.name]
        assert 0.05 < option.td_residual == pytest.approx(residual, abs=0.05)
        assert float(option.u_table().abs().max()) <= 2 * float(u.abs().max())  # bounded: not diverging


def test_a_compact_run_checks_from_its_checkpoint(tmp_path, capsys):
    """options.features=explorer with model.features=compact: the run's options are saved and rebuilt
    on the same features (and with the default options.features=tables they stay tables)."""
    from hel_torch.experiments.train import main as hel_train

    args = ["agent=surprise_hel", "env.map_file=household_2x2", "model.features=compact", "run.total_steps=2000"]
    args += ["options.features=explorer"]
    args += [
        "options.every=500",
        "eval.every=1000",
        "eval.images=false",
        "run.progress=false",
        f"run.out_dir={tmp_path}",
    ]
    assert hel_train(args) == 0
    (path,) = tmp_path.iterdir()
    capsys.readouterr()
    assert main([str(path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)["options"]
    assert report and all(math.isfinite(r["p_rel_l1"]) for r in report.values())
    option_set, config = load_option_set(path)
    assert config.options.features == "explorer" and not any(o.one_hot for o in option_set)
    config.options.features = "tables"
    assert OptionSet.from_config(option_set.world, config.options, 0.99, "compact").features == "onehot"
    # A config that says tables beside a checkpoint of compact options: one line, exit 2.
    text = (path / "config.yaml").read_text()
    assert text.count("features: explorer") == 1
    (path / "config.yaml").write_text(text.replace("features: explorer", "features: tables"))
    capsys.readouterr()
    assert main([str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "do not fit its config.yaml" in err[0] and "options.features=tables" in err[0], err
