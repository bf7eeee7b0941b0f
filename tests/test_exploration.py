"""Surprise-HEL's exploration by hand-made cases: the r_int rules, the area measures, the override
of Alg. 2 (HierarchicalExplorer.decide), options that hand the decision back where they know no
way, and an option execution by every explorer that says it uses options."""

import math

import numpy as np
import pytest
import torch

from hel_torch.config import TrainConfig
from hel_torch.configtools import ConfigError, load_config
from hel_torch.envs import World
from hel_torch.envs.world import N_ACTIONS
from hel_torch.experiments.option_check import check_option, live_states
from hel_torch.explorers.agent import ExplorationAgent
from hel_torch.explorers.bonuses import CountBonus
from hel_torch.explorers.explorer import EXPLORERS, HierarchicalExplorer
from hel_torch.learning.features import OneHotFeatures
from hel_torch.learning.intrinsic_reward import IntrinsicReward
from hel_torch.learning.transition_model import TransitionModel
from hel_torch.skills.options import OptionSet, simulate_option


@pytest.fixture(scope="module")
def house():
    return World.from_map("household_2x2")


def make_agent(world: World, explorer: str = "surprise_hel", **options) -> ExplorationAgent:
    config = TrainConfig(agent=explorer)
    for key, value in options.items():
        setattr(config.options, key, value)
    return ExplorationAgent(config, world)


def set_r_int(agent: ExplorationAgent, cells, value: float | np.ndarray) -> None:
    """Make the exploration reward read ``value`` at ``cells`` (one value, or one per action): r_int's
    one-hot table holds offsets from its bias; the count bonus β/√n needs n = (β/value)² visits."""
    reward = agent.intrinsic
    if isinstance(reward, CountBonus):
        reward.counts[cells] = round((reward.beta / value) ** 2)
        return
    with torch.no_grad():
        reward.table.rows[cells] = torch.as_tensor(value, dtype=torch.float32) - reward.table.linear.bias


# -- r_int: the two readings of Eqs. 9–11 by hand -------------------------------------------------------
def test_visits_rule_by_hand():
    """δ = 0.1: r ← 0.9 (r + α log m). From 1 with m = 0.5: 0.9 (1 + 0.05 log 0.5) = 0.868809;
    then m = 1 (the model knows the pair): 0.9 · 0.868809 = 0.781928, and it keeps falling."""
    reward = IntrinsicReward(OneHotFeatures(3), 4, decay=0.1)
    first, alpha = reward.update(1, 2, math.log(0.5))
    assert alpha == 0.05 and first == pytest.approx(0.9 * (1 + 0.05 * math.log(0.5)), abs=1e-6)
    assert first == pytest.approx(0.868809, abs=1e-6)
    second, _ = reward.update(1, 2, 0.0)
    assert second == pytest.approx(0.781928, abs=1e-6)
    for _ in range(200):
        last, _ = reward.update(1, 2, 0.0)
    assert last == pytest.approx(max(0.781928 * 0.9**200, reward.floor), rel=1e-3)
    table = reward(torch.arange(3))
    assert float(table[1, 2]) == pytest.approx(last, rel=1e-3) and (table[[0, 2]] == 1).all()


def test_root_rule_by_hand():
    """The k-th visit keeps √(k / (k + 1)): from 1 with m = 0.5, √(1/2) (1 + 0.05 log 0.5) = 0.682601;
    then m = 1: · √(2/3) = 0.557341; after K visits with m = 1 from then on, 0.682601 · √(2 / (K + 1))."""
    reward = IntrinsicReward(OneHotFeatures(3), 4, rule="root")
    first, alpha = reward.update(1, 2, math.log(0.5), visits=1)
    assert alpha == 0.05 and first == pytest.approx(0.682601, abs=1e-6)
    second, _ = reward.update(1, 2, 0.0, visits=2)
    assert second == pytest.approx(0.557341, abs=1e-6)
    for k in range(3, 101):
        last, _ = reward.update(1, 2, 0.0, visits=k)
    assert last == pytest.approx(0.682601 * math.sqrt(2 / 101), rel=1e-4)
    with pytest.raises(ValueError, match="visit count"):
        reward.update(0, 0, 0.0)


def walk_at_random(agent: ExplorationAgent, world: World, steps: int, seed: int) -> None:
    """``steps`` uniform moves from the start cell, each one learned from."""
    rng, cell = np.random.default_rng(seed), world.start_cell
    for _ in range(steps):
        action = int(rng.integers(4))
        next_cell = world.step_cell(cell, action, rng)
        agent.observe(cell, action, next_cell)
        cell = next_cell


def test_root_rule_in_a_run_falls_as_one_over_root_visits(house):
    """With α ≈ 0 (no surprise term) a run's r_int of every pair is initial / √(k + 1) after its k tries:
    the population hands each update the pair's visits, this one included."""
    config = TrainConfig(agent="surprise", seed=3)
    config.intrinsic.rule, config.intrinsic.alpha = "root", 1e-12
    agent = ExplorationAgent(config, house)
    walk_at_random(agent, house, 600, seed=0)
    expected = 1.0 / np.sqrt(agent.tries + 1.0)
    assert (agent.tries > 3).sum() > 20
    np.testing.assert_allclose(agent.intrinsic.every_pair().numpy(), expected, rtol=1e-5)


def test_expected_rule_by_hand():
    """r_int = min(initial, k̂ / (2k)): one visit, one outcome: 1/2; two visits, one outcome: 1/4; a second outcome at
    the third visit: 2/6; ten visits, three outcomes: 0.15 — and it rises again when a new outcome turns up late."""
    reward = IntrinsicReward(OneHotFeatures(3), 4, rule="expected", support="pair")  # runs default to capped (below)
    assert reward.update(0, 1, visits=1, outcomes=1) == (0.5, 0.0)
    assert reward.update(0, 1, visits=2, outcomes=1)[0] == pytest.approx(0.25)
    assert reward.update(0, 1, visits=3, outcomes=2)[0] == pytest.approx(1 / 3)
    assert reward.update(0, 1, visits=10, outcomes=3)[0] == pytest.approx(0.15)
    risen, _ = reward.update(0, 1, visits=11, outcomes=4)
    assert risen == pytest.approx(4 / 22) and risen > 0.15
    assert reward.update(2, 3, visits=1, outcomes=4)[0] == 1.0  # never above initial
    assert float(reward(torch.tensor([0]))[0, 1]) == pytest.approx(4 / 22)
    assert float(reward(torch.tensor([1])).min()) == 1
    with pytest.raises(ValueError, match="distinct next states"):
        reward.update(0, 0, visits=1)
    pooled = IntrinsicReward(OneHotFeatures(3), 4, rule="expected", support="pooled")  # (K − 1) / (2k), K = 3
    assert pooled.update(0, 1, visits=4, outcomes=1, most_outcomes=3)[0] == pytest.approx(0.25)
    assert pooled.update(0, 2, visits=4, outcomes=3, most_outcomes=3)[0] == pytest.approx(0.25)
    assert pooled.update(1, 2, visits=1, outcomes=2, most_outcomes=3)[0] == 1.0
    capped = IntrinsicReward(OneHotFeatures(3), 4, rule="expected", support="capped")  # K = min(k̂ + 1, 3)
    assert capped.update(0, 1, visits=4, outcomes=1, most_outcomes=3)[0] == pytest.approx(1 / 8)
    assert capped.update(0, 2, visits=4, outcomes=2, most_outcomes=3)[0] == pytest.approx(2 / 8)
    assert capped.update(0, 3, visits=4, outcomes=3, most_outcomes=3)[0] == pytest.approx(2 / 8)  # not 3/8: none left
    # Before any pair of the run has shown a second next state (K_run = 1), a tried pair pays the floor: the world
    # looks deterministic, so a pair seen once is known; the first slip anywhere gives it back min(k̂, K_run − 1)/(2k).
    assert capped.update(1, 0, visits=1, outcomes=1, most_outcomes=1)[0] == capped.floor
    assert capped.update(1, 0, visits=2, outcomes=1, most_outcomes=2)[0] == pytest.approx(1 / 4)
    laplace = IntrinsicReward(OneHotFeatures(3), 4, rule="expected", support="pooled", prior_counts=1.0)
    assert laplace.update(0, 1, visits=1, outcomes=1, most_outcomes=3)[0] == pytest.approx(
        2 / 8
    )  # (K − 1) / (2(k + αK))
    assert laplace.update(0, 1, visits=5, outcomes=2, most_outcomes=3)[0] == pytest.approx(2 / 16)


def test_unseen_rule_by_hand():
    """r_int = min(initial, (K − k̂) / (k + K)): with K = 3 (pooled) one visit, one outcome: 2/4; five visits, one
    outcome: 2/8, two: 1/8; every outcome seen: the floor. With K = k̂ + 1 (pair): 1/(k + k̂ + 1)."""
    pooled = IntrinsicReward(OneHotFeatures(3), 4, rule="unseen", support="pooled")
    assert pooled.update(0, 1, visits=1, outcomes=1, most_outcomes=3) == (0.5, 0.0)
    assert pooled.update(0, 1, visits=5, outcomes=1, most_outcomes=3)[0] == pytest.approx(0.25)
    assert pooled.update(0, 1, visits=5, outcomes=2, most_outcomes=3)[0] == pytest.approx(0.125)
    assert pooled.update(0, 1, visits=6, outcomes=3, most_outcomes=3)[0] == pytest.approx(pooled.floor)
    assert pooled.update(1, 0, visits=2, outcomes=4, most_outcomes=3)[0] == pytest.approx(
        pooled.floor
    )  # K is at least k̂
    assert float(pooled(torch.tensor([0]))[0, 1]) == pytest.approx(pooled.floor, rel=0.02)  # float32 storage
    with pytest.raises(ValueError, match="most distinct next states"):
        pooled.update(0, 0, visits=1, outcomes=1)
    pair = IntrinsicReward(OneHotFeatures(3), 4, rule="unseen", support="pair")
    assert pair.update(0, 1, visits=1, outcomes=1)[0] == pytest.approx(1 / 3)
    assert pair.update(0, 1, visits=5, outcomes=2)[0] == pytest.approx(1 / 8)
    assert pair.update(2, 2, visits=9, outcomes=3)[0] == pytest.approx(1 / 13)
    with pytest.raises(ValueError, match="support must be pair, pooled or capped"):
        IntrinsicReward(OneHotFeatures(3), 4, rule="unseen", support="world")


