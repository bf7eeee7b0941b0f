"""How options learn (issue 13): one update converges its models and values to a tolerance, and the
replayed rule (intra-option TD on replayed transitions) by hand and in the limit of a long replay.

Exact models: :func:`hel_torch.experiments.option_check.exact_option_model` (the linear systems of the option's
policy in the true world), the reference of ``hel-check-options``.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hel_torch.config import TrainConfig
from hel_torch.configtools import load_config
from hel_torch.envs import World, parse_map
from hel_torch.experiments.option_check import ReplayDynamics, check_options
from hel_torch.experiments.train import Trainer
from hel_torch.learning.features import OneHotFeatures
from hel_torch.learning.transition_model import TransitionModel
from hel_torch.skills.option_model import uom_fixed_point, uom_targets
from hel_torch.skills.options import OptionSet

GAMMA = 0.99
TOLERANCE = 1e-3  # what "the models match DP" means below: rel. L1 of U and P, and the E[γᵏ] error


def option_set(world: World, successors: int = 6, **kwargs) -> OptionSet:
    """Every subgoal option of ``world``, not yet learned (the run's other defaults)."""
    return OptionSet(world, 6, GAMMA, successors=successors, lr=1.0, min_value=0.05, **kwargs).discover_all()


@pytest.fixture(scope="module")
def house():
    return World.from_map("household_2x2", slip=0.2)


def worst(checks: dict, metric: str) -> float:
    return max(c[metric] for c in checks.values())


# -- converged when used -----------------------------------------------------------------------
@pytest.mark.parametrize(
    "sweeps, tolerance, converges",
    [
        (300, 1e-4, True),  # the defaults: sweeps until the TD residual is at most 1e-4 (about 25 here)
        (5, 0.0, False),  # the old rule, 5 sweeps an update: P off by 0.3-0.7 after the first update
    ],
)
def test_one_update_in_the_true_model_matches_dynamic_programming(house, sweeps, tolerance, converges):
    """household_2x2, the true model, one update from scratch: with the tolerance rule every
    option's U^o and P^o (goal options calling door options included) match the exact model of
    its policy, and the update says it converged (residuals at most the tolerances, fewer sweeps
    than the cap); 5 TD sweeps and 5 value sweeps do not (the paper's TD steps, options.model_solver=td)."""
    options = option_set(
        house, iterations=sweeps, model_iterations=sweeps, value_tolerance=tolerance, model_tolerance=tolerance,
        model_solver="td",
    )  # fmt: skip
    options.update(TransitionModel.exact(house))
    checks = check_options(options)
    assert len(checks) == 8 and any(o.policy.max() >= 4 for o in options)  # some option calls another
    errors = [worst(checks, m) for m in ("u_rel_l1", "p_rel_l1", "gamma_k_error")]
    residuals = [max(o.td_residual for o in options), max(o.value_residual for o in options)]
    if converges:
        assert max(errors) <= TOLERANCE, errors
        assert max(residuals) <= tolerance and max(o.td_sweeps for o in options) < sweeps
    else:
        assert min(errors) > 0.1, errors
        assert min(residuals) > 1e-3 and all(o.td_sweeps == o.value_sweeps == sweeps for o in options)


def test_lstd_reaches_the_fixed_point_the_sweeps_approach(house):
    """``model_solver="lstd"``, the same update as above: every option's U^o and P^o (calls of
    inner options composed from their own solved models) equal the exact model of its policy to
    float32 rounding, a thousand times closer than the swept TD's tolerance allows, in one solve."""
    errors = {}
    for solver in ("td", "lstd"):
        options = option_set(house, iterations=300, model_iterations=300, model_solver=solver)
        options.update(TransitionModel.exact(house))
        checks = check_options(options)
        errors[solver] = max(worst(checks, m) for m in ("u_rel_l1", "p_rel_l1", "gamma_k_error"))
    assert errors["lstd"] <= 1e-6 < 1e-5 <= errors["td"] <= TOLERANCE, errors
    assert all(o.td_sweeps == 1 and o.td_residual <= 1e-6 for o in options)


@pytest.mark.parametrize("solver", ["td", "lstd"])
def test_a_second_update_with_nothing_new_needs_no_sweep(house, solver):
    """Warm start: the same model again, the policy does not change, and the models are already
    within tolerance, so the update costs no sweep (what makes converging cheap in a run), and
    no solve either."""
    options = option_set(house, iterations=300, model_iterations=300, model_solver=solver)
    model = TransitionModel.exact(house)
    options.update(model)
    before = {o.name: o.u.rows.clone() for o in options}
    options.update(model)
    assert all(o.td_sweeps == 0 and o.value_sweeps == 0 for o in options)
    assert all(torch.equal(o.u.rows, before[o.name]) for o in options)


def test_the_fixed_point_by_hand():
    """uom_fixed_point on three local cells, γ = 0.9: cell 0 steps to cell 1 (weight γ); cell 1
    slips back onto itself half the time and reaches the goal, cell 2, the other half (γ/2 each);
    the goal's row is fixed and never read (β = 1 there). By hand, with x = γ/2 = 0.45:

    * U φ(1) = φ1 + x U φ(1), so U φ(1) = φ1 / (1 − x) = [0, 1/0.55, 0];
      U φ(0) = φ0 + γ U φ(1) = [1, 0.9/0.55, 0];
    * P φ(1) = x P φ(1) + x e2, so P φ(1) = x/(1 − x) e2 = 0.45/0.55 e2;
      P φ(0) = γ P φ(1) = 0.9 · 0.45/0.55 e2.

    The same system by TD sweeps converges there too."""
    gamma, x = 0.9, 0.45
    acting = torch.tensor([0, 1])
    occupancy = torch.eye(3)[acting]
    continues = torch.tensor([[0.0, gamma, 0.0], [0.0, x, 0.0]])
    stops = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, x]])
    u_rows, p_rows = torch.zeros(3, 3), torch.zeros(3, 3)
    u_rows[2] = p_rows[2] = torch.tensor([7.0, 7.0, 7.0])  # the goal's row: not read
    u, p = uom_fixed_point(occupancy, continues.to_sparse(), stops, acting, u_rows, p_rows)
    torch.testing.assert_close(u, torch.tensor([[1.0, 0.9 / 0.55, 0.0], [0.0, 1 / 0.55, 0.0]]))
    torch.testing.assert_close(p, torch.tensor([[0.0, 0.0, 0.9 * x / 0.55], [0.0, 0.0, x / 0.55]]))
    for _ in range(200):  # Jacobi sweeps of the same targets, η = 1
        u_target, p_target = uom_targets(occupancy, continues, stops, u_rows, p_rows)
        u_rows[acting], p_rows[acting] = u_target, p_target
    torch.testing.assert_close(u_rows[acting], u)
    torch.testing.assert_close(p_rows[acting], p)


