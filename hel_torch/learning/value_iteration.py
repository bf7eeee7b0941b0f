"""Gradient value iteration with linear values (Alg. 2, lines 11–18 and 20–29; SPEC item 5).

V(s) = θᵀφ(s) with θ an ``nn.Linear(dim, 1)``. For a set of choices c (primitives and options)
with reward r_c(s) and discounted next-feature vector P^c φ(s),

    Q(s, c) = r_cᵀ U^c φ(s) + (P^c φ(s))ᵀ θ,

and each sweep moves θ toward max_c Q(s, c) at every state of the sweep (Alg. 2, line 14):

    θ ← θ + η [max_c Q(s, c) − θᵀφ(s)] φ(s).

Because (P^c φ(s))ᵀθ = Σ_{s'} [P^c]_{s'} V(s'), callers give Q as a function of the values of
all cells (:meth:`LinearValues.all_values`), which works the same for every feature map and
never builds next-feature tensors. The sweep is batched over states (a Jacobi sweep) with the
per-feature normalised step of :class:`~hel_torch.learning.features.FeatureLinear`; with one-hot
features and η = 1 it is exact value iteration on the model. For a primitive a, U^a φ(s) = φ(s)
and P^a φ(s) = γ E_P[φ(s')|s, a]: γ is folded into P once (SPEC item 5).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from hel_torch.learning.features import FeatureLinear, Features, OneHotFeatures


class LinearValues(nn.Module):
    """θ: one value function over φ, planned by :meth:`sweep`; or (``members`` = B, one-hot) B of
    them as one table over global cells b · n_cells + s (:mod:`hel_torch.learning.transition_model`),
    planned together: a sweep over global cells moves each member's θ by its own TD errors."""

    def __init__(self, features: Features, initial_value: float = 0.0, members: int = 1):
        super().__init__()
        if members > 1 and not features.one_hot:
            raise ValueError("values of several members need one-hot features (model.features=onehot)")
        self.features = features if members == 1 else OneHotFeatures(members * features.dim)
        self.theta = FeatureLinear(self.features, 1)
        with torch.no_grad():
            self.theta.rows.fill_(initial_value / features.active)  # V(s) = initial_value everywhere

    def member(self, b: int, features: Features) -> LinearValues:
        """Member b (``features``: its own φ) as values of its own, sharing this table's storage."""
        if self.features is features:
            return self
        one = LinearValues(features)
        n = features.dim
        one.theta = FeatureLinear(features, 1, rows=self.theta.rows[b * n : (b + 1) * n])
        return one

    @property
    def vector(self) -> torch.Tensor:
        """θ as a ``[dim]`` vector."""
        return self.theta.rows[:, 0]

    def forward(self, cells: torch.Tensor) -> torch.Tensor:
        """V(s) = θᵀφ(s): ``[B]``."""
        return self.theta(cells)[:, 0]

    def all_values(self) -> torch.Tensor:
        """V of every cell, ``[n_cells]`` (θ itself for one-hot features; every member's, by global cell)."""
        if self.features.one_hot:
            return self.vector
        return self.features.table @ self.vector

    @torch.no_grad()
    def sweep(
        self,
        cells: torch.Tensor,
        q_of_values: Callable[[torch.Tensor], torch.Tensor],
        lr: float,
        iterations: int,
    ) -> float:
        """``iterations`` sweeps over ``cells``; ``q_of_values(V_all) -> [B, C]`` gives Q(s, c)
        for the batch (−inf for a choice not available at s). Returns the last sweep's largest
        |TD error| (0 when converged)."""
        errors = self.sweep_errors(cells, q_of_values, lr, iterations)
        return float(errors.max()) if errors.numel() else 0.0

    @torch.no_grad()
    def sweep_errors(
        self,
        cells: torch.Tensor,
        q_of_values: Callable[[torch.Tensor], torch.Tensor],
        lr: float,
        iterations: int,
    ) -> torch.Tensor:
        """:meth:`sweep`, returning the last sweep's |TD error| at each of ``cells``: ``[B]``."""
        delta = torch.zeros(len(cells))
        for _ in range(iterations):
            target = q_of_values(self.all_values()).max(1).values
            delta = target - self(cells)
            self.theta.sgd_step(cells, -delta[:, None], lr)
        return delta.abs()