def test_gain_rule_by_hand():
    """r_int = min(initial, (K − 1) / (2k(k + 1))), what the next visit takes off the expected rule's (K − 1)/(2k):
    with K capped at K_run = 3, one visit, one outcome: 1/4; four visits, one outcome: 1/40, two or three: 2/40;
    with K_run = 1 a tried pair is at the floor."""
    gain = IntrinsicReward(OneHotFeatures(3), 4, rule="gain", support="capped")
    assert gain.update(0, 1, visits=1, outcomes=1, most_outcomes=3) == (0.25, 0.0)
    assert gain.update(0, 1, visits=4, outcomes=1, most_outcomes=3)[0] == pytest.approx(1 / 40)
    assert gain.update(0, 2, visits=4, outcomes=2, most_outcomes=3)[0] == pytest.approx(2 / 40)
    assert gain.update(0, 3, visits=4, outcomes=3, most_outcomes=3)[0] == pytest.approx(2 / 40)
    assert gain.update(1, 0, visits=1, outcomes=1, most_outcomes=1)[0] == gain.floor
    expected = IntrinsicReward(OneHotFeatures(3), 4, rule="expected", support="capped")
    before = expected.update(2, 0, visits=4, outcomes=2, most_outcomes=3)[0]
    after = expected.update(2, 0, visits=5, outcomes=2, most_outcomes=3)[0]
    assert before - after == pytest.approx(gain.update(2, 0, visits=4, outcomes=2, most_outcomes=3)[0])
    assert float(gain(torch.tensor([1])).max()) == 1  # an untried action of a tried cell: initial
    with pytest.raises(ValueError, match="distinct next states"):
        gain.update(0, 0, visits=1)


def test_covered_rule_by_hand():
    """intrinsic.covered_rule=unseen: once the run has tried every pair, r_int is (K − k̂)/(k + K) with K pooled
    over the run (K = 3: one outcome in five visits 2/8, two 1/8, three the floor); before, the rule (capped
    expected: 1/10, 2/10, 2/10)."""
    reward = IntrinsicReward(OneHotFeatures(3), 4, rule="expected", support="capped", covered_rule="unseen")
    assert reward.pools_support
    for outcomes, before, after in ((1, 1 / 10, 2 / 8), (2, 2 / 10, 1 / 8), (3, 2 / 10, reward.floor)):
        assert reward.update(0, 1, visits=5, outcomes=outcomes, most_outcomes=3)[0] == pytest.approx(before)
        assert reward.update(0, 1, visits=5, outcomes=outcomes, most_outcomes=3, covered=True)[0] == pytest.approx(
            after
        )
    left = IntrinsicReward(OneHotFeatures(3), 4, rule="expected", support="capped", covered_rule="left")
    # left: unseen's chance plus (k̂ − 1)/(2k) on the seen ones; at 5 visits 2/8 + 0, 1/8 + 1/10, 0 + 2/10;
    # at 3 visits every k̂ reads 1/3
    cases = ((5, 1, 2 / 8), (5, 2, 1 / 8 + 1 / 10), (5, 3, 2 / 10), (3, 1, 1 / 3), (3, 3, 1 / 3))
    for visits, outcomes, after in cases:
        assert left.update(0, 1, visits=visits, outcomes=outcomes, most_outcomes=3, covered=True)[0] == pytest.approx(
            after
        )
    assert left.update(0, 1, visits=5, outcomes=1, most_outcomes=3)[0] == pytest.approx(1 / 10)  # not covered: capped
    stepping = IntrinsicReward(OneHotFeatures(3), 4, rule="visits", decay=0.5, covered_rule="left")
    assert stepping.covered_rule == "same"  # a stepping rule keeps its own fixed point: r ← (1 − δ) r at m = 1
    assert stepping.update(0, 1, 0.0, visits=5, outcomes=1, most_outcomes=3, covered=True)[0] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="covered_rule must be one of same, unseen, left"):
        IntrinsicReward(OneHotFeatures(3), 4, rule="expected", covered_rule="late")
    with pytest.raises(ConfigError, match="intrinsic.covered_rule"):
        load_config(TrainConfig, None, ["intrinsic.covered_rule=late"])