def test_a_step_onto_a_cell_with_a_fixed_row_reads_that_row():
    """A successor that goes on from a cell outside ``acting`` (not one of an option's own TD, where β = 1
    wherever it does not act, but the solver's contract): its row is the given one, a constant of the system.
    Cell 0 acts and steps to cell 1 with weight 0.5; cell 1's rows are fixed: U φ(1) = [0, 2, 0],
    P φ(1) = [0, 0, 0.8]."""
    acting = torch.tensor([0])
    u_rows = torch.tensor([[0.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 0.0]])
    p_rows = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.8], [0.0, 0.0, 0.0]])
    u, p = uom_fixed_point(
        torch.eye(3)[acting], torch.tensor([[0.0, 0.5, 0.0]]).to_sparse(), torch.zeros(1, 3), acting, u_rows, p_rows
    )
    torch.testing.assert_close(u, torch.tensor([[1.0, 1.0, 0.0]]))
    torch.testing.assert_close(p, torch.tensor([[0.0, 0.0, 0.4]]))


# -- the replayed rule by hand -----------------------------------------------------------------
CORRIDOR = "#######\n#S..1.#\n#######\n\n1 goal g1\n"
UP, DOWN, LEFT, RIGHT = range(4)


def test_replayed_td_step_by_hand():
    """A corridor (1,1)..(1,5) with the goal at (1,4), radius 1: the option's local cells are
    (1,2) [outside, local 0], (1,3) [acts, 1], (1,4) [goal, 2], (1,5) [acts, 3]. γ = 0.9, η = 0.5,
    one sweep. The policy is planned in the replay (half of the tries of right at (1,3) and of
    left at (1,5) reach the goal): right at (1,3), left at (1,5). Replay:

    * (1,3) right -> (1,4), the goal: U target φ1, P target γ φ2;
    * (1,3) right -> (1,3) (a slip into the wall): U target φ1 + γ U φ1, P target γ P φ1;
    * (1,3) left -> (1,2): not the policy's action, ignored; (1,1) right -> (1,2) and the
      goal's (1,4) left -> (1,3): not states where the option acts, ignored;
    * (1,5) left -> (1,4): U target φ3, P target γ φ2;
    * (1,5) left -> (1,5): U target φ3 + γ U φ3, P target γ P φ3.

    A state's step is η (mean of its targets − current): each row averages its two transitions."""
    world = World(parse_map(CORRIDOR, name="corridor.txt"))
    options = OptionSet(
        world, 1, 0.9, successors=6, iterations=300, model_iterations=1, lr=0.5, min_value=0.05,
        model_tolerance=0.0, model_learning="replayed", model_solver="td",
    )  # fmt: skip
    option = options.discover(world.subgoals["g1"])
    cells = [world.cell(1, c) for c in (2, 3, 4, 5)]
    assert option.cells.tolist() == cells and option.states.tolist() == [1, 3]
    u_rows = torch.tensor([[0, 0, 0, 0], [0.1, 1.2, 0, 0.3], [0, 0, 0, 0], [0, 0.4, 0, 1.1]])
    p_rows = torch.tensor([[0, 0, 0, 0], [0.05, 0, 0.6, 0], [0, 0, 0, 0], [0, 0, 0.5, 0.1]])
    option.u.rows.copy_(u_rows)
    option.p.rows.copy_(p_rows)
    c = {col: world.cell(1, col) for col in range(1, 6)}
    replay = np.array(
        [
            (c[3], RIGHT, c[4]),
            (c[3], RIGHT, c[3]),
            (c[3], LEFT, c[2]),
            (c[1], RIGHT, c[2]),
            (c[4], LEFT, c[3]),
            (c[5], LEFT, c[4]),
            (c[5], LEFT, c[5]),
        ]
    ).T
    options.update(TransitionModel.exact(world), transitions=tuple(replay))
    assert option.policy[[1, 3]].tolist() == [RIGHT, LEFT]
    # row 1: U targets [0, 1, 0, 0] and [.09, 2.08, 0, .27], mean [.045, 1.54, 0, .135];
    #        P targets [0, 0, .9, 0] and [.045, 0, .54, 0], mean [.0225, 0, .72, 0]
    # row 3: U targets [0, 0, 0, 1] and [0, .36, 0, 1.99], mean [0, .18, 0, 1.495];
    #        P targets [0, 0, .9, 0] and [0, 0, .45, .09], mean [0, 0, .675, .045]
    expected_u = torch.tensor([[0, 0, 0, 0], [0.0725, 1.37, 0, 0.2175], [0, 0, 0, 0], [0, 0.29, 0, 1.2975]])
    expected_p = torch.tensor([[0, 0, 0, 0], [0.03625, 0, 0.66, 0], [0, 0, 0, 0], [0, 0, 0.5875, 0.0725]])
    torch.testing.assert_close(option.u.rows, expected_u)
    torch.testing.assert_close(option.p.rows, expected_p)


