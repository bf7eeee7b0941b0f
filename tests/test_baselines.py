"""The baselines' exploration rewards and choices: count by hand, EX2's discriminator, random's draw."""

import math
from collections import Counter

import numpy as np
import pytest
import scipy.stats
import torch

from hel_torch.config import TrainConfig
from hel_torch.configtools import load_config
from hel_torch.envs.world import World
from hel_torch.experiments.train import Trainer
from hel_torch.explorers.bonuses import CountBonus, Ex2Bonus
from hel_torch.explorers.explorer import EXPLORERS, GreedyExplorer, HierarchicalExplorer, RandomExplorer
from hel_torch.learning.features import CompactFeatures, OneHotFeatures
from hel_torch.learning.replay import ReplayBuffer


def test_count_bonus_is_beta_over_root_n_by_hand():
    bonus = CountBonus(n_cells=5, n_actions=4, beta=0.5)
    visits = [(2, 1)] * 9 + [(2, 3)] * 4 + [(0, 0)]
    for cell, action in visits:
        bonus.observe(cell, action, cell)
    table = bonus(torch.arange(5))
    expected = np.full((5, 4), 0.5)  # untried pairs read as one visit: β
    expected[2, 1], expected[2, 3], expected[0, 0] = 0.5 / 3, 0.5 / 2, 0.5 / 1
    np.testing.assert_allclose(table.numpy(), expected, rtol=1e-6)


@pytest.mark.parametrize("make_features", [lambda w: OneHotFeatures(w.n_cells), CompactFeatures])
def test_ex2_bonus_is_higher_for_the_rarer_state(make_features):
    """A replay where one state fills half the buffer, 9 share the rest and one was seen once:
    the discriminator's −log((1 − D)/D) ranks them as −log p does, and a state the replay never
    mentions reads the full bonus."""
    torch.manual_seed(0)
    world = World.from_map("fourrooms")
    frequent, common, rare, unseen = 0, list(range(10, 19)), 30, 60
    rng = np.random.default_rng(0)
    stream = [frequent] * 500 + list(rng.choice(common, size=499)) + [rare]
    rng.shuffle(stream)
    replay = ReplayBuffer(10_000, seed=0)
    bonus = Ex2Bonus(make_features(world), world.n_cells, 4, replay, seed=0, every=100)
    for cell in stream:
        replay.add(cell, 0, cell)
        bonus.observe(cell, 0, cell)
    for _ in range(10):
        bonus.fit()
    bonus.refresh()
    novelty = bonus.novelty(torch.tensor([frequent, common[0], rare])).numpy()
    assert novelty[0] < novelty[1] < novelty[2]
    assert novelty[0] == pytest.approx(-math.log(0.5), abs=0.5)  # optimal D(x*, x*) = 1 / (1 + p(x*))
    reward = bonus(torch.tensor([frequent, common[0], rare, unseen]))
    assert reward.shape == (4, 4) and (reward[:, 0:1] == reward).all()  # a state bonus, the same for each action
    r = reward[:, 0].numpy()
    assert r[0] < r[1] <= r[2] <= r[3] == 1.0 and r.min() > 0


def test_each_explorer_says_what_drives_it():
    made = {name: make() for name, make in EXPLORERS.items()}
    assert isinstance(made["surprise_hel"], HierarchicalExplorer)
    assert isinstance(made["random"], RandomExplorer) and not isinstance(made["random"], GreedyExplorer)
    assert isinstance(made["count_hel"], HierarchicalExplorer)
    drives = {name: (e.reward, e.uses_options, e.plans, e.generative) for name, e in made.items()}
    assert drives == {
        "surprise_hel": ("surprise", True, True, False),
        "surprise_options": ("surprise", True, True, False),
        "surprise": ("surprise", False, True, False),
        "count_hel": ("count", True, True, False),
        "ex2": ("ex2", True, True, False),
        "count": ("count", True, True, False),
        "random": (None, True, False, False),
        "oracle": (None, False, False, True),
    }


def trained(agent_name: str, steps: int, *overrides: str) -> Trainer:
    config = load_config(
        TrainConfig,
        "configs/smoke.yaml",
        [
            f"agent={agent_name}",
            f"run.total_steps={steps}",
            "options.every=300",
            "eval.images=false",
            "run.progress=false",
            *overrides,
        ],
    )
    trainer = Trainer(config)
    trainer.take_steps(steps)
    return trainer


def test_random_draws_uniformly_over_primitives_and_available_options():
    trainer = trained("random", 3000)
    agent = trainer.agent
    cell, options = next(
        (c, agent.available_options(c)) for c in range(agent.world.n_cells) if len(agent.available_options(c)) >= 2
    )
    draws = Counter(
        c if isinstance(c, int) else c.name for c in (agent.explorer.decide(agent, cell) for _ in range(6000))
    )
    choices = 4 + len(options)
    assert set(draws) == set(range(4)) | {o.name for o in options}
    expected = 6000 / choices
    assert all(abs(n - expected) < 5 * math.sqrt(expected) for n in draws.values()), draws  # 5 sd


@pytest.mark.parametrize("agent_name", ["count", "ex2"])
def test_greedy_baselines_plan_with_their_bonus_and_run_options(agent_name):
    """count and ex2 learn options like every explorer but the flat one and plan over them; at a
    decision an option competes under Q with the primitives (in a consistent model it can at best
    tie with them, so greedy explorers rarely start one: only Surprise-HEL's override does)."""
    trainer = trained(agent_name, 3000, "planning.covered_plan=values")  # planned to the end (every pair is tried)
    agent = trainer.agent
    assert len(agent.options) == 4 and any(o.learned for o in agent.options)
    r = agent.intrinsic_table()
    assert r.shape == (agent.world.n_cells, 4) and 0 < r.min() and r.max() <= 1
    if agent_name == "count":
        n = agent.intrinsic.counts.numpy()
        np.testing.assert_allclose(r, 1.0 / np.sqrt(np.maximum(n, 1)), rtol=1e-6)
        assert n.sum() == 3000
    cell = next(c for c in range(agent.world.n_cells) if agent.available_options(c))
    option = agent.available_options(cell)[0]
    q_option = agent.option_values_at(cell, [option])[0]
    # V(s) = max over choices, up to what the last value-iteration sweep still moved
    assert math.isfinite(q_option) and q_option <= agent.values.all_values()[cell] + agent.planning_residual + 1e-6


def test_ex2_bonus_follows_replay_frequencies_on_a_real_run():
    """After 3,000 steps the bonus table ranks the replayed states roughly as −log of their replay
    counts do. With the plan trusting the model fully (``planning.trust_visits=0``: the replay's
    frequencies vary most, which is what the ranking is measured on) the rank correlation was
    0.34–0.64 over seeds 0–4 (0.23–0.39 with κ = 1, −0.01–0.45 with the default κ = 3, whose
    visits are nearly even); with ``ex2.exemplars=recent`` it was −0.36–0.09 (a state not
    visited lately keeps a stale bonus)."""
    agent = trained("ex2", 3000, "planning.trust_visits=0").agent
    r = agent.intrinsic_table()
    replayed = np.bincount(agent.replay.next_cells[: len(agent.replay)], minlength=agent.world.n_cells)
    seen = np.flatnonzero(replayed)
    rare = seen[replayed[seen] <= np.quantile(replayed[seen], 0.1)]  # the least replayed tenth
    assert r[int(replayed.argmax()), 0] < np.median(r[rare, 0])
    assert scipy.stats.spearmanr(r[seen, 0], -np.log(replayed[seen])).statistic > 0.25