@pytest.mark.parametrize(
    ("rule", "support"),
    [
        ("expected", "pair"),
        ("expected", "pooled"),
        ("expected", "capped"),
        ("unseen", "pooled"),
        ("unseen", "pair"),
        ("gain", "capped"),
    ],
)
def test_rules_by_counts_in_a_run(house, rule, support):
    """In a run every tried pair's r_int is (K − 1)/(2k) (expected: with K = k̂ + 1, the default, k̂/(2k)) or
    (K − k̂)/(k + K) (unseen), k and k̂ counted here from the replay, K = k̂ + 1 (pair), the most distinct next
    states of any pair (pooled: set again at every pair when it grows) or the smaller of the two (capped)."""
    config = TrainConfig(agent="surprise", seed=5)
    config.intrinsic.rule, config.intrinsic.support = rule, support
    agent = ExplorationAgent(config, house)
    walk_at_random(agent, house, 800, seed=1)
    cells, actions, next_cells = agent.replay.transitions()
    tries = np.zeros((house.n_cells, 4))
    np.add.at(tries, (cells, actions), 1)
    distinct = np.zeros((house.n_cells, 4))
    pairs = np.unique(np.stack([cells, actions, next_cells]), axis=1)
    np.add.at(distinct, (pairs[0], pairs[1]), 1)
    k_support = {"pooled": distinct.max(), "pair": distinct + 1, "capped": np.minimum(distinct + 1, distinct.max())}[
        support
    ]
    assert distinct.max() >= 3 and (distinct == 1).sum() > 20 and (distinct >= 2).sum() > 50
    if rule == "unseen":
        value = (k_support - distinct) / np.maximum(tries + k_support, 1)
    elif rule == "gain":
        value = (k_support - 1) / np.maximum(2 * tries * (tries + 1), 1)
    else:
        value = (k_support - 1) / np.maximum(2 * tries, 1)
    expected = np.where(tries > 0, np.clip(value, config.intrinsic.floor, 1.0), 1.0)
    np.testing.assert_allclose(agent.intrinsic.every_pair().numpy(), expected, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("covered_rule", ["unseen", "left"])
def test_covered_rule_in_a_run(house, covered_rule):
    """With an intrinsic.covered_rule a run's r_int is capped expected's while some pair is untried, and from the
    visit that tries the last one, at every pair (K − k̂)/(k + K) (plus (k̂ − 1)/(2k) for ``left``), K the run's
    most distinct next states, k and k̂ counted here from the replay; a run resumed from its checkpoint goes on
    with the covered rule."""
    config = TrainConfig(agent="surprise", seed=5)
    config.intrinsic.covered_rule = covered_rule

    def late(tries, distinct):
        value = (distinct.max() - distinct) / (tries + distinct.max())
        if covered_rule == "left":
            value = value + (distinct - 1) / (2 * tries)
        return np.clip(value, config.intrinsic.floor, 1.0)

    agent = ExplorationAgent(config, house)

    def counted(agent=agent):
        cells, actions, next_cells = agent.replay.transitions()
        tries, distinct = np.zeros((house.n_cells, 4)), np.zeros((house.n_cells, 4))
        np.add.at(tries, (cells, actions), 1)
        pairs = np.unique(np.stack([cells, actions, next_cells]), axis=1)
        np.add.at(distinct, (pairs[0], pairs[1]), 1)
        return tries, distinct

    walk_at_random(agent, house, 150, seed=1)
    tries, distinct = counted()
    assert (tries == 0).any() and not agent.population.covered([0])[0] and distinct.max() >= 2
    capped = (np.minimum(distinct + 1, distinct.max()) - 1) / np.maximum(2 * tries, 1)
    expected = np.where(tries > 0, np.clip(capped, config.intrinsic.floor, 1.0), 1.0)
    np.testing.assert_allclose(agent.intrinsic.every_pair().numpy(), expected, rtol=1e-5, atol=1e-7)
    rng, cell = np.random.default_rng(2), house.start_cell
    for _ in range(5000):  # up to the visit that tries the last pair: every pair is set again there
        action = int(rng.integers(4))
        next_cell = house.step_cell(cell, action, rng)
        agent.observe(cell, action, next_cell)
        cell = next_cell
        if agent.population.covered([0])[0]:
            break
    tries, distinct = counted()
    assert (tries > 0).all()
    np.testing.assert_allclose(agent.intrinsic.every_pair().numpy(), late(tries, distinct), rtol=1e-4, atol=1e-7)
    again = ExplorationAgent(config, house)
    again.load_state_dict(agent.state_dict())
    again.observe(house.start_cell, 0, house.step_cell(house.start_cell, 0, rng))  # a pair tried before, once more
    tries, distinct = counted(again)
    np.testing.assert_allclose(again.intrinsic.every_pair().numpy(), late(tries, distinct), rtol=1e-4, atol=1e-7)


def test_paper_rule_stops_falling_where_the_model_is_right():
    reward = IntrinsicReward(OneHotFeatures(3), 4)  # δ = 0: Eq. 10 to the letter
    first, _ = reward.update(0, 0, math.log(0.5))
    for _ in range(100):
        again, _ = reward.update(0, 0, 0.0)  # m = 1
    assert again == pytest.approx(first, abs=1e-7) == pytest.approx(1 + 0.05 * math.log(0.5), abs=1e-6)


def test_the_rule_is_chosen_by_config(house):
    config = TrainConfig(agent="surprise")
    assert config.intrinsic.rule == "expected"
    assert ExplorationAgent(config, house).intrinsic.rule == "expected"
    config.intrinsic.rule = "visits"
    assert ExplorationAgent(config, house).intrinsic.decay == config.intrinsic.decay > 0
    config.intrinsic.rule = "paper"
    assert ExplorationAgent(config, house).intrinsic.decay == 0.0
    config.intrinsic.rule = "root"
    agent = ExplorationAgent(config, house)
    assert agent.intrinsic.rule == "root" and agent.intrinsic.decay == 0.0


# -- the area measures ----------------------------------------------------------------------------------
def test_area_surprise_reward_is_the_mean_r_int_around_a_cell(house):
    agent = make_agent(house, area_radius=1, area_measure="reward")
    cell = house.cell(2, 2)
    set_r_int(agent, cell, torch.tensor([0.2, 0.4, 0.6, 0.0]))  # mean 0.3
    around = [c for c in range(house.n_cells) if np.abs(house.cell_rc[c] - house.cell_rc[cell]).sum() <= 1]
    assert len(around) == 5  # the cell and its four free neighbours
    expected = (0.3 + 4 * 1.0) / 5  # untried pairs read r_int = 1
    far = house.cell(8, 8)
    assert agent.area_surprise([cell, far]) == pytest.approx([expected, 1.0])


def test_an_area_keeps_to_the_rooms_of_its_centre(house):
    """options.area_rooms (household_2x2, radius 3): the area of (2, 4), in room 1 beside the wall
    with room 2, is its Manhattan neighbourhood less the four cells of room 2 it reaches through the
    wall; the doorway D1 at (2, 5) is in it, and D1's own area spans both rooms it joins. Without
    area_rooms the area is the whole neighbourhood."""
    agent = make_agent(house)
    assert agent.config.options.area_radius == 3 and agent.config.options.area_rooms
    population = agent.population

    def cells(area) -> set[tuple[int, int]]:
        return {tuple(house.cell_rc[c].tolist()) for c in area}

    def manhattan(r: int, c: int) -> set[tuple[int, int]]:
        return cells(np.flatnonzero(np.abs(house.cell_rc - np.array([r, c])).sum(1) <= 3))

    across_the_wall = {(1, 6), (2, 6), (3, 6), (2, 7)}
    assert across_the_wall < manhattan(2, 4)
    assert cells(population.area(house.cell(2, 4))) == manhattan(2, 4) - across_the_wall
    assert (2, 5) in cells(population.area(house.cell(2, 4)))
    assert cells(population.area(house.cell(2, 5))) == manhattan(2, 5)  # a doorway: both of its rooms
    agent.config.options.area_rooms = False
    assert cells(population.area(house.cell(2, 4))) == manhattan(2, 4)


def test_area_surprise_from_the_replay_sample_and_unvisited_cells(house):
    """kl/surprise measures: Σ of the sample's surprises over the area, each unvisited cell one more
    transition at log n; an area the sample missed whose cells are all visited reads log n too."""
    agent = make_agent(house, area_radius=0, area_measure="kl")
    a, b, c = house.cell(1, 1), house.cell(1, 2), house.cell(1, 3)
    agent.visits[[a, b]] = 3
    agent.area_surprise_sum[a], agent.area_surprise_count[a] = 1.5, 3
    log_n = math.log(house.n_cells)
    assert agent.area_surprise([a, b, c]) == pytest.approx([0.5, log_n, log_n])
    agent.config.options.area_radius = 1  # a and b together (plus their other neighbours)
    around_a = [x for x in range(house.n_cells) if np.abs(house.cell_rc[x] - house.cell_rc[a]).sum() <= 1]
    unvisited = sum(agent.visits[x] == 0 for x in around_a)
    expected = (1.5 + unvisited * log_n) / (3 + unvisited)
    assert agent.area_surprise([a])[0] == pytest.approx(expected)


@pytest.mark.parametrize("measure", ["kl", "surprise"])
def test_refresh_area_surprise_sums_the_replay_sample_by_cell(house, measure):
    """A replay of hand-made transitions under a model with known P: per-cell sums of −log P (or of
    log Q̂ − log P with Q̂ the agent's empirical frequencies) and per-cell counts."""
    agent = make_agent(house, area_measure=measure, area_samples=4000)
    agent.model = TransitionModel.exact(house)
    cell = house.cell(2, 2)
    up, slip_left = house.cell(1, 2), house.cell(2, 1)
    for nxt in [up, up, up, slip_left]:
        agent.replay.add(cell, 0, nxt)
        agent.population.count_seen(agent.index, np.array([cell]), np.array([0]), np.array([nxt]))
    agent.refresh_area_surprise()
    sampled = agent.area_surprise_count[cell]
    assert sampled == 4000 and agent.area_surprise_count.sum() == 4000
    q_up, q_left = 0.8, 0.1
    per_up, per_left = -math.log(q_up), -math.log(q_left)
    if measure == "kl":
        per_up, per_left = per_up + math.log(0.75), per_left + math.log(0.25)
    mean = agent.area_surprise_sum[cell] / sampled  # the sample holds about 3/4 "up" transitions
    share_up = (mean - per_left) / (per_up - per_left)
    assert 0.7 < share_up < 0.8


# -- options that hand the decision back ----------------------------------------------------------------
def partly_known_model(world: World, known_cells: np.ndarray) -> TransitionModel:
    """The true dynamics at ``known_cells``; elsewhere every action seems to bump (P(s|s, a) ≈ 1),
    so from there the model knows no way anywhere."""
    model = TransitionModel.exact(world)
    rows = model.logits.rows.view(world.n_cells, 4, -1)
    unknown = np.setdiff1d(np.arange(world.n_cells), known_cells)
    with torch.no_grad():
        rows[unknown] = -30.0
        rows[unknown, :, unknown] = 0.0
    return model


@pytest.mark.parametrize("stop_where_lost", [True, False])
def test_an_option_ends_where_it_knows_no_way(house, stop_where_lost):
    """g1's option on a model that knows only room 1: its value is ~0 in the other rooms of I^o
    (every choice scores about 0 there); it may start only in room 1, and it ends wherever it may
    not start — so every execution ends at the goal or where β^o = 1, never at the step cap."""
    options = OptionSet(house, 6, 0.99, 6, 60, 40, 1.0, 0.05, stop_where_lost)
    options.discover(house.subgoals["g1"])
    option = options.options["g1"]
    room1 = np.flatnonzero(house.cell_room == house.room(house.subgoals["g1"]))
    options.update(partly_known_model(house, room1))
    lost = [c for c in np.flatnonzero(option.initiation) if house.cell_room[c] != house.cell_room[room1[0]]]
    assert lost and not any(option.available(c) for c in lost)
    assert all(option.available(c) for c in room1 if c != option.goal)
    assert all(option.terminates(c) for c in lost) == stop_where_lost
    if not stop_where_lost:
        return
    rng = np.random.default_rng(0)
    for start in [c for c in room1 if c != option.goal][:8]:
        for _ in range(5):
            end, steps = simulate_option(option, int(start), options.options, house, rng, 400)
            assert option.terminates(end) and steps < 400


def test_the_dp_check_leaves_out_the_rows_where_an_option_is_lost(house):
    """hel-check-options measures an option's models only where it acts and goes on (β^o < 1):
    g1 on the model that knows only room 1 is lost in the other rooms of I^o, hands back on
    arrival there, and its rows there describe nothing it does. Corrupting those rows changes no
    error; corrupting one live row does."""
    options = OptionSet(house, 6, 0.99, 6, 60, 40, 1.0, 0.05, True)
    options.discover(house.subgoals["g1"])
    option = options.options["g1"]
    options.update(partly_known_model(house, np.flatnonzero(house.cell_room == house.room(option.goal))))
    acting = option.states.numpy()
    lost = acting[option.beta.numpy()[acting] == 1.0]
    live = live_states(option)
    assert len(lost) and np.array_equal(np.sort(np.concatenate([live, lost])), np.sort(acting))
    assert np.array_equal(live, np.flatnonzero(option.startable))
    before = check_option(option, options.options, house, 0.99)
    with torch.no_grad():
        option.u.rows[lost] += 5.0
        option.p.rows[lost] += 0.5
    after = check_option(option, options.options, house, 0.99)
    assert after == before
    with torch.no_grad():
        option.u.rows[live[0]] += 5.0
    assert check_option(option, options.options, house, 0.99)["u_rel_l1"] > before["u_rel_l1"] + 1e-3


def test_the_options_that_may_start_at_a_cell_follow_their_updates(house):
    """OptionSet.available looks a cell up once between updates: discovered but not learned, no option
    may start anywhere; after an update, those whose learned value reaches the goal from the cell may,
    the same as asking every option (Option.available); a newly discovered option is seen at once."""
    agent = make_agent(house)
    options = agent.options
    cell = house.cell(2, 4)
    options.discover(house.subgoals["D1"])
    assert options.available(cell) == []
    options.update(TransitionModel.exact(house), transitions=agent.replay.transitions())
    assert [o.name for o in options.available(cell)] == ["D1"]
    options.discover_all()
    options.update(TransitionModel.exact(house), transitions=agent.replay.transitions())
    assert len(options.available(cell)) > 1
    assert options.available(cell) == [o for o in options if o.available(cell)]


# -- the override of Alg. 2 -----------------------------------------------------------------------------
def learned_agent(world: World, explorer: str, **options) -> ExplorationAgent:
    """An agent with the true model and every option discovered and learned on it."""
    agent = make_agent(world, explorer, **options)
    agent.model = TransitionModel.exact(world)
    agent.options.discover_all().update(agent.model, transitions=agent.replay.transitions())  # empty replay: the model
    return agent


def test_without_options_in_the_greedy_choice_only_the_override_launches_them(house):
    """options.in_greedy = false: an option worth far more than every primitive is not chosen by the
    greedy choice, nor weighed by the plan; the override still sends the robot to the least known area."""
    cell = house.cell(1, 2)
    for in_greedy in (True, False):
        agent = learned_agent(house, "surprise_hel", in_greedy=in_greedy)
        agent.tries[:] = 1  # everything known alike: no override
        agent.config.planning.covered_plan = "values"  # Q_int decides (the late walk would, every pair tried)
        options = agent.available_options(cell)
        assert options
        set_r_int(agent, np.arange(house.n_cells), 1e-6)
        agent.values.theta.rows[options[0].goal] = 1e3  # reaching this option's goal is worth a lot
        choice = agent.explorer.greedy(agent, cell, agent.greedy_options(cell))
        assert (not isinstance(choice, int)) == in_greedy  # an option, or a primitive
        assert (agent.population._option_map([torch.arange(house.n_cells)]) is not None) == in_greedy
    g2 = house.subgoals["g2"]
    radius = agent.config.options.area_radius
    agent.tries[np.abs(house.cell_rc - house.cell_rc[g2]).sum(1) <= radius, :1] = 0  # g2's area least known
    assert agent.explorer.decide(agent, cell).name == "g2"


BOUND = 100.0  # initial / (1 - gamma): every choice's value where nothing around is known
ONE_ULP_UP = float(np.nextafter(np.float32(BOUND), np.float32(np.inf)))  # 100.0000076...
ONE_ULP_DOWN = float(np.nextafter(np.float32(BOUND), np.float32(0)))


def test_greedy_ties_by_hand():
    """options.greedy_ties: three primitives at the bound, one below it, and options below it and one float32 step
    above it (what the swept option TD gave count at a decision of household 10x10, seed 0, step 3,991, where
    the exact fixed point gives the bound)."""
    from hel_torch.config import OptionsConfig
    from hel_torch.explorers.explorer import greedy_pick

    def picks(q, rule, **settings):
        config = OptionsConfig(greedy_ties=rule, **settings)
        return {greedy_pick(np.array(q), np.random.default_rng(i).random(len(q)), config) for i in range(200)}

    q = [BOUND, BOUND, BOUND, 99.997887, 99.42, ONE_ULP_UP]
    assert picks(q, "exact") == {5}  # the float that rounded up wins every time
    assert picks(q, "primitives") == {0, 1, 2}  # tied: the primitives, each of the three at the bound
    assert picks(q, "options") == {5}
    down = [BOUND, BOUND, BOUND, 99.997887, 99.42, ONE_ULP_DOWN]
    assert picks(down, "exact") == {0, 1, 2}  # one step below: exact never takes it
    assert picks(down, "options") == {5}
    assert picks(down + [BOUND], "options") == {6}  # the best option of those tied
    assert picks([BOUND, BOUND, BOUND, BOUND, BOUND, BOUND], "options") == {4, 5}  # equal options: either
    better = [BOUND, BOUND, BOUND, 99.0, BOUND + 0.01]  # an option better by more than 1e-5 x 100 = 1e-3
    worse = [BOUND, BOUND, BOUND, 99.0, BOUND - 0.01]
    for rule in ("exact", "primitives", "options"):
        assert picks(better, rule) == {4} and picks(worse, rule) == {0, 1, 2}
        assert picks([99.0, 99.5, 98.0, 99.99999], rule) == {3}  # no option: the largest Q, however close
    loose = {"greedy_tie_tolerance": 1e-3}  # 0.1 at the bound: an option 0.05 above is tied, so not taken
    assert picks([BOUND, 99.0, 98.0, 97.0, BOUND + 0.05], "primitives", **loose) == {0}
    assert picks([BOUND, 99.0, 98.0, 97.0, BOUND - 0.05], "options", **loose) == {4}


def test_greedy_near_ties_by_hand():
    """options.near_tie_share: within the primitives, and within the options, a value one float32 step from the
    group's best is tied with it (what count's plan gave two primitives at household 10x10 seed 4, step 1,120,
    99.9953995 against 99.9953918 with the swept option TD, both 99.9953918 with the exact one); one further
    than the share of |Q| is not; with greedy_ties=exact every choice is one group."""
    from hel_torch.config import OptionsConfig
    from hel_torch.explorers.explorer import greedy_pick

    def picks(q, share, rule="primitives"):
        config = OptionsConfig(greedy_ties=rule, near_tie_share=share)
        return {greedy_pick(np.array(q), np.random.default_rng(i).random(len(q)), config) for i in range(200)}

    seed_4 = [99.6970139, 99.9953308, 99.9953995, 99.9953918]
    assert picks(seed_4, 0.0) == {2}  # the float that rounded up, every time
    assert picks(seed_4, 1e-5) == {1, 2, 3}  # 99.9953308 is 6.9e-5 below: within 1e-5 x 99.995 = 1e-3
    assert picks(seed_4, 1e-7) == {2, 3}  # about one float32 step: 2 and 3 tie, not 1
    assert picks([99.0, 99.99, 100.0, 98.0], 1e-5) == {2}  # 0.01 below the best: not tied
    bound_ties = [BOUND, ONE_ULP_DOWN, 99.0, 99.0, ONE_ULP_UP, BOUND]  # four primitives, then two options
    assert picks(bound_ties, 1e-5) == {0, 1}  # options: never
    assert picks(bound_ties, 1e-5, rule="options") == {4, 5}
    assert picks(bound_ties, 0.0, rule="options") == {4}
    # exact: one group; 1e-7 x 100 = 1e-5 reaches one float32 step below the best (7.6e-6), not two
    assert picks(bound_ties, 1e-7, rule="exact") == {0, 4, 5}
    assert picks([50.0, 50.0 + 1e-4, 49.0, 10.0], 1e-5, rule="exact") == {0, 1}  # no option: the same rule


@pytest.mark.parametrize("ties", ["exact", "primitives", "options"])
@pytest.mark.parametrize("nudge", [-2e-4, +2e-4, +0.5])
def test_an_option_tied_with_the_primitives_at_the_bound(house, ties, nudge):
    """In an agent: every pair untried (count bonus 1, each primitive's next state doubted to the bound) and every
    value the bound initial/(1 − γ) = 100, so every primitive is worth 100 and every available option about 100
    (its models solved exactly: r_oᵀ U^o 1 + (P^o)ᵀ 100 with Σ U^o = (1 − Σ P^o)/(1 − γ), up to float32 rounding).
    Then V at the options' goals is nudged: the options' values move by about P^o(goal)·nudge, the primitives'
    not. ±2e-4 leaves the best option within the tolerance of the bound (1e-5 · 100 = 1e-3), above it or below:
    exact takes the larger float, primitives a primitive, options the option. 0.5 is a clear gap: the option
    under every rule."""
    cell = house.cell(1, 2)
    agent = learned_agent(house, "count", greedy_ties=ties, model_solver="lstd")
    options = agent.available_options(cell)
    assert len(options) >= 2
    agent.values.theta.rows[:] = BOUND
    agent.values.theta.rows[[o.goal for o in options]] += nudge
    primitives = agent.q_values(torch.tensor([cell]))[0].numpy()
    values = np.array(agent.option_values_at(cell, options))
    assert np.all(primitives == BOUND)
    gap = values.max() - BOUND
    assert (gap > 0) == (nudge > 0) and (abs(gap) < 1e-3) == (nudge != 0.5)  # the case is what it says
    picks = [agent.explorer.greedy(agent, cell, options) for _ in range(40)]
    launched = {p.name for p in picks if not isinstance(p, int)}
    stepped = len(picks) - sum(not isinstance(p, int) for p in picks)
    best = {options[i].name for i in np.flatnonzero(values == values.max())}
    takes_option = {"exact": gap > 0, "primitives": gap >= 1e-3, "options": True}[ties] or nudge == 0.5
    if takes_option:
        assert stepped == 0 and launched <= best
    else:
        assert not launched


def hand_route(option, options) -> np.ndarray:
    """The primitive an execution of ``option`` deciding at each local cell takes there, by walking
    the calls one by one (-1 where it does not act)."""
    route = np.full(option.size, -1)
    for s in np.flatnonzero(option.policy >= 0):
        running, choice = option, int(option.policy[s])
        while choice >= N_ACTIONS:
            running = options[running.inner[choice - N_ACTIONS]]
            choice = int(running.policy[running.local[option.cells[s]]])
        route[s] = choice
    return route


@pytest.mark.parametrize("rule", ["mean", "policy"])
def test_an_options_value_collects_the_rewards_its_route_takes(house, rule):
    """options.route_reward: Q_int(s, o) = r_oᵀ U^o φ(s) + (P^o φ(s))ᵀ θ with r_o(s') the reward of the
    action o's route takes at s' (through the inner options it calls; policy) or r(s', ·) averaged over
    the actions (mean), by hand from U^o, P^o and a reward that differs by action; the decision and the
    plan's option map read the same; the routes survive a checkpoint."""
    agent = learned_agent(house, "surprise_hel", route_reward=rule)
    options = agent.options.options
    r = np.random.default_rng(0).uniform(0.1, 1.0, (house.n_cells, N_ACTIONS)).astype(np.float32)
    with torch.no_grad():
        agent.intrinsic.table.rows[:] = torch.from_numpy(r) - agent.intrinsic.table.linear.bias
    option = next(o for o in agent.options if (o.policy >= N_ACTIONS).any())  # a goal option calling a door option
    for o in agent.options:
        assert np.array_equal(o.route, hand_route(o, options))
    calls = np.flatnonzero(option.policy >= N_ACTIONS)
    assert (option.route[calls] >= 0).all() and (option.route[calls] < N_ACTIONS).all()
    cell = int(option.cells[calls[0]])  # it starts with a call
    assert option.available(cell)
    u_row, p_row = (row.astype(np.float64) for row in option.model_row(int(option.local[cell])))
    mean, taken = r[option.cells].mean(1), r[option.cells, option.route.clip(min=0)]
    r_o = np.where(option.route >= 0, taken, mean) if rule == "policy" else mean
    v = agent.values.all_values().double().numpy()[option.cells]
    expected, other = u_row @ r_o + p_row @ v, u_row @ (mean if rule == "policy" else taken) + p_row @ v
    assert abs(expected - other) > 1e-3  # the two readings differ here
    assert agent.option_values_at(cell, [option])[0] == pytest.approx(expected, rel=1e-5)
    rows, constant, *_ = agent.population._option_map([torch.arange(house.n_cells)])
    slot = 0
    for o in agent.options:
        at = np.flatnonzero(o.available_at(np.arange(house.n_cells)))
        if o is option:
            slot += int(np.searchsorted(at, cell))
            break
        slot += len(at)
    assert int(rows[slot]) == cell
    assert float(constant[slot]) == pytest.approx(u_row @ r_o, rel=1e-5)
    again = OptionSet.from_config(house, agent.config.options, agent.config.planning.gamma, agent.config.model.features)
    again.load_state_dict(agent.options.state_dict())
    assert all(np.array_equal(again.options[name].route, o.route) for name, o in options.items())


def test_override_takes_the_option_whose_goal_area_is_least_known(house):
    """The default area measure: the share of an area's pairs never tried. Everything tried: the
    greedy choice stands; g2's area a quarter untried: the override takes g2; g1's area more untried
    still but within the robot's own area: no candidate; the robot's own area the least known:
    the greedy choice stands."""
    agent = learned_agent(house, "surprise_hel")
    assert agent.config.options.area_measure == "untried"
    cell = house.cell(1, 2)  # room 1, next to the start; g1 at (3, 2) is within the area radius
    options = {o.name: o for o in agent.available_options(cell)}
    assert {"g1", "g2", "D1"} <= set(options)
    agent.tries[:] = 1  # everything known alike: the greedy choice stands
    explorer = agent.explorer
    assert isinstance(explorer.decide(agent, cell), int)
    radius = agent.config.options.area_radius

    def around(c):
        return np.abs(house.cell_rc - house.cell_rc[c]).sum(1) <= radius

    g1, g2 = house.subgoals["g1"], house.subgoals["g2"]
    agent.tries[around(g2), :1] = 0  # g2's area: a quarter of its pairs untried
    assert agent.area_surprise([g2])[0] == pytest.approx(0.25)
    assert explorer.decide(agent, cell) is options["g2"]
    agent.tries[around(g1) & ~around(cell)] = 0
    areas = dict(zip(options, agent.area_surprise([o.goal for o in options.values()])))
    assert max(areas, key=areas.get) == "g1"  # g1's area is now the least known, but it is where the robot is,
    far = [name for name, o in options.items() if np.abs(house.cell_rc[o.goal] - house.cell_rc[cell]).sum() > radius]
    assert "g1" not in far  # so it is no candidate: the best of the others is taken
    assert explorer.decide(agent, cell).name == max(far, key=areas.get)
    agent.tries[:] = 1
    agent.tries[around(cell)] = 0  # the robot's own area is the least known
    assert isinstance(explorer.decide(agent, cell), int)


def test_once_every_pair_is_tried_a_decision_measures_no_area(house, monkeypatch):
    """options.area_measure=untried: once every pair is tried every area reads 0, so no trip can be worth it (nor may
    the stall rule send one): a decision as Population.act makes it (the untried pairs counted for the step) is the
    greedy choice and measures no area, stuck or not. One untried pair, outside the robot's area: it measures again."""
    agent = learned_agent(house, "surprise_hel")
    assert agent.config.options.area_measure == "untried"
    cell = house.cell(1, 2)
    agent.tries[:] = 1
    agent.steps, agent.last_first_try = 5_000, 1_000  # stuck as well
    measured = []
    area_surprise = agent.area_surprise
    monkeypatch.setattr(agent, "area_surprise", lambda cells: measured.append(cells) or area_surprise(cells))
    for _ in range(3):
        agent.explorer.stack.clear()
        agent.population.act(np.array([cell]))
    assert measured == [] and agent.explorer.sent is None
    g2 = house.subgoals["g2"]
    assert g2 not in agent.population.area_set(cell)
    agent.tries[g2, 0] = 0
    agent.explorer.stack.clear()
    agent.population.act(np.array([cell]))
    assert measured and agent.explorer.sent == "g2"


def test_the_per_step_rank_sends_the_robot_to_a_near_area_before_a_far_one_a_little_richer(house):
    """options.override_rank=per_step: the candidate whose goal area holds the most surprise per step of the trip
    (share of untried pairs x its cells / the steps V_o expects from here), by hand. g2's area a quarter untried,
    9-10 steps away; nine cells of D1's area, about 5 steps away, one pair each: the paper's rank takes g2 (the
    least known area), the per-step rank the nearer one."""
    from hel_torch.skills.options import expected_steps

    agent = learned_agent(house, "surprise_hel")
    cell = house.cell(1, 2)
    own = agent.population.area_set(cell)
    options = {o.name: o for o in agent.available_options(cell)}
    agent.tries[:] = 1
    g2, d1 = agent.population.area(options["g2"].goal), agent.population.area(options["D1"].goal)
    agent.tries[g2, :1] = 0
    agent.tries[[c for c in d1.tolist() if c not in own and c not in set(g2.tolist())][:9], :1] = 0
    assert agent.config.options.override_rank == "surprise"
    assert agent.explorer.decide(agent, cell).name == "g2"
    agent.explorer.sent = None
    agent.config.options.override_rank = "per_step"
    candidates = [o for o in options.values() if o.goal not in own]
    shares = agent.area_surprise([o.goal for o in candidates])
    worth = {
        o.name: share
        * len(agent.population.area(o.goal))
        / max(1.0, expected_steps(o, cell, agent.config.planning.gamma))
        for o, share in zip(candidates, shares)
    }
    assert max(worth, key=worth.get) != "g2" and shares[[o.name for o in candidates].index("g2")] == max(shares)
    assert agent.explorer.decide(agent, cell).name == max(worth, key=worth.get)


def test_an_area_is_known_below_the_threshold(house):
    """options.known_below: an option's goal area more surprising than the robot's but known is no
    reason for a trip (the reward measure here, where leftovers of r_int stay above 0)."""
    agent = learned_agent(house, "surprise_hel")
    agent.config.options.area_measure = "reward"
    cell = house.cell(1, 2)
    g2 = house.subgoals["g2"]
    set_r_int(agent, slice(None), 0.05)
    set_r_int(agent, torch.from_numpy(np.abs(house.cell_rc - house.cell_rc[g2]).sum(1) <= 3), 0.08)
    agent.config.options.known_below = 0.0
    assert agent.explorer.decide(agent, cell).name == "g2"
    agent.config.options.known_below = 0.1
    assert isinstance(agent.explorer.decide(agent, cell), int)


@pytest.mark.parametrize("explorer", [name for name, make in EXPLORERS.items() if make().uses_options])
def test_every_explorer_that_uses_options_runs_one(house, explorer):
    """Where an option is worth it, each explorer that claims options starts one and runs it to its
    end: the greedy ones when its Q is highest (here V is made large at D1's goal only, which the
    option reaches in a few steps and no primitive does in one), Surprise-HEL's override when its
    goal area is the least known, random by its draw."""
    agent = learned_agent(house, explorer)
    cell = house.cell(2, 3)
    door = agent.options.options["D1"]
    assert door.available(cell)
    with torch.no_grad():
        agent.values.theta.rows.zero_()
        agent.values.theta.rows[door.goal] = 1e4
    if isinstance(agent.explorer, HierarchicalExplorer):  # the door's far side is the least known area
        agent.tries[:] = 1
        near_door = np.abs(house.cell_rc - house.cell_rc[door.goal]).sum(1) <= agent.config.options.area_radius
        agent.tries[near_door & (house.cell_room != house.cell_room[cell])] = 0
    rng = np.random.default_rng(0)
    for _ in range(200):  # random draws the option now and then; the others at once
        action = agent.act(cell)
        if agent.explorer.stack:
            break
        cell = house.step_cell(cell, action, rng)
    assert agent.explorer.stack, f"{explorer} never started an option"
    started = agent.explorer.stack[0].option
    while agent.explorer.stack:
        cell = house.step_cell(cell, agent.explorer.act(agent, cell), rng)
        agent.steps += 1
        agent.explorer.after_step(agent, cell)
    assert started.stats.executions == 1 and started.stats.capped_steps == 0 and agent.capped_steps == 0


# -- the oracle: the limit every figure is drawn against --------------------------------------------------
def test_the_oracle_samples_every_pair_in_turn(tmp_path):
    """Two passes on the 68-cell house: every state–action pair drawn exactly twice, each s' from
    the true dynamics; the same learner as the explorers', so its KL is the walk-free limit."""
    from hel_torch.configtools import load_config
    from hel_torch.experiments.train import Trainer

    world = World.from_map("household_2x2")
    pairs = world.n_cells * 4
    config = load_config(
        TrainConfig,
        None,
        ["agent=oracle", "env.map_file=household_2x2", f"run.total_steps={2 * pairs}", "eval.images=false",
         "run.progress=false", f"eval.every={pairs}"],
    )  # fmt: skip
    trainer = Trainer(config, tmp_path)
    metrics = trainer.train()
    agent = trainer.agent
    assert sorted(sum(seen.values()) for seen in agent.seen_next.values()) == [2] * pairs
    q = world.transition_matrix()
    assert all(q[s, a, nxt] > 0 for (s, a), seen in agent.seen_next.items() for nxt in seen)
    assert metrics["explore/untried_pairs"] == 0 and metrics["explore/visited_states"] == world.n_cells


def test_override_never_sends_the_robot_back_to_an_area_it_has_measured(house):
    """The override sent the robot to g2's area (a quarter of its pairs untried) and the trip ended:
    g2 is no longer a candidate, so the greedy plan decides; once that area is more surprising than
    when the trip ended (here by hand), it is a candidate again."""
    agent = learned_agent(house, "surprise_hel")
    cell, g2 = house.cell(1, 2), house.subgoals["g2"]
    around_g2 = np.abs(house.cell_rc - house.cell_rc[g2]).sum(1) <= agent.config.options.area_radius
    agent.tries[:] = 1
    agent.tries[around_g2, :1] = 0
    agent.steps = 1  # not a planning step
    rng = np.random.default_rng(0)
    agent.act(cell)
    assert agent.explorer.stack[0].option.name == "g2" and agent.explorer.sent == "g2"
    while agent.explorer.stack:  # the trip, in the true world
        cell = house.step_cell(cell, agent.explorer.act(agent, cell), rng)
        agent.explorer.after_step(agent, cell)
    assert agent.explorer.measured == {"g2": pytest.approx(0.25)} and agent.explorer.sent is None
    cell = house.cell(1, 2)
    assert getattr(agent.explorer.decide(agent, cell), "name", None) != "g2"
    agent.tries[around_g2, 1] = 0  # half untried now: more than when it left
    assert agent.explorer.decide(agent, cell).name == "g2"
    state = agent.explorer.state_dict()
    restored = HierarchicalExplorer()
    restored.load_state_dict(state, agent.options)
    assert restored.measured == agent.explorer.measured


# -- the exploration plan's doubt of little-tried pairs (planning.trust_visits) -------------------------
@pytest.mark.parametrize("doubt_value", ["initial", "reward"])
@pytest.mark.parametrize("kappa", [0.0, 1.0, 3.0])
def test_plan_doubts_a_pair_by_its_tries(house, kappa, doubt_value):
    """Q_int(s, a) = r + γ [n/(n+κ) E_P[V(s')] + κ/(n+κ) V_opt] by hand: a cell whose four pairs were
    tried 0, 1, 2 and 5 times, with r_int 1 (untried), 0.5, 0.5, 0.2; V is 3 everywhere, so E_P[V] = 3
    whatever the model says; V_opt = initial/(1 − γ) = 100 at the defaults, or with
    ``planning.doubt_value=reward`` the pair's own r_int/(1 − γ) (the same for the untried pair).
    κ = 0 is the model alone: r + 3γ for every pair."""
    config = TrainConfig(agent="surprise")
    config.planning.trust_visits, config.planning.doubt_value = kappa, doubt_value
    agent = ExplorationAgent(config, house)
    cell = house.cell(2, 2)
    agent.tries[cell] = [0, 1, 2, 5]
    r = np.array([1.0, 0.5, 0.5, 0.2])
    set_r_int(agent, [cell], r)
    with torch.no_grad():
        agent.values.theta.rows.fill_(3.0)
    gamma = config.planning.gamma
    v_opt = (1.0 if doubt_value == "initial" else r) / (1.0 - gamma)
    n = np.array([0.0, 1.0, 2.0, 5.0])
    trust = n / (n + kappa) if kappa else np.ones(4)
    expected = r + gamma * (trust * 3.0 + (1.0 - trust) * v_opt)
    got = agent.q_values(torch.tensor([cell]))[0].numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-5)
    if kappa:
        assert got[0] == pytest.approx(1.0 / (1.0 - gamma)) and (np.diff(got) < 0).all()  # untried first