def test_replayed_needs_the_transitions(house):
    options = option_set(house, iterations=30, model_iterations=5, model_learning="replayed")
    with pytest.raises(ValueError, match="needs the replayed transitions"):
        options.update(TransitionModel.exact(house))


# -- the replayed rule in the limit ---------------------------------------------------------------
def true_replay(world: World, per_pair: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``per_pair`` transitions of every state-action pair drawn from the true dynamics."""
    rng = np.random.default_rng(seed)
    cells = np.repeat(np.arange(world.n_cells), 4 * per_pair)
    actions = np.tile(np.repeat(np.arange(4), per_pair), world.n_cells)
    return cells, actions, world.step_cells(cells, actions, rng)


@pytest.mark.parametrize("per_pair, limits", [(20, (0.3, 0.05, 0.03)), (2000, (0.03, 3e-3, 3e-3))])
def test_replayed_learning_on_a_long_replay_converges_to_the_exact_model(house, per_pair, limits):
    """household_2x2 (slip 0.2), models learned by replayed TD only from ``per_pair`` sampled true
    transitions of every pair (inner options' calls composed from their own replayed models); the
    policies are planned in a wrong model, the house without slip, so that only the replay can
    teach the true dynamics (simulated backups in that model are off by more than 5 times the
    limits at 2,000 a pair: 0.32 / 0.053 / 0.035, the last check).
    The fixed point is the model under the replay's empirical next-state frequencies, so its error
    falls with the sample as about 1/√n. Measured (seed 0), worst over options, rel. L1 of U /
    rel. L1 of P / E[γᵏ] error: 0.22 / 0.039 / 0.019 at 20 a pair, 0.020 / 0.0021 / 0.0016 at
    2,000 (U 0.005 at 20,000 with the policies of the true model). U's relative error is the
    larger because its mass is spread over every cell the option crosses, P's is mostly at the goal."""
    no_slip = TransitionModel.exact(World.from_map("household_2x2", slip=0.0))
    replay = true_replay(house, per_pair, seed=0)
    errors = {}
    for learning in ("replayed", "simulated"):
        options = option_set(house, iterations=300, model_iterations=300, model_learning=learning)
        options.update(no_slip, transitions=replay)
        checks = check_options(options)
        errors[learning] = [worst(checks, m) for m in ("u_rel_l1", "p_rel_l1", "gamma_k_error")]
        assert max(o.td_residual for o in options) <= 1e-4
    assert all(e <= limit for e, limit in zip(errors["replayed"], limits)), errors
    if per_pair == 2000:
        assert all(e > 5 * limit for e, limit in zip(errors["simulated"], limits)), errors


def test_a_run_logs_how_far_each_option_update_got():
    """``options/<name>/td_residual`` and ``value_residual``: within the tolerances after the
    updates of a short FourRooms run (the defaults: sweeps to the tolerance, cap far above)."""
    config = load_config(
        TrainConfig, None, ["env.id=hel_torch/FourRooms-v0", "agent=surprise_hel", "options.every=200",
                            "run.progress=false", "eval.images=false"],
    )  # fmt: skip
    trainer = Trainer(config)
    trainer.take_steps(1000)
    metrics = trainer.metrics()
    names = [o.name for o in trainer.agent.options if o.learned]
    assert names
    for name in names:
        assert metrics[f"options/{name}/td_residual"] <= config.options.model_tolerance
        assert metrics[f"options/{name}/value_residual"] <= config.options.value_tolerance


# -- what the data allows: hel-check-options' split of the error ----------------------------------
def test_replay_dynamics_are_the_replayed_frequencies(house):
    """ReplayDynamics by hand: a pair tried 4 times (3 to one cell, 1 to another) gets 3/4 and 1/4;
    a pair never replayed keeps the true Q; each row still sums to 1."""
    true_next, true_probs = house.true_transitions()
    s, a = house.cell(2, 2), 1
    outcomes = true_next[s, a][true_probs[s, a] > 0]
    assert len(outcomes) >= 2
    replay = np.array([(s, a, outcomes[0])] * 3 + [(s, a, outcomes[1])]).T
    data = ReplayDynamics(house, *replay)
    next_cells, probs = data.true_transitions()
    np.testing.assert_array_equal(next_cells, true_next)
    got = {int(c): p for c, p in zip(next_cells[s, a], probs[s, a]) if p > 0}
    assert got == {int(outcomes[0]): 0.75, int(outcomes[1]): 0.25}
    np.testing.assert_array_equal(probs[s, 0], true_probs[s, 0])
    np.testing.assert_allclose(probs.sum(-1), 1.0)
    assert data.untried == house.n_cells * 4 - 1 and data.n_cells == house.n_cells


def test_replayed_options_are_exact_for_their_data_and_planned_in_it(house):
    """Replayed learning from 20 true transitions a pair, the policies planned in a wrong model
    (no slip) where the replay is silent: the learned models equal the models exact for the
    replay (rule error ≤ 1e-3; all that is left against the truth is the data's error), and every
    policy is as fast as the option planned optimally in the replay's world (step_ratio within
    1e-3 of step_ratio_data), because it is planned there. Simulated learning in the wrong model
    is far from the replay's models (rule error > 0.1): the split tells the two apart."""
    no_slip = TransitionModel.exact(World.from_map("household_2x2", slip=0.0))
    replay = true_replay(house, 20, seed=0)
    data = ReplayDynamics(house, *replay)
    for learning in ("replayed", "simulated"):
        options = option_set(house, iterations=300, model_iterations=300, model_learning=learning)
        options.update(no_slip, transitions=replay)
        checks = check_options(options, data)
        rule = max(c["u_rel_l1_rule"] for c in checks.values())
        if learning == "simulated":
            assert rule > 0.1, rule
            continue
        assert rule <= 1e-3 and max(c["p_rel_l1_rule"] for c in checks.values()) <= 1e-3, checks
        for name, c in checks.items():
            assert c["u_rel_l1"] == pytest.approx(c["u_rel_l1_data"], abs=1e-3), name
            assert c["step_ratio"] == pytest.approx(c["step_ratio_data"], abs=1e-3), name
            assert c["u_rel_l1_data"] > 0.01, name  # 20 a pair: not the truth


def test_an_inner_call_keeps_all_the_mass_of_the_inner_model(house):
    """``options.successors`` cuts the model's backups, never an inner option's P^c: with one
    successor kept, a door option whose P^c row (by hand) ends at three cells still offers the goal
    option that calls it all three, with their weights."""
    options = option_set(house, successors=1, iterations=300, model_iterations=300)
    options.update(TransitionModel.exact(house))
    outer, inner = options.options["g1"], options.options["D1"]
    assert inner in options.usable_inside(outer)
    start = int(inner.cells[np.flatnonzero(inner.startable)[0]])
    ends = [inner.goal] + [int(c) for c in inner.cells[inner.outside.numpy()] if c != inner.goal][:2]
    assert all(outer.local[c] >= 0 for c in ends) and outer.local[start] >= 0
    with torch.no_grad():
        inner.p.rows[inner.local[start]] = 0.0
        inner.p.rows[inner.local[start], inner.local[ends]] = torch.tensor([0.6, 0.2, 0.1])
    succ = options._inner_successors(outer, inner)
    row = int(np.flatnonzero(outer.states.numpy() == outer.local[start])[0])
    got = {int(outer.cells[c]): float(w) for c, w in zip(succ.cells[row], succ.weights[row]) if w > 0}
    assert got == pytest.approx({ends[0]: 0.6, ends[1]: 0.2, ends[2]: 0.1})


def test_an_inner_option_is_called_where_it_is_nearly_as_good(house):
    """π_o by hand (``OptionSet._choose``, call_within = 0.01): the best choice, unless an inner
    option is worth at least 99% of it; among such calls the last (widest). Values per row:
    primitives 0–3, then inner options 4 and 5."""
    options = option_set(house, iterations=1, model_iterations=1)
    q = torch.tensor(
        [
            [0.50, 0.40, 0.0, 0.0, 0.496, 0.30],  # option 4 within 1% of the best primitive: call it
            [0.50, 0.40, 0.0, 0.0, 0.480, 0.30],  # 4% short: the primitive
            [0.50, 0.40, 0.0, 0.0, 0.499, 0.60],  # option 5 is the best outright (and the widest near one)
            [0.50, 0.40, 0.0, 0.0, 0.497, 0.498],  # both within 1%: the last
            [0.10, 0.90, 0.0, 0.0, -torch.inf, -torch.inf],  # no inner option available here
        ]
    )
    assert options._choose(q).tolist() == [4, 0, 5, 5, 1]
    assert options._choose(q[:, :4]).tolist() == [0, 0, 0, 0, 1]  # no inner options at all


def test_a_one_hot_models_successors_are_the_cells_each_pair_has_shown(house):
    """The simulated backups read a one-hot model on each pair's support, most likely first: a pair that
    has shown two next cells offers those two with their P (γ·P: not renormalised, the model's share off
    them is spread over every other cell and none of it is kept); with one successor kept, the likelier
    alone; a pair never tried offers nothing (its P is 1/n everywhere: which n-th a top-k of the dense row
    would keep is arbitrary)."""
    model = TransitionModel(OneHotFeatures(house.n_cells), house.n_cells, 4, lr=1.0)
    options = option_set(house, iterations=30, model_iterations=30)
    option = next(o for o in options if len(o.states) > 1)
    s = int(option.states[0])
    cell = int(option.cells[s])
    inside = [int(c) for c in option.cells[option.states[1:3].numpy()]]  # two cells of L^o
    for _ in range(20):  # action 1 at the cell: 3 samples to one cell for each to the other
        model.learn(*(torch.tensor(v) for v in ([cell] * 4, [1] * 4, [inside[0]] * 3 + [inside[1]])))
    probs = model.probs(torch.tensor([cell]), torch.tensor([1]))[0]
    assert probs[inside[0]] > probs[inside[1]] and 0.5 < probs[inside].sum() < 1.0  # most of P, not all of it
    for k, shown in ((6, inside), (1, inside[:1])):
        options.k = k
        untried, tried = options._primitive_successors(option, model)[:2]
        assert option.cells[tried.cells[s, : len(shown)].numpy()].tolist() == shown
        torch.testing.assert_close(tried.weights[s, : len(shown)], GAMMA * probs[shown])
        assert (tried.weights[s, len(shown) :] == 0).all() and (untried.weights[s] == 0).all()
