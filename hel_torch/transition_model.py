"""The learned transition model P(s'|s, a) of primitive actions (SPEC "The method", item 1).

Logits are an ``nn.Linear`` of φ(s) with one block of ``n_cells`` outputs per action; P is their
softmax. It is trained to maximise the log-likelihood of replayed transitions, i.e. to minimise
the paper's loss ℓ(P; D) = −(1/|D|) Σ log P(s'|s, a) (§5.2). Logits start at zero (P uniform),
so no next state ever has probability zero; reported log-probabilities are also floored at
``log(prob_floor)`` so that no loss, surprise or KL is ever infinite.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from hel_torch.envs.world import N_ACTIONS, World
from hel_torch.features import FeatureLinear, Features, OneHotFeatures


class TransitionModel(nn.Module):
    def __init__(self, features: Features, n_cells: int, n_actions: int, lr: float, prob_floor: float = 1e-12):
        super().__init__()
        self.features = features
        self.n_cells = n_cells
        self.n_actions = n_actions
        self.lr = lr
        self.log_floor = math.log(prob_floor)
        self.logits = FeatureLinear(features, n_actions * n_cells)

    @classmethod
    def exact(cls, world: World, lr: float = 1.0) -> TransitionModel:
        """A one-hot model whose P is the world's true Q (logits log Q; impossible outcomes at
        e^-30): the reference that option models and planners are checked against."""
        n = world.n_cells
        model = cls(OneHotFeatures(n), n, N_ACTIONS, lr)
        q = torch.from_numpy(world.transition_matrix()).float()
        with torch.no_grad():
            model.logits.rows.view(n, N_ACTIONS, n).copy_(q.clamp(min=1e-30).log())
        return model

    def _block_logits(self, cells: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Logits of P(·|s, a) for a batch of pairs: ``[B, n_cells]``."""
        if self.features.one_hot:
            return self.logits.rows.view(-1, self.n_actions, self.n_cells)[cells, actions]
        all_logits = self.logits(cells).view(-1, self.n_actions, self.n_cells)
        return all_logits[torch.arange(len(cells)), actions]

    def log_probs(self, cells: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log P(·|s, a): ``[B, n_cells]``, floored."""
        return torch.log_softmax(self._block_logits(cells, actions), -1).clamp(min=self.log_floor)

    def log_prob(self, cells: torch.Tensor, actions: torch.Tensor, next_cells: torch.Tensor) -> torch.Tensor:
        """log P(s'|s, a): ``[B]``, floored."""
        return self.log_probs(cells, actions).gather(1, next_cells[:, None])[:, 0]

    def probs_all_actions(self, cells: torch.Tensor) -> torch.Tensor:
        """P(·|s, a) for every action: ``[B, n_actions, n_cells]``."""
        return torch.softmax(self.logits(cells).view(-1, self.n_actions, self.n_cells), -1)

    def log_probs_all_actions(self, cells: torch.Tensor) -> torch.Tensor:
        """log P(·|s, a) for every action: ``[B, n_actions, n_cells]``, floored."""
        logits = self.logits(cells).view(-1, self.n_actions, self.n_cells)
        return torch.log_softmax(logits, -1).clamp(min=self.log_floor)

    def expected_next_features(self, cells: torch.Tensor) -> torch.Tensor:
        """E_P[φ(s')|s, a] for every action: ``[B, n_actions, dim]``; γ times this is P^a φ(s)."""
        probs = self.probs_all_actions(cells)
        if self.features.one_hot:
            return probs
        return probs @ self.features.table

    @torch.no_grad()
    def learn(self, cells: torch.Tensor, actions: torch.Tensor, next_cells: torch.Tensor) -> float:
        """One SGD step on the minibatch's negative log-likelihood; returns the loss before it.

        The gradient of −log softmax(z)[s'] w.r.t. the block's logits z is softmax(z) − e_{s'}.
        It is averaged per (feature, action), as :meth:`FeatureLinear.sgd_step` does per feature.
        """
        logits = self._block_logits(cells, actions)
        log_p = torch.log_softmax(logits, -1)
        loss = -log_p.gather(1, next_cells[:, None]).clamp(min=self.log_floor).mean()
        grad = log_p.exp()
        grad[torch.arange(len(cells)), next_cells] -= 1.0
        blocks = self.logits.rows.view(-1, self.n_actions, self.n_cells)
        if self.features.one_hot:
            pair = cells * self.n_actions + actions
            per_sample = 1.0 / torch.bincount(pair)[pair]
            blocks.index_put_((cells, actions), grad * (-self.lr * per_sample)[:, None], accumulate=True)
        else:
            phi = self.features.encode(cells)
            for a in torch.unique(actions).tolist():
                mask = actions == a
                phi_a = phi[mask]
                step = phi_a.t() @ grad[mask] / phi_a.sum(0).clamp(min=1.0)[:, None]
                blocks[:, a, :] -= self.lr * step
        return float(loss)
