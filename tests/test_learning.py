"""Features, the transition model, the intrinsic reward and value iteration, against numbers."""

import math

import numpy as np
import pytest
import torch

from hel_torch.envs import World
from hel_torch.learning.evaluation import ModelEvaluator
from hel_torch.learning.features import CompactFeatures, FeatureLinear, Features, OneHotFeatures
from hel_torch.learning.intrinsic_reward import IntrinsicReward, alpha_rule
from hel_torch.learning.replay import ReplayBuffer, ReplayTable
from hel_torch.learning.transition_model import TransitionModel
from hel_torch.learning.value_iteration import LinearValues


class DenseOneHot(Features):
    """One-hot features that models must multiply, not gather: the reference for the gather path."""

    one_hot = False
    active = 1

    def __init__(self, n):
        self.dim = n
        self.table = torch.eye(n)

    def encode(self, cells):
        return self.table[cells]


@pytest.fixture(scope="module")
def fourrooms():
    return World.from_map("fourrooms")


def random_batch(world, size, seed):
    rng = np.random.default_rng(seed)
    cells = rng.integers(0, world.n_cells, size)
    actions = rng.integers(0, 4, size)
    next_cells = world.step_cells(cells, actions, rng)
    return torch.from_numpy(cells), torch.from_numpy(actions), torch.from_numpy(next_cells)


def test_compact_features(fourrooms):
    phi = CompactFeatures(fourrooms)
    assert phi.dim == 13 + 13 + 4 + 1
    encoded = phi.encode(torch.arange(fourrooms.n_cells))
    assert (encoded.sum(1) == 3).all()
    r, c = fourrooms.rc(fourrooms.start_cell)
    assert encoded[fourrooms.start_cell].nonzero().flatten().tolist() == [r, 13 + c, 26 + 1]
    door = fourrooms.subgoals["H1"]
    assert encoded[door, 26] == 1  # doorways use room slot 0


def test_next_values_on_the_support_equal_the_dense_product(fourrooms):
    """E_P[V(s')] from each pair's support plus the shared remainder equals P @ V computed densely,
    for a model trained on random transitions (some pairs never tried), for the exact model, and
    after a checkpoint round trip; the support is exactly the set of trained next states."""
    n = fourrooms.n_cells
    model = TransitionModel(OneHotFeatures(n), n, 4, lr=1.0)
    trained = set()
    for step in range(200):
        cells, actions, next_cells = random_batch(fourrooms, 8, seed=step)
        model.learn(cells, actions, next_cells)
        trained |= {(c * 4 + a, s2) for c, a, s2 in zip(cells.tolist(), actions.tolist(), next_cells.tolist())}
    on_support = {(p, int(s2)) for p in range(n * 4) for s2 in model.support[p, : model.support_size[p]]}
    assert on_support == trained and (model.support_size == 0).any()
    restored = TransitionModel(OneHotFeatures(n), n, 4, lr=1.0)
    restored.load_state_dict(model.state_dict())
    v = torch.randn(n, generator=torch.Generator().manual_seed(0)) * 50
    cells = torch.arange(n)
    for m in (model, restored, TransitionModel.exact(fourrooms)):
        dense = m.probs_all_actions(cells) @ v
        torch.testing.assert_close(m.next_values(cells)(v), dense, rtol=1e-5, atol=1e-4)
        torch.testing.assert_close(m.next_values(cells[:3])(v), dense[:3], rtol=1e-5, atol=1e-4)  # the dense path


