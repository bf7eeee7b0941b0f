"""Gradient value iteration with linear values (Alg. 2, lines 11–18; SPEC item 5).

V(s) = θᵀφ(s) with θ an ``nn.Linear(dim, 1)``. For a set of choices c (primitives now, options
later) with reward r_c(s) and discounted next-feature vector P^c φ(s),

    Q(s, c) = r_c(s) + (P^c φ(s))ᵀ θ,

and each sweep moves θ toward max_c Q(s, c) at every replayed state (Alg. 2, line 14):

    θ ← θ + η [max_c Q(s, c) − θᵀφ(s)] φ(s).

The sweep is batched over states (a Jacobi sweep) with the per-feature normalised step of
:class:`~hel_torch.features.FeatureLinear`; with one-hot features and η = 1 it is exact value
iteration on the learned model. For a primitive a, P^a φ(s) = γ E_P[φ(s')|s, a] (γ is folded in
here once; SPEC item 5 says not to discount twice).
"""

from __future__ import annotations

import torch
from torch import nn

from hel_torch.features import FeatureLinear, Features


class LinearValues(nn.Module):
    """θ: one value function over φ, planned by :meth:`sweep`."""

    def __init__(self, features: Features, initial_value: float = 0.0):
        super().__init__()
        self.theta = FeatureLinear(features, 1)
        with torch.no_grad():
            self.theta.rows.fill_(initial_value / features.active)  # V(s) = initial_value everywhere

    @property
    def vector(self) -> torch.Tensor:
        """θ as a ``[dim]`` vector."""
        return self.theta.rows[:, 0]

    def forward(self, cells: torch.Tensor) -> torch.Tensor:
        """V(s) = θᵀφ(s): ``[B]``."""
        return self.theta(cells)[:, 0]

    def q_values(self, rewards: torch.Tensor, discounted_next_features: torch.Tensor) -> torch.Tensor:
        """Q(s, c) = r_c(s) + (P^c φ(s))ᵀθ for ``rewards [B, C]`` and ``P^c φ(s) [B, C, dim]``."""
        return rewards + discounted_next_features @ self.vector

    @torch.no_grad()
    def sweep(
        self,
        cells: torch.Tensor,
        rewards: torch.Tensor,
        discounted_next_features: torch.Tensor,
        lr: float,
        iterations: int,
    ) -> float:
        """``iterations`` sweeps of gradient value iteration over ``cells``; returns the last
        sweep's largest |TD error| (0 when converged)."""
        delta = torch.zeros(())
        for _ in range(iterations):
            target = self.q_values(rewards, discounted_next_features).max(1).values
            delta = target - self(cells)
            self.theta.sgd_step(cells, -delta[:, None], lr)
        return float(delta.abs().max()) if delta.numel() else 0.0