@pytest.mark.parametrize("covered_doubt", [True, False])
def test_the_plan_stops_doubting_once_every_pair_is_tried(house, covered_doubt):
    """planning.covered_doubt=false: while a run has an untried pair its plan doubts little-tried pairs
    (Q_int = r + γ [n/(n+κ) E_P[V] + κ/(n+κ) V_opt], as above); from the moment it has tried every pair,
    Q_int = r + γ E_P[V(s')] at every pair (κ = 0), whatever their tries; with the default (true) the doubt stays."""
    config = TrainConfig(agent="surprise")
    config.planning.covered_doubt = covered_doubt
    agent = ExplorationAgent(config, house)
    cell = house.cell(2, 2)
    r = np.array([0.6, 0.5, 0.5, 0.2])
    set_r_int(agent, [cell], r)
    with torch.no_grad():
        agent.values.theta.rows.fill_(3.0)
    gamma, kappa = config.planning.gamma, config.planning.trust_visits
    n = np.array([1.0, 1.0, 2.0, 5.0])
    doubted = r + gamma * (n / (n + kappa) * 3.0 + kappa / (n + kappa) / (1.0 - gamma))
    agent.tries[:] = 0
    agent.tries[cell] = n
    np.testing.assert_allclose(agent.q_values(torch.tensor([cell]))[0].numpy(), doubted, rtol=1e-5)
    agent.tries[:] = 1  # every pair tried: the run is covered
    agent.tries[cell] = n
    assert agent.population.covered([0])[0]
    got = agent.q_values(torch.tensor([cell]))[0].numpy()
    np.testing.assert_allclose(got, doubted if covered_doubt else r + gamma * 3.0, rtol=1e-5)