def test_gather_path_equals_dense_path(fourrooms):
    """One-hot models read and update by gathering; a dense matmul must give the same numbers."""
    n = fourrooms.n_cells
    gather, dense = OneHotFeatures(n), DenseOneHot(n)
    models = [TransitionModel(f, n, 4, lr=0.7) for f in (gather, dense)]
    lins = [FeatureLinear(f, 5, bias=True, init=0.3) for f in (gather, dense)]
    for step in range(20):
        cells, actions, next_cells = random_batch(fourrooms, 32, seed=step)
        losses = [-float(m.learn(cells, actions, next_cells).mean()) for m in models]
        assert losses[0] == pytest.approx(losses[1], abs=1e-6)
        grad = torch.randn(32, 5, generator=torch.Generator().manual_seed(step))
        for lin in lins:
            lin.sgd_step(cells, grad, lr=0.5)
    probe = torch.arange(n)
    torch.testing.assert_close(models[0].log_probs_all_actions(probe), models[1].log_probs_all_actions(probe))
    # The one-hot step is taken on the support (TransitionModel.learn): its logits differ from the dense
    # step's by one constant per pair, which softmax does not see, and are untouched off the support.
    shift = (models[0].logits.rows - models[1].logits.rows).view(-1, n)
    torch.testing.assert_close(shift, shift[:, :1].expand_as(shift), atol=1e-5, rtol=0)
    untouched = torch.ones(n * 4, n, dtype=torch.bool)
    for pair in range(n * 4):
        untouched[pair, models[0].support[pair, : models[0].support_size[pair]]] = False
    assert (models[0].logits.rows.view(-1, n)[untouched] == 0).all()
    torch.testing.assert_close(lins[0](probe), lins[1](probe))
    torch.testing.assert_close(lins[0](probe), lins[0].dense(probe))
    cells, actions, next_cells = random_batch(fourrooms, 64, seed=99)
    torch.testing.assert_close(
        models[0].log_prob(cells, actions, next_cells), models[1].log_prob(cells, actions, next_cells)
    )
    torch.testing.assert_close(models[0].expected_next_features(probe), models[1].expected_next_features(probe))


def test_one_hot_sgd_step_is_the_tabular_update(fourrooms):
    lin = FeatureLinear(OneHotFeatures(fourrooms.n_cells), 2)
    cells = torch.tensor([3, 3, 7])
    lin.sgd_step(cells, torch.tensor([[1.0, 0.0], [3.0, 2.0], [-1.0, 4.0]]), lr=1.0)
    # cell 3 moves by minus the mean of its two errors, cell 7 by minus its own
    torch.testing.assert_close(lin(torch.tensor([3, 7, 0])), torch.tensor([[-2.0, -1.0], [1.0, -4.0], [0.0, 0.0]]))


def kl_true_vs_model(world, model):
    next_cells, probs = world.true_transitions()
    log_p = model.log_probs_all_actions(torch.arange(world.n_cells)).numpy()
    at = np.take_along_axis(log_p, next_cells, axis=2)
    q_log = np.where(probs > 0, np.log(np.where(probs > 0, probs, 1.0)), 0.0)
    return float((probs * (q_log - at)).sum(-1).mean())


@pytest.mark.parametrize("features", ["onehot", "compact"])
def test_transition_model_learns_fourrooms(fourrooms, features):
    """Replayed uniform transitions of FourRooms: the loss falls and KL(Q‖P) ends small.

    One-hot can represent Q exactly; plain SGD on softmax logits removes the mass on impossible
    next states only as 1/t, so after 3000 minibatches at lr 0.5 (≈230 updates per pair) we ask
    mean KL below 0.2 nats (measured 0.146; 0.103 after 6000). Compact features cannot represent
    Q exactly; they must still beat the uniform model (KL = log 104 − H(Q) ≈ 4.0): below 1.0.
    """
    n = fourrooms.n_cells
    phi = OneHotFeatures(n) if features == "onehot" else CompactFeatures(fourrooms)
    model = TransitionModel(phi, n, 4, lr=0.5)
    replay = ReplayBuffer(50_000, seed=0)
    for c, a, s2 in zip(*(t.tolist() for t in random_batch(fourrooms, 20_000, seed=1))):
        replay.add(c, a, s2)
    kl_start = kl_true_vs_model(fourrooms, model)
    losses = [-float(model.learn(*replay.sample(32)).mean()) for _ in range(3000)]
    kl_end = kl_true_vs_model(fourrooms, model)
    assert kl_start == pytest.approx(math.log(n) - 0.5, abs=0.3)
    assert losses[0] == pytest.approx(math.log(n), abs=1e-5)
    # Q's entropy is 0.64 nats per pair at slip 0.2: the floor the loss can reach.
    assert np.mean(losses[-200:]) < (0.85 if features == "onehot" else 1.3)
    assert kl_end < (0.2 if features == "onehot" else 1.0)
    assert torch.isfinite(model.log_probs_all_actions(torch.arange(n))).all()
    assert model.probs_all_actions(torch.arange(n)).min() > 0
    # P of chosen pairs (what the options' successors read) is the same numbers as those rows of every action's
    cells, actions = torch.randint(0, n, (50,)), torch.randint(0, 4, (50,))
    every = model.probs_all_actions(cells)[torch.arange(50), actions]
    torch.testing.assert_close(model.probs(cells, actions), every, rtol=0, atol=0)


