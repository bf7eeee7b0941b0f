"""Exploration rewards of the baselines (paper §5.2; SPEC "Baselines"), in place of r_int.

Each is read like :class:`~hel_torch.learning.intrinsic_reward.IntrinsicReward`: ``reward(cells)`` is the
reward of every action at a batch of cells, ``[B, 4]``, in (0, 1] like r_int, so that the shared
planning settings (γ, the optimistic θ⁰ = 1/(1 − γ)) mean the same for every explorer. Each learns
from the real transitions through ``observe(cell, action, next_cell)``.

* :class:`CountBonus`: β / √n(s, a), the classic tabular count bonus; an untried pair gets β.
* :class:`Ex2Bonus`: EX2 (Fu, Co-Reyes, Levine 2017), an amortised exemplar discriminator
  D(x*, x) trained to tell an exemplar x* from replayed states x. With one positive (x*, x*) and
  one negative (x*, x ~ replay) per exemplar, the optimal D(x*, x*) = 1 / (1 + p(x*)), p the
  replay's state distribution, whatever distribution the exemplars come from; so the novelty
  bonus −log((1 − D)/D) = logit D(x*, x*) estimates −log p(x*).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import torch
from torch import nn

from hel_torch.learning.features import Features
from hel_torch.learning.replay import ReplayBuffer


class CountBonus(nn.Module):
    """β / √n(s, a). Its cells may be global (b · n_cells + s): ``n_cells`` is then the population's
    total, and :meth:`member` gives member b's own bonus, sharing the counts."""

    def __init__(self, n_cells: int, n_actions: int, beta: float = 1.0, counts: torch.Tensor | None = None):
        super().__init__()
        self.beta = beta
        if counts is None:
            counts = torch.zeros(n_cells, n_actions, dtype=torch.int64)
        self.register_buffer("counts", counts)

    def member(self, b: int, n_cells: int) -> CountBonus:
        if len(self.counts) == n_cells:
            return self
        return CountBonus(n_cells, self.counts.shape[1], self.beta, counts=self.counts[b * n_cells : (b + 1) * n_cells])

    def forward(self, cells: torch.Tensor) -> torch.Tensor:
        """β / √n(s, a) for every action; n = 0 reads as one visit (the bonus starts at β)."""
        return self.beta * self.counts[cells].clamp(min=1).to(torch.float32).rsqrt()

    def every_pair(self) -> torch.Tensor:
        """The bonus of every pair, ``[n_cells, n_actions]`` (``self(arange)`` without the gather)."""
        return self.beta * self.counts.clamp(min=1).to(torch.float32).rsqrt()

    def observe(self, cell: int, action: int, next_cell: int) -> None:
        self.observe_many(np.array([cell]), np.array([action]), np.array([next_cell]))

    def observe_many(self, cells: np.ndarray, actions: np.ndarray, next_cells: np.ndarray) -> None:
        """:meth:`observe` of many transitions at once."""
        self.counts.index_put_(
            (torch.from_numpy(cells), torch.from_numpy(actions)),
            torch.ones(len(cells), dtype=torch.int64),
            accumulate=True,
        )