@pytest.mark.parametrize("backup", [True, False])
def test_a_decision_backs_up_the_value_of_the_robots_cell(house, backup):
    """planning.decision_backup: a stale plan valued the robot's cell c above its neighbours (V(c) = 99,
    every other cell 90), so bumping c's wall (which stays at c with P 0.8 in the true model) scores
    best. With the backup each decision sets V(c) to the best Q_int(c, a) = r + γ [n/(n+κ) E_Q[V(s')]
    + κ/(n+κ) V_opt] of that moment (the first one by hand); as the bumps are tried their pull falls,
    and within 30 decisions the robot takes another move. Without it V(c) stays 99 and it bumps the
    wall every time, until the next plan."""
    config = TrainConfig(agent="surprise")
    config.planning.decision_backup = backup
    config.planning.covered_doubt = True  # every pair is tried below: the hand values keep the doubt
    config.planning.covered_plan = "values"  # and the plan of Alg. 2 (nearest would walk by Q_n, not Q_int)
    agent = ExplorationAgent(config, house)
    with torch.no_grad():
        agent.population.model.logits.rows.copy_(TransitionModel.exact(house).logits.rows)
        agent.values.theta.rows.fill_(90.0)
    cell = next(c for c in range(house.n_cells) if (house.move[c] == c).sum() == 1)
    bump = int(np.flatnonzero(house.move[cell] == cell)[0])
    agent.tries[:] = 5
    set_r_int(agent, [cell], 0.2)
    with torch.no_grad():
        agent.values.theta.rows[cell] = 99.0
    gamma, kappa, v_opt = config.planning.gamma, config.planning.trust_visits, 1.0 / (1.0 - config.planning.gamma)
    v = np.full(house.n_cells, 90.0)
    v[cell] = 99.0
    trust = 5 / (5 + kappa)
    by_hand = 0.2 + gamma * (trust * house.transition_matrix()[cell] @ v + (1 - trust) * v_opt)  # [4]
    assert int(np.argmax(by_hand)) == bump
    choices = []
    for _ in range(30):
        action = int(agent.population.act(np.array([cell]))[0])
        if not choices:
            first = float(agent.values(torch.tensor([cell]))[0])
            assert first == pytest.approx(by_hand.max() if backup else 99.0, rel=1e-5)
        choices.append(action)
        agent.tries[cell, action] += 1
    if backup:
        assert choices[0] == bump and set(choices) != {bump}
        assert float(agent.values(torch.tensor([cell]))[0]) < first
    else:
        assert choices == [bump] * 30