def test_the_evaluator_splits_the_kl_at_the_next_states_never_seen(fourrooms):
    """ModelEvaluator's KL(Q‖P) against the sum written out outcome by outcome, and its part on the next
    states a pair never showed: all of it for an untrained model (log n − H(Q) a pair), the terms of the
    outcomes never drawn (read from the training data, not from the model) after some training, none once
    every outcome of every pair has been trained on; a compact model has no support and no such part."""
    n = fourrooms.n_cells
    evaluate = ModelEvaluator(fourrooms, samples_per_pair=1)
    next_cells, probs = fourrooms.true_transitions()
    q_log = np.where(probs > 0, np.log(np.where(probs > 0, probs, 1.0)), 0.0)

    model = TransitionModel(OneHotFeatures(n), n, 4, lr=1.0)
    untrained = evaluate(model)
    entropy = -(probs * q_log).sum(-1).mean()
    assert untrained["kl"] == pytest.approx(math.log(n) - entropy, rel=1e-6)
    assert untrained["kl_unseen"] == pytest.approx(untrained["kl"], rel=1e-9)

    cells, actions, nexts = random_batch(fourrooms, 600, seed=3)  # about 1.4 draws a pair: many outcomes unseen
    for start in range(0, 600, 30):
        model.learn(cells[start : start + 30], actions[start : start + 30], nexts[start : start + 30])
    drawn = set(zip(cells.tolist(), actions.tolist(), nexts.tolist()))
    log_p = model.log_probs_all_actions(torch.arange(n)).double().numpy()
    total = unseen = 0.0
    by_pair = np.zeros((n, 4))
    all_shown = np.ones((n, 4), dtype=bool)
    for s in range(n):
        for a in range(4):
            for k in np.flatnonzero(probs[s, a] > 0):
                term = probs[s, a, k] * (q_log[s, a, k] - log_p[s, a, next_cells[s, a, k]])
                total += term
                by_pair[s, a] += term
                shown = (s, a, int(next_cells[s, a, k])) in drawn
                unseen += term if not shown else 0.0
                all_shown[s, a] &= shown
    trained = evaluate(model)
    assert trained["kl"] == pytest.approx(total / (4 * n), rel=1e-5)
    assert trained["kl_unseen"] == pytest.approx(unseen / (4 * n), rel=1e-5)
    pair_kl, pair_shown = evaluate.pair_kl(model)  # the same, pair by pair (benchmarks/kl_by_tries.py)
    np.testing.assert_allclose(pair_kl, by_pair, rtol=1e-5, atol=1e-9)
    assert np.array_equal(pair_shown, all_shown) and 0 < all_shown.sum() < all_shown.size
    assert trained["kl_unseen"] > 0.1 * trained["kl"]  # no law: the seen outcomes' part may be negative too

    every = np.argwhere(probs > 0)  # every (s, a, k) with Q > 0, once
    s, a, k = every.T
    model.learn(torch.from_numpy(s), torch.from_numpy(a), torch.from_numpy(next_cells[s, a, k]))
    assert evaluate(model)["kl_unseen"] == 0.0
    assert "kl_unseen" not in evaluate(TransitionModel(CompactFeatures(fourrooms), n, 4, lr=1.0))