class ExemplarDiscriminator(nn.Module):
    """logit D(x*, x): is x the exemplar x*? Both go through one shared encoder; the head sees
    the two codes and their product (which says "same state" whatever the state is, so the
    net generalises to exemplars it was never trained on: never-seen states look novel).

    It takes cells; with one-hot features the encoder's first layer reads its weight column of
    each cell (the same numbers as multiplying by φ(s), without building φ)."""

    def __init__(self, features: Features, hidden: int):
        super().__init__()
        self.features = features
        self.first = nn.Linear(features.dim, hidden)
        self.head = nn.Sequential(nn.Linear(3 * hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def encode(self, cells: torch.Tensor) -> torch.Tensor:
        if self.features.one_hot:
            pre = nn.functional.embedding(cells, self.first.weight.t()) + self.first.bias
        else:
            pre = self.first(self.features.encode(cells))
        return torch.relu(pre)

    def logits(self, exemplar_codes: torch.Tensor, query_codes: torch.Tensor) -> torch.Tensor:
        e, q = exemplar_codes, query_codes
        return self.head(torch.cat([e, q, e * q], -1)).squeeze(-1)

    def forward(self, exemplars: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        return self.logits(self.encode(exemplars), self.encode(queries))


class Ex2Bonus(nn.Module):
    """The EX2 novelty bonus of each state, for every action (it rewards being in s).

    Every ``every`` steps the discriminator takes ``updates`` Adam steps on ``batch_size``
    exemplars, each with its positive (x*, x*) and a negative (x*, x) with x a replayed next
    state; then the bonus of every cell is refreshed. ``exemplars`` says where x* comes from:

    * ``replayed`` (default, our reading): uniform over the distinct states the replay holds. The
      bonus is read at every one of them (planning sweeps all replayed states), so each is
      trained as an exemplar and its bonus follows the replay as the replay changes;
    * ``recent``: the last ``window`` visited states, EX2's online form, where the bonus is only
      needed for the current batch of states. Read as a table it goes stale: a state not visited
      recently keeps whatever its bonus was when it last was.
    Scale (our reading, to share r_int's range): the bonus is divided by log |replay|, the bonus
    of a state seen once, and clipped to [floor, 1]; before the first fit every state reads 1,
    and so does every state the replay has never seen.
    """

    def __init__(
        self,
        features: Features,
        n_cells: int,
        n_actions: int,
        replay: ReplayBuffer,
        seed: int,
        hidden: int = 32,
        lr: float = 0.01,
        batch_size: int = 128,
        updates: int = 20,
        every: int = 100,
        exemplars: str = "replayed",
        window: int = 1000,
        floor: float = 1e-6,
    ):
        super().__init__()
        self.features, self.n_cells, self.n_actions, self.replay = features, n_cells, n_actions, replay
        if exemplars not in ("replayed", "recent"):
            raise ValueError(f"exemplars must be 'replayed' or 'recent', got {exemplars!r}")
        self.batch_size, self.updates, self.every, self.floor = batch_size, updates, every, floor
        self.exemplars = exemplars
        with torch.random.fork_rng():  # its initial weights from its own seed, whatever else was built before it
            torch.manual_seed(seed)
            self.discriminator = ExemplarDiscriminator(features, hidden)
        self.optimizer = torch.optim.Adam(self.discriminator.parameters(), lr=lr, foreach=True)
        self.recent: deque[int] = deque(maxlen=window)
        self.rng = np.random.default_rng(seed)
        self.steps = 0
        self.register_buffer("table", torch.ones(n_cells))
        self.labels = torch.cat([torch.ones(batch_size), torch.zeros(batch_size)])  # positives, then negatives

    def forward(self, cells: torch.Tensor) -> torch.Tensor:
        return self.table[cells, None].expand(-1, self.n_actions)

    def every_pair(self) -> torch.Tensor:
        """The bonus of every pair, ``[n_cells, n_actions]``."""
        return self.table[:, None].expand(-1, self.n_actions)

    def observe(self, cell: int, action: int, next_cell: int) -> None:
        self.recent.append(next_cell)
        self.steps += 1
        if self.steps % self.every == 0:
            self.fit()
            self.refresh()

    def fit(self) -> float:
        """``updates`` discriminator steps; returns the last minibatch's loss."""
        if self.exemplars == "replayed":
            pool = self.replay.states().numpy()
        else:
            pool = np.fromiter(self.recent, dtype=np.int64)
        loss = torch.tensor(float("nan"))
        with torch.enable_grad():
            for _ in range(self.updates):
                exemplars = torch.from_numpy(pool[self.rng.integers(len(pool), size=self.batch_size)])
                replayed = self.rng.integers(len(self.replay), size=self.batch_size)
                negatives = torch.from_numpy(self.replay.next_cells[replayed])
                codes = self.discriminator.encode(torch.cat([exemplars, negatives]))
                x_star, x = codes[: self.batch_size], codes[self.batch_size :]
                # positives (x*, x*), then negatives (x*, x): the exemplar's code serves both
                logits = self.discriminator.logits(torch.cat([x_star, x_star]), torch.cat([x_star, x]))
                loss = nn.functional.binary_cross_entropy_with_logits(logits, self.labels)
                self.optimizer.zero_grad()
                loss.backward()
                self.optimizer.step()
        return float(loss.detach())

    @torch.no_grad()
    def novelty(self, cells: torch.Tensor) -> torch.Tensor:
        """−log((1 − D)/D) = logit D(x*, x*) of each cell as its own exemplar: ≈ −log p(x*)."""
        codes = self.discriminator.encode(cells)
        return self.discriminator.logits(codes, codes)

    @torch.no_grad()
    def refresh(self) -> None:
        """The bonus of every cell. A cell the replay never mentions has p = 0, so −log p = ∞:
        it reads 1 (the clip) rather than whatever the net extrapolates for a code never trained."""
        scale = math.log(max(len(self.replay), 2))
        table = torch.ones(self.n_cells)
        seen = self.replay.states()
        table[seen] = (self.novelty(seen) / scale).clamp(self.floor, 1.0)
        self.table = table

    # What a checkpoint needs beyond the parameters (nn.Module puts it in ``state_dict``).
    def get_extra_state(self) -> dict:
        return {
            "recent": list(self.recent),
            "rng": self.rng.bit_generator.state,
            "steps": self.steps,
            "optimizer": self.optimizer.state_dict(),
        }

    def set_extra_state(self, state: dict) -> None:
        self.recent.clear()
        self.recent.extend(state["recent"])
        self.rng.bit_generator.state = state["rng"]
        self.steps = int(state["steps"])
        self.optimizer.load_state_dict(state["optimizer"])