def walking_distance(world: World, target: int, move: np.ndarray | None = None) -> np.ndarray:
    """Fewest moves from every cell to ``target`` in a world without slip (breadth first), or by the moves
    ``move`` (``[n_cells, 4]`` next cells; those of the world if None)."""
    move = world.move if move is None else move
    distance = np.full(world.n_cells, -1)
    distance[target], d = 0, 0
    while (distance < 0).any():
        ring = [c for c in np.flatnonzero(distance < 0) if (distance[move[c]] == d).any()]
        if not ring:
            break  # the rest cannot reach it
        d += 1
        distance[ring] = d
    return distance


def walk_while_stuck(agent: ExplorationAgent, world: World, start: int, moves: int) -> int:
    """Where the robot is after ``moves`` decisions from ``start`` in a world without slip, stuck at each one
    (``options.stall_steps`` steps since a pair was last tried for the first time)."""
    agent.last_first_try, agent.steps = 0, agent.config.options.stall_steps
    cell = start
    for _ in range(moves):
        assert agent.stalled and not agent.explorer.stack
        cell = int(world.move[cell, agent.act(cell)])
        agent.steps += 1
    return cell


@pytest.mark.parametrize("every_cell_visited", [False, True])
@pytest.mark.parametrize("rule", ["stall_fewest", "stall_border"])
def test_a_stalled_explorer_with_a_cell_never_visited_walks_to_the_least_tried_pair(rule, every_cell_visited):
    """``planning.stall_fewest``: in a slip-free 2x2 house a corner cell was never visited (every move into it
    slipped: recorded as staying put) and every other pair was tried three times but one, tried twice; the
    frontier plan's V_f is γ^d to that pair's cell (d by hand over the recorded moves) and the stuck robot walks
    there from the farthest cell. ``planning.stall_border`` looks only at the two cells next to the corner
    (the pair tried twice is not there): V_f is 1 at both (their pairs, tried three times, are the least tried
    there) and γ^d to the nearer elsewhere. Once every cell is visited (its pairs tried three times too)
    ``stall_below`` (0: untried pairs only) decides: there is nowhere to walk, V_f stays 0."""
    world = World.from_map("household_2x2", slip=0.0)
    config = TrainConfig(agent="surprise_hel")
    config.planning.stall_fewest, config.planning.stall_border = rule == "stall_fewest", rule == "stall_border"
    agent = ExplorationAgent(config, world)
    least, population, gamma = world.cell(1, 1), agent.population, config.planning.gamma
    hidden = next(c for c in range(world.n_cells) if c != least and (world.move[c] != c).sum() == 2)  # a corner
    recorded = np.where(world.move == hidden, np.arange(world.n_cells)[:, None], world.move)
    cells, actions = (grid.flatten() for grid in np.meshgrid(np.arange(world.n_cells), np.arange(4), indexing="ij"))
    for times in range(3):
        some = ((cells != least) | (actions != 0) | (times < 2)) & ((cells != hidden) | every_cell_visited)
        population.count_seen(0, cells[some], actions[some], recorded[cells[some], actions[some]])
        agent.tries[cells[some], actions[some]] += 1
    agent.visits[:] = 3
    agent.visits[hidden] = 3 if every_cell_visited else 0
    into = (world.move == hidden) & (np.arange(world.n_cells)[:, None] != hidden)  # the moves that slipped
    border = np.flatnonzero(into.any(1))  # the corner's two neighbours
    assert agent.tries[least, 0] == 2 and len(border) == 2 and least not in border and agent.tries[into].min() == 3
    population.plan_frontier([0], [torch.arange(world.n_cells)], np.array([least]))
    values = population.frontier.all_values().numpy()
    if every_cell_visited:
        np.testing.assert_array_equal(values, np.zeros(world.n_cells))
        return
    targets = [least] if rule == "stall_fewest" else border
    distance = np.min([walking_distance(world, target, recorded) for target in targets], axis=0)
    seen = np.arange(world.n_cells) != hidden  # (where the robot never was, every pair reads as one to walk to)
    assert (distance[seen] >= 0).all()
    np.testing.assert_allclose(values[seen], gamma ** distance[seen], rtol=1e-4)
    start = int(np.argmax(distance))
    assert walk_while_stuck(agent, world, start, distance[start]) in targets