# -- intrinsic reward: Eq. 11 branches by hand (alpha 0.05, threshold 0.1, shrink 0.5) --------------
@pytest.mark.parametrize(
    "r_int, m, expected_alpha, expected_r",
    [
        (0.8, 0.5, 0.05, 0.8 + 0.05 * math.log(0.5)),  # r > 0.1: α = 0.05
        (0.2, 1e-3, (0.2 - 0.05) / -math.log(1e-3), 0.05),  # r > 0.1, step capped at 0.5·threshold
        (0.08, 0.9, 0.05, 0.08 + 0.05 * math.log(0.9)),  # r ≤ 0.1, small step: α = 0.05
        (0.08, 0.01, 0.5 * 0.08 / -math.log(0.01), 0.04),  # r ≤ 0.1: at most half of r removed
        (0.3, 1.0, 0.05, 0.3),  # m = 1: the model knows the pair, no change
    ],
)
def test_alpha_rule_branches(r_int, m, expected_alpha, expected_r):
    alpha = alpha_rule(r_int, math.log(m), alpha=0.05, threshold=0.1, shrink=0.5)
    assert alpha == pytest.approx(expected_alpha, rel=1e-12)
    assert r_int + alpha * math.log(m) == pytest.approx(expected_r, rel=1e-9)


def test_intrinsic_update_applies_the_rule(fourrooms):
    reward = IntrinsicReward(OneHotFeatures(fourrooms.n_cells), 4)
    assert (reward(torch.arange(fourrooms.n_cells)) == 1.0).all()
    new, alpha = reward.update(5, 2, math.log(0.25))
    assert alpha == 0.05 and new == pytest.approx(1 + 0.05 * math.log(0.25), abs=1e-6)
    row = reward(torch.tensor([5, 6]))
    assert row[0, 2] == pytest.approx(new, abs=1e-6)
    assert row[0, [0, 1, 3]].tolist() == [1.0, 1.0, 1.0] and (row[1] == 1.0).all()


@pytest.mark.parametrize("features", ["onehot", "compact"])
def test_expected_rule_reads_back_its_estimate(fourrooms, features):
    """intrinsic.rule=expected with either features: right after its update a pair reads k̂ / (2k) (compact
    features share weights, so other pairs move too, but the updated one lands on its value)."""
    phi = OneHotFeatures(fourrooms.n_cells) if features == "onehot" else CompactFeatures(fourrooms)
    reward = IntrinsicReward(phi, 4, rule="expected")
    rng = np.random.default_rng(2)
    for _ in range(300):
        cell, action = int(rng.integers(fourrooms.n_cells)), int(rng.integers(4))
        visits, outcomes = int(rng.integers(1, 40)), int(rng.integers(1, 5))
        new, _ = reward.update(cell, action, visits=visits, outcomes=outcomes)
        assert new == pytest.approx(min(1.0, outcomes / (2 * visits)))
        read = float(reward(torch.tensor([cell]))[0, action])
        assert read == pytest.approx(max(new, reward.floor), abs=1e-5)


@pytest.mark.parametrize("features", ["onehot", "compact"])
def test_intrinsic_reward_monotone_and_in_unit_interval(fourrooms, features):
    phi = OneHotFeatures(fourrooms.n_cells) if features == "onehot" else CompactFeatures(fourrooms)
    reward = IntrinsicReward(phi, 4)
    rng = np.random.default_rng(0)
    all_cells = torch.arange(fourrooms.n_cells)
    before = reward(all_cells)
    for _ in range(5000):
        cell, action = int(rng.integers(fourrooms.n_cells)), int(rng.integers(4))
        log_m = float(np.log(rng.uniform(1e-6, 1.0)))
        old = float(reward(torch.tensor([cell]))[0, action])
        new, _ = reward.update(cell, action, log_m)
        assert 0.0 < new <= old <= 1.0, (new, old)
        if features == "onehot":
            assert new < old and float(reward(torch.tensor([cell]))[0, action]) == pytest.approx(new, abs=1e-6)
    after = reward(all_cells)
    assert (after <= before + 1e-7).all() and (after > 0).all() and (after <= 1).all()


