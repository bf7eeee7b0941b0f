"""The exploring agent: model learning, surprise, intrinsic reward and exploration values.

One :class:`ExplorationAgent` per run. What it learns from a step is the same for every
explorer (Alg. 1 line 4: the transition model and the intrinsic reward learn every step); the
explorer only decides what to do next (``EXPLORERS``):

* ``surprise``: greedy over primitives under Q_int (Alg. 2 line 2), re-planned every K steps;
* ``random``: uniform over primitives.
"""

from __future__ import annotations

import numpy as np
import torch

from hel_torch.config import TrainConfig
from hel_torch.envs.world import N_ACTIONS, World
from hel_torch.features import make_features
from hel_torch.intrinsic_reward import IntrinsicReward, log_mass_of_seen
from hel_torch.replay import ReplayBuffer
from hel_torch.transition_model import TransitionModel
from hel_torch.value_iteration import LinearValues

# Ties in Q (common early, when many pairs are unvisited) are broken by noise this small.
TIE_BREAK_NOISE = 1e-9


class RandomExplorer:
    """Uniform over primitives; never plans."""

    def act(self, agent: ExplorationAgent, cell: int) -> int:
        return int(agent.rng.integers(N_ACTIONS))

    def after_step(self, agent: ExplorationAgent) -> None:
        pass


class SurpriseExplorer:
    """Greedy under Q_int (Alg. 2 line 2); the policy is re-planned every K steps (Alg. 1 l. 12)."""

    def act(self, agent: ExplorationAgent, cell: int) -> int:
        q = agent.q_values(torch.tensor([cell]))[0].numpy()
        return int(np.argmax(q + TIE_BREAK_NOISE * agent.rng.random(N_ACTIONS)))

    def after_step(self, agent: ExplorationAgent) -> None:
        if agent.steps % agent.config.planning.every == 0:
            agent.plan()


EXPLORERS = {"surprise": SurpriseExplorer, "random": RandomExplorer}


class ExplorationAgent:
    def __init__(self, config: TrainConfig, world: World):
        self.config = config
        self.world = world
        n = world.n_cells
        self.features = make_features(config.model.features, world)
        self.model = TransitionModel(self.features, n, N_ACTIONS, config.model.lr, config.model.prob_floor)
        ic = config.intrinsic
        self.intrinsic = IntrinsicReward(
            self.features, N_ACTIONS, ic.initial, ic.alpha, ic.threshold, ic.shrink, ic.floor
        )
        p = config.planning
        optimistic = ic.initial / (1.0 - p.gamma) if p.optimistic else 0.0
        self.values = LinearValues(self.features, initial_value=optimistic)
        self.replay = ReplayBuffer(config.replay.capacity, seed=config.seed + 1)
        self.rng = np.random.default_rng(config.seed + 2)
        self.seen_next: dict[tuple[int, int], list[int]] = {}
        self.visits = np.zeros(n, dtype=np.int64)
        self.surprise_sum = np.zeros(n)
        self.surprise_count = np.zeros(n, dtype=np.int64)
        self.steps = 0
        self.planning_residual = float("nan")  # largest |TD error| of the last value-iteration sweep
        self.explorer = EXPLORERS[config.agent]()

    # -- acting --------------------------------------------------------------------------------
    @torch.no_grad()
    def q_values(self, cells: torch.Tensor) -> torch.Tensor:
        """Q_int(s, a) = r_int(s, a) + γ E_P[V(s')|s, a] over primitives: ``[B, 4]``."""
        return self._primitive_q(self.intrinsic(cells), self.model.probs_all_actions(cells))(self.values.all_values())

    def _primitive_q(self, rewards: torch.Tensor, probs: torch.Tensor):
        gamma = self.config.planning.gamma
        return lambda v_all: rewards + gamma * probs @ v_all

    def act(self, cell: int) -> int:
        return self.explorer.act(self, cell)

    # -- learning ------------------------------------------------------------------------------
    @torch.no_grad()
    def observe(self, cell: int, action: int, next_cell: int) -> float:
        """Learn from one real transition; returns its surprise −log P(s'|s, a) under the model
        before it learned from it (SPEC item 2)."""
        s, a, s2 = torch.tensor([cell]), torch.tensor([action]), torch.tensor([next_cell])
        surprise = -float(self.model.log_prob(s, a, s2)[0])
        self.replay.add(cell, action, next_cell)
        # Alg. 1 line 4 learns "with current experience": the new transition plus replayed ones.
        cells, actions, next_cells = self.replay.sample(self.config.model.batch_size - 1)
        self.model.learn(torch.cat([s, cells]), torch.cat([a, actions]), torch.cat([s2, next_cells]))
        seen = self.seen_next.setdefault((cell, action), [])
        if next_cell not in seen:
            seen.append(next_cell)
        log_m = log_mass_of_seen(self.model.log_probs(s, a)[0], seen)
        self.intrinsic.update(cell, action, log_m)
        self.visits[next_cell] += 1
        self.surprise_sum[cell] += surprise
        self.surprise_count[cell] += 1
        self.steps += 1
        self.explorer.after_step(self)
        return surprise

    def start(self, cell: int) -> None:
        """The robot is at ``cell`` before the first step."""
        self.visits[cell] += 1

    @torch.no_grad()
    def plan(self) -> None:
        """Update the exploration policy by gradient value iteration over replayed states."""
        p = self.config.planning
        states = self.replay.states()
        q_of_values = self._primitive_q(self.intrinsic(states), self.model.probs_all_actions(states))
        self.planning_residual = self.values.sweep(states, q_of_values, p.lr, p.iterations)

    # -- what is logged ------------------------------------------------------------------------
    def visited_states(self) -> int:
        return int((self.visits > 0).sum())

    @torch.no_grad()
    def intrinsic_table(self) -> np.ndarray:
        """r_int(s, a) for every pair: ``[n_cells, 4]``."""
        return self.intrinsic(torch.arange(self.world.n_cells)).numpy()

    def mean_surprise_by_cell(self) -> np.ndarray:
        return self.surprise_sum / np.maximum(self.surprise_count, 1)

    # -- checkpoints ---------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "model": self.model.state_dict(),
            "intrinsic": self.intrinsic.state_dict(),
            "values": self.values.state_dict(),
            "replay": self.replay.state_dict(),
            "rng": self.rng.bit_generator.state,
            "seen_next": {f"{s},{a}": nxt for (s, a), nxt in self.seen_next.items()},
            "visits": self.visits.copy(),
            "surprise_sum": self.surprise_sum.copy(),
            "surprise_count": self.surprise_count.copy(),
            "steps": self.steps,
            "planning_residual": self.planning_residual,
        }

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.intrinsic.load_state_dict(state["intrinsic"])
        self.values.load_state_dict(state["values"])
        self.replay.load_state_dict(state["replay"])
        self.rng.bit_generator.state = state["rng"]
        self.seen_next = {tuple(map(int, key.split(","))): list(v) for key, v in state["seen_next"].items()}
        self.visits[:] = state["visits"]
        self.surprise_sum[:] = state["surprise_sum"]
        self.surprise_count[:] = state["surprise_count"]
        self.steps = int(state["steps"])
        self.planning_residual = float(state["planning_residual"])