@pytest.mark.parametrize("unreachable", [False, True])
def test_a_stalled_explorer_cut_off_from_its_targets_walks_to_the_least_tried_pairs_where_it_is(unreachable):
    """``planning.stall_unreachable``: in a slip-free 2x2 house one pair of the top-left room is untried, and
    both moves into that room from its doorways were tried once and recorded as staying put (slipped); every
    other pair was tried three times. From the other rooms no recorded move leads to the untried pair: there
    V_f stays 0 without the setting (the greedy plan decides). With it, the robot there walks to the least-tried
    pairs of the cells that reach nothing, the two doorway moves: V_f is γ^d to the nearer doorway (by hand),
    and the stuck robot walks there from the farthest cell."""
    world = World.from_map("household_2x2", slip=0.0)
    config = TrainConfig(agent="surprise_hel")
    config.planning.stall_unreachable = unreachable
    agent = ExplorationAgent(config, world)
    population, gamma = agent.population, config.planning.gamma
    room = world.cell_room[world.cell(1, 1)]
    untried = world.cell(1, 1)
    cut = [(c, a) for c in range(world.n_cells) for a in range(4)
           if world.cell_room[c] != room and world.cell_room[world.move[c, a]] == room]  # fmt: skip
    assert len(cut) == 2  # the moves in from its two doorways
    recorded = world.move.copy()
    for c, a in cut:
        recorded[c, a] = c
    cells, actions = (grid.flatten() for grid in np.meshgrid(np.arange(world.n_cells), np.arange(4), indexing="ij"))
    once = np.zeros_like(cells, dtype=bool)
    for c, a in cut:
        once |= (cells == c) & (actions == a)
    for times in range(3):
        some = ((cells != untried) | (actions != 0)) & (~once | (times == 0))
        population.count_seen(0, cells[some], actions[some], recorded[cells[some], actions[some]])
        agent.tries[cells[some], actions[some]] += 1
    agent.visits[:] = 3
    outside = world.cell_room != room
    outside[[c for c, _ in cut]] = True  # the doorways reach nothing either
    start_from = np.flatnonzero(outside)
    population.plan_frontier([0], [torch.arange(world.n_cells)], np.array([start_from[-1]]))
    values = population.frontier.all_values().numpy()
    if not unreachable:
        np.testing.assert_array_equal(values[outside], 0.0)
        assert not population.frontier_fallback.any()
        return
    doors = sorted({c for c, _ in cut})
    assert population.frontier_fallback[0].sum() == 2 and all(population.frontier_fallback[0][c, a] for c, a in cut)
    resumed = ExplorationAgent(config, world)  # the pairs chosen go into checkpoints: decisions between plans read them
    resumed.load_state_dict(agent.state_dict())
    np.testing.assert_array_equal(resumed.frontier_fallback, agent.frontier_fallback)
    np.testing.assert_array_equal(resumed.frontier_q(start_from[0]).numpy(), agent.frontier_q(start_from[0]).numpy())
    distance = np.min([walking_distance(world, door, recorded) for door in doors], axis=0)
    np.testing.assert_allclose(values[outside], gamma ** distance[outside], rtol=1e-4)
    start = start_from[int(np.argmax(distance[outside]))]
    assert walk_while_stuck(agent, world, start, distance[start]) in doors


@pytest.mark.parametrize("border", [True, False])
def test_a_cut_off_explorer_walks_to_the_least_tried_move_out_of_where_it_is(border):
    """``planning.stall_unreachable`` with ``stall_border``: as above, but both moves in from the top-left room's
    doorways were tried twice (recorded as staying put: slipped), and a bump into a wall in the bottom-right room
    once; every other pair three times. The least-tried pair of the cells that reach nothing is the bump, which
    cannot lead anywhere; with the floor plan the fallback takes only the pairs aimed at a cell outside those cells,
    the two doorway moves (V_f γ^d to the nearer doorway, by hand, and the stuck robot walks there). Without
    ``stall_border`` it walks to the bump (DeadEnds seed 27's trap: from step 5,524 to 12k-14k it evened out the
    tries of 339 cells)."""
    world = World.from_map("household_2x2", slip=0.0)
    config = TrainConfig(agent="surprise_hel")
    config.planning.stall_border = border
    agent = ExplorationAgent(config, world)
    population, gamma = agent.population, config.planning.gamma
    untried, room = world.cell(1, 1), world.cell_room[world.cell(1, 1)]
    cut = [(c, a) for c in range(world.n_cells) for a in range(4)
           if world.cell_room[c] != room and world.cell_room[world.move[c, a]] == room]  # fmt: skip
    bump_cell = world.cell(9, 9)
    bump = (bump_cell, int(np.flatnonzero(world.neighbours[bump_cell] < 0)[0]))
    recorded = world.move.copy()
    for c, a in cut:
        recorded[c, a] = c
    tries = np.full((world.n_cells, 4), 3)
    tries[untried, 0] = 0
    for c, a in cut:
        tries[c, a] = 2
    tries[bump] = 1
    for c in range(world.n_cells):
        for a in range(4):
            for _ in range(tries[c, a]):
                population.count_seen(0, np.array([c]), np.array([a]), np.array([recorded[c, a]]))
    agent.tries[:] = tries
    agent.visits[:] = 3
    outside = world.cell_room != room
    outside[[c for c, _ in cut]] = True  # the doorways reach nothing either
    population.plan_frontier([0], [torch.arange(world.n_cells)], np.array([bump_cell]))
    assert agent.cut_off_plans == 1  # explore/cut_off_plans: this plan found the robot shut in
    values = population.frontier.all_values().numpy()
    chosen = [tuple(pair) for pair in np.argwhere(population.frontier_fallback[0]).tolist()]
    targets = sorted({c for c, _ in cut}) if border else [bump_cell]
    assert sorted(chosen) == (sorted(cut) if border else [bump])
    distance = np.min([walking_distance(world, target, recorded) for target in targets], axis=0)
    np.testing.assert_allclose(values[outside], gamma ** distance[outside], rtol=1e-4)
    start = np.flatnonzero(outside)[int(np.argmax(distance[outside]))]
    assert walk_while_stuck(agent, world, start, distance[start]) in targets


@pytest.mark.parametrize("explorer", ["surprise_hel", "count"])
def test_a_stalled_explorer_walks_to_the_nearest_untried_pair(explorer):
    """``planning.stall_frontier``: every pair of a slip-free 2x2 house tried once but one; the frontier
    plan's V_f is γ^d, d the fewest moves to that pair's cell, at every cell (its fixed point, by
    hand); once stuck, the robot walks the shortest way there from the farthest cell, d decisions.
    Without the setting it does not (checked: the test fails)."""
    world = World.from_map("household_2x2", slip=0.0)
    agent = make_agent(world, explorer)
    target, population, gamma = world.cell(1, 1), agent.population, agent.config.planning.gamma
    cells, actions = (grid.flatten() for grid in np.meshgrid(np.arange(world.n_cells), np.arange(4), indexing="ij"))
    tried = (cells != target) | (actions != 0)
    cells, actions = cells[tried], actions[tried]
    population.count_seen(0, cells, actions, world.move[cells, actions])
    agent.tries[cells, actions] = 1
    agent.visits[:] = 1
    population.plan_frontier([0], [torch.arange(world.n_cells)], np.array([target]))
    assert agent.cut_off_plans == 0  # the robot's cell reaches the target: no fallback
    distance = walking_distance(world, target)
    np.testing.assert_allclose(population.frontier.all_values().numpy(), gamma**distance, rtol=1e-4)
    start = int(np.argmax(distance))
    assert walk_while_stuck(agent, world, start, distance[start]) == target


@pytest.mark.parametrize("stall_below", [0, 2])
def test_a_stalled_explorer_walks_to_the_nearest_little_tried_pair(stall_below):
    """``planning.stall_below`` = 2: every pair of a slip-free 2x2 house tried three times but one,
    tried twice; the frontier plan's V_f is γ^d to that pair's cell (by hand) and the stuck robot
    walks there from the farthest cell. With 0 (untried pairs only) there is nowhere to walk: V_f
    stays 0 and the greedy plan decides. An untried pair comes first: with one left elsewhere, V_f is
    γ^d to that one's cell instead."""
    world = World.from_map("household_2x2", slip=0.0)
    config = TrainConfig(agent="surprise_hel")
    config.planning.stall_below = stall_below
    config.planning.covered_plan = "values"  # every pair tried: the late walk would decide instead
    agent = ExplorationAgent(config, world)
    target, population, gamma = world.cell(1, 1), agent.population, config.planning.gamma
    cells, actions = (grid.flatten() for grid in np.meshgrid(np.arange(world.n_cells), np.arange(4), indexing="ij"))
    for times in range(3):
        some = (cells != target) | (actions != 0) | (times < 2)
        population.count_seen(0, cells[some], actions[some], world.move[cells[some], actions[some]])
        agent.tries[cells[some], actions[some]] += 1
    assert agent.tries[target, 0] == 2 and agent.tries.sum() == 3 * agent.tries.size - 1
    agent.visits[:] = 3
    population.plan_frontier([0], [torch.arange(world.n_cells)], np.array([target]))
    distance = walking_distance(world, target)
    expected = gamma**distance if stall_below else np.zeros(world.n_cells)
    np.testing.assert_allclose(population.frontier.all_values().numpy(), expected, rtol=1e-4)
    if not stall_below:
        return
    start = int(np.argmax(distance))
    assert walk_while_stuck(agent, world, start, distance[start]) == target
    untried = world.cell(3, 3)
    assert walking_distance(world, untried).max() > 0 and untried != target
    agent.tries[untried, 1] = 0
    pair = untried * N_ACTIONS + 1
    population.seen_cells[pair], population.seen_counts[pair] = -1, 0
    population.plan_frontier([0], [torch.arange(world.n_cells)], np.array([target]))
    np.testing.assert_allclose(
        population.frontier.all_values().numpy(), gamma ** walking_distance(world, untried), rtol=1e-4
    )