def test_log_mass_of_the_seen_next_states():
    model = TransitionModel(OneHotFeatures(4), 4, 4, lr=1.0)
    with torch.no_grad():
        model.logits.rows.view(4, 4, 4)[2, 1] = torch.log(torch.tensor([0.5, 0.2, 0.2, 0.1])) + 3.0  # any shift
    assert model.log_mass(2, 1, [0, 3]) == pytest.approx(math.log(0.6), abs=1e-6)
    assert model.log_mass(0, 0, [1]) == pytest.approx(math.log(0.25), abs=1e-6)  # untrained: uniform


# -- gradient value iteration against exact dynamic programming -------------------------------------
def exact_values(q_matrix, rewards, gamma, sweeps=2000):
    v = np.zeros(q_matrix.shape[0])
    for _ in range(sweeps):
        v = (rewards + gamma * q_matrix @ v).max(1)
    return v


def test_value_iteration_matches_dynamic_programming(fourrooms):
    """Known reward on FourRooms (1 for every action in the hallway H4, 0 elsewhere, plus a small
    action-dependent term), true Q as the model: one-hot gradient VI with η = 1 is exact VI."""
    n, gamma = fourrooms.n_cells, 0.9
    q = fourrooms.transition_matrix(np.float64)
    rewards = np.zeros((n, 4))
    rewards[fourrooms.subgoals["H4"]] = 1.0
    rewards += 0.01 * np.arange(4)
    v_exact = exact_values(q, rewards, gamma)
    values = LinearValues(OneHotFeatures(n))
    cells = torch.arange(n)
    r, q_t = torch.from_numpy(rewards).float(), torch.from_numpy(q).float()

    def q_of_values(v_all):
        return r + gamma * q_t @ v_all

    residual = values.sweep(cells, q_of_values, lr=1.0, iterations=300)
    assert residual < 1e-4
    np.testing.assert_allclose(values(cells).numpy(), v_exact, atol=1e-3)
    greedy = q_of_values(values.all_values()).argmax(1).numpy()
    exact_greedy = (rewards + gamma * q @ v_exact).argmax(1)
    assert (greedy == exact_greedy).mean() > 0.98  # ties aside, the same policy


def test_compact_values_of_all_cells_match_per_cell_values(fourrooms):
    values = LinearValues(CompactFeatures(fourrooms), initial_value=3.0)
    with torch.no_grad():
        values.theta.rows.normal_(generator=torch.Generator().manual_seed(0))
    cells = torch.arange(fourrooms.n_cells)
    torch.testing.assert_close(values.all_values(), values(cells))


def test_optimistic_initial_values(fourrooms):
    for phi in (OneHotFeatures(fourrooms.n_cells), CompactFeatures(fourrooms)):
        values = LinearValues(phi, initial_value=20.0)
        torch.testing.assert_close(values(torch.arange(fourrooms.n_cells)), torch.full((fourrooms.n_cells,), 20.0))


def test_a_replay_table_serves_each_run_as_its_own_buffer_would():
    """B runs' buffers in one array: each run's minibatch is its newest transition, then draws of its
    own generator from its own transitions (here past a wrap-around of the capacity), exactly as the
    same buffer on its own would give them."""
    seeds, capacity, batch = [3, 7, 11], 4, 5
    table = ReplayTable(capacity, seeds)
    alone = [ReplayBuffer(capacity, seed) for seed in seeds]
    rng = np.random.default_rng(0)
    for step in range(6):
        cells, actions, next_cells = rng.integers(0, 50, 3), rng.integers(0, 4, 3), rng.integers(0, 50, 3)
        table.add(cells, actions, next_cells)
        for b, buffer in enumerate(alone):
            buffer.add(int(cells[b]), int(actions[b]), int(next_cells[b]))
        drawn = table.sample_with_newest(batch)  # [3, B, batch]
        for b, buffer in enumerate(alone):
            want = np.stack([t.numpy() for t in buffer._at(buffer._with_newest(batch))])
            np.testing.assert_array_equal(drawn[:, b], want)
            assert tuple(drawn[:, b, 0]) == (cells[b], actions[b], next_cells[b])  # the newest in front
            assert len(table.member(b)) == min(step + 1, capacity)
    for b in range(len(seeds)):
        np.testing.assert_array_equal(table.member(b).transitions(), alone[b].transitions())