# -- options that finish: an execution hands back after a few times its expected length ---------------
@pytest.mark.parametrize("overrun", [3.0, 0.0])
def test_an_execution_that_loops_hands_back_after_its_overrun(overrun):
    """A policy that walks into a wall (no slip) never reaches its goal nor leaves I^o. With
    ``options.overrun`` = 3 its execution ends after max(10, ⌈3 log V_o(s0) / log γ⌉) steps, the
    value's expected steps three times over, computed here by hand; with 0 only the safety cap
    (``options.max_steps``) ends it. Either way the steps count as capped."""
    world = World.from_map("household_2x2", slip=0.0)
    agent = learned_agent(world, "random")
    agent.config.options.overrun, agent.config.options.max_steps = overrun, 120
    agent.config.options.replan_overrun = 0.0  # no re-plan: the hand-set policy stays what it is
    door = agent.options.options["D1"]
    cell = next(int(c) for c in np.flatnonzero(door.initiation) if door.available(c) and (world.move[c] == c).any())
    value = float(door.values.rows[door.local[cell], 0])
    own = max(10, math.ceil(3.0 * math.log(value) / math.log(agent.config.planning.gamma)))
    assert own < 120
    limit = own if overrun else 120
    door.policy[door.local[cell]] = int(np.flatnonzero(world.move[cell] == cell)[0])  # into the wall
    agent.explorer.decide = lambda agent, cell: door
    steps = 0
    while steps == 0 or agent.explorer.stack:
        next_cell = world.step_cell(cell, agent.act(cell), np.random.default_rng(steps))
        assert next_cell == cell
        steps += 1
        agent.steps += 1
        agent.explorer.after_step(agent, next_cell)
    assert steps == limit
    assert door.stats.executions == 1 and door.stats.successes == 0
    assert door.stats.capped_steps == limit and agent.capped_steps == limit


@pytest.mark.parametrize("replan_overrun", [3.0, 0.0])
def test_an_execution_that_overruns_replans_its_option_and_goes_on(replan_overrun):
    """A policy that cycles between two neighbouring cells (what one sampled slip of a pair can plan:
    each cell's choice is believed to lead on) never reaches its goal nor leaves I^o. With
    ``options.replan_overrun`` = 3 the execution re-plans its option once it has taken three times the
    steps its value expects from where it started (at least 10, computed here by hand) on what the
    agent knows (here the true model), goes on and ends at the goal; with 0 the safety cap ends it and
    every step counts as capped."""
    world = World.from_map("household_2x2", slip=0.0)
    agent = learned_agent(world, "random")
    agent.config.options.max_steps, agent.config.options.replan_overrun = 120, replan_overrun
    door = agent.options.options["D1"]
    x, action, y = next(
        (int(c), a, int(world.move[c, a]))
        for c in np.flatnonzero(door.initiation)
        for a in range(4)
        if door.available(c) and world.move[c, a] != c and door.available(int(world.move[c, a]))
    )
    door.policy[door.local[x]], door.policy[door.local[y]] = action, int(np.flatnonzero(world.move[y] == x)[0])
    replan_at = max(10, math.ceil(3.0 * math.log(door.values.rows[door.local[x], 0]) / math.log(0.99)))
    agent.explorer.decide = lambda agent, cell: door
    cell, steps = x, 0
    while steps == 0 or agent.explorer.stack:
        cell = world.step_cell(cell, agent.act(cell), np.random.default_rng(steps))
        steps += 1
        agent.steps += 1
        agent.explorer.after_step(agent, cell)
    assert door.stats.executions == 1
    if replan_overrun:
        assert agent.replans == 1 and replan_at < steps < 120
        assert cell == door.goal and door.stats.successes == 1 and agent.capped_steps == 0
    else:
        assert agent.replans == 0 and steps == 120 and agent.capped_steps == 120 and door.stats.successes == 0


@pytest.mark.parametrize("replan_again", [1.0, 0.0])
def test_an_execution_that_still_overruns_replans_again(replan_again):
    """A re-plan that leaves the cycle as it was (here one that changes nothing) comes again: with
    replan_overrun = 3 the first at R = max(10, ⌈3 log V_o / log γ⌉) by hand, then with
    ``options.replan_again`` = 1 after every E = max(10, ⌈log V_o / log γ⌉) more steps (R, R + E,
    R + 2E, ...), with 0 each time the execution has run twice as long (R, 2R, 4R, ...), below the cap of 400.
    Halfway the explorer is restored from its state_dict (a checkpoint): the schedule goes on unchanged."""
    world = World.from_map("household_2x2", slip=0.0)
    agent = learned_agent(world, "random")
    agent.config.options.max_steps, agent.config.options.replan_again = 400, replan_again
    door = agent.options.options["D1"]
    cell = next(int(c) for c in np.flatnonzero(door.initiation) if door.available(c) and (world.move[c] == c).any())
    door.policy[door.local[cell]] = int(np.flatnonzero(world.move[cell] == cell)[0])  # into the wall
    log_steps = math.log(door.values.rows[door.local[cell], 0]) / math.log(0.99)
    first, every = max(10, math.ceil(3.0 * log_steps)), max(10, math.ceil(log_steps))
    at_steps = []
    agent.replan = lambda options: at_steps.append(agent.explorer.stack[0].steps)
    agent.explorer.decide = lambda agent, cell: door
    for step in range(400):
        if step == 200:
            restored = EXPLORERS["random"]()
            restored.load_state_dict(agent.explorer.state_dict(), agent.options)
            agent.explorer = restored
        agent.act(cell)
        agent.steps += 1
        agent.explorer.after_step(agent, cell)
    if replan_again:
        expected = list(range(first, 400, every))
    else:
        expected = [first * 2**k for k in range(10) if first * 2**k < 400]
    assert at_steps == expected and len(expected) >= 3 and not agent.explorer.stack


@pytest.mark.parametrize("replan_inner", [True, False])
def test_an_inner_option_that_overruns_its_own_length_replans(replan_inner):
    """g2 calls D1 at x, and D1's policy cycles between x and a neighbour y. With
    ``options.replan_inner`` the inner frame counts its own steps: re-plans come at D1's schedule
    R_i, R_i + E_i, ... (R = ⌈3 log V_o(x) / log γ⌉, E = ⌈log V_o(x) / log γ⌉, by hand, with
    options.overrun_min = 1) as well as at g2's; without, at g2's alone. The re-plan here changes
    nothing, so the cycle runs to the cap of 400 either way."""
    world = World.from_map("household_2x2", slip=0.0)
    agent = learned_agent(world, "random")
    oc = agent.config.options
    oc.max_steps, oc.overrun_min, oc.replan_inner = 400, 1, replan_inner
    outer, door = agent.options.options["g2"], agent.options.options["D1"]
    x, action, y = next(
        (int(c), a, int(world.move[c, a]))
        for c in np.flatnonzero(door.initiation)
        for a in range(4)
        if outer.available(int(c))
        and outer.choice(int(c)) == N_ACTIONS + outer.inner.index("D1")
        and door.available(int(c))
        and world.move[c, a] != c
        and door.available(int(world.move[c, a]))
        and not door.terminates(int(world.move[c, a]))
    )
    door.policy[door.local[x]], door.policy[door.local[y]] = action, int(np.flatnonzero(world.move[y] == x)[0])

    def schedule(option):
        steps = math.log(float(option.values.rows[option.local[x], 0])) / math.log(0.99)
        first, every = math.ceil(3.0 * steps), math.ceil(steps)
        return set(range(first, 400, every))

    assert min(schedule(door)) < min(schedule(outer))  # the inner option overruns its own length first
    at_steps = []
    agent.replan = lambda options: at_steps.append(agent.explorer.stack[0].steps)
    agent.explorer.decide = lambda agent, cell: outer
    cell = x
    for _ in range(400):
        cell = world.step_cell(cell, agent.act(cell), np.random.default_rng(0))
        agent.steps += 1
        agent.explorer.after_step(agent, cell)
    expected = schedule(outer) | (schedule(door) if replan_inner else set())
    assert at_steps == sorted(expected) and not agent.explorer.stack and agent.capped_steps == 400


def test_a_stuck_greedy_plan_lets_the_override_measure_an_area_again(house):
    """g2's area was measured by a trip and still has untried pairs. While pairs are being tried
    for the first time the override leaves it to the greedy plan; after ``options.stall_steps``
    steps without a first try it may send the robot there again, once in each further stall_steps
    steps (never, with 0). A first try moves the clock; a repeated try does not."""
    agent = learned_agent(house, "surprise_hel")
    cell, g2 = house.cell(1, 2), house.subgoals["g2"]
    around_g2 = np.abs(house.cell_rc - house.cell_rc[g2]).sum(1) <= agent.config.options.area_radius
    agent.tries[:] = 1
    agent.tries[around_g2, :1] = 0
    agent.explorer.measured = {"g2": float(agent.area_surprise([g2])[0])}  # a trip ended there, nothing tried since
    stall = agent.config.options.stall_steps
    assert stall == 200
    agent.steps, agent.last_first_try = 1_000 + stall - 1, 1_000
    assert getattr(agent.explorer.decide(agent, cell), "name", None) != "g2"
    agent.steps += 1  # stall_steps without a first try: the plan is stuck
    assert agent.explorer.decide(agent, cell).name == "g2"
    agent.explorer.sent = None  # (the trip, not run here)
    # Once per stall period: not again before another stall_steps steps without a first try, then again.
    agent.steps += stall - 1
    assert getattr(agent.explorer.decide(agent, cell), "name", None) != "g2"
    agent.steps += 1
    assert agent.explorer.decide(agent, cell).name == "g2"
    agent.explorer.sent = None
    restored = HierarchicalExplorer()
    restored.load_state_dict(agent.explorer.state_dict(), agent.options)
    assert (restored.stall_period, restored.stall_sent) == (agent.explorer.stall_period, agent.explorer.stall_sent)
    agent.steps += stall
    agent.config.options.stall_steps = 0
    assert getattr(agent.explorer.decide(agent, cell), "name", None) != "g2"
    agent.config.options.stall_steps = stall
    # observe(): a pair tried for the first time moves the clock, a pair tried before does not
    untried_cell = int(np.flatnonzero(around_g2)[0])
    agent.observe(cell, 1, house.move[cell, 1])  # tried before (tries = 1)
    assert agent.last_first_try == 1_000
    agent.observe(untried_cell, 0, house.move[untried_cell, 0])
    assert agent.last_first_try == agent.steps
    assert agent.state_dict()["last_first_try"] == agent.steps
