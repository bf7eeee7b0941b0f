"""Universal option models (paper §4.2, Eqs. 19–20; SPEC item 4) as pure TD-target functions.

For an option o with termination β, U^o φ(s) ≈ E[Σ_{t<k} γᵗ φ(s_t)] (discounted occupancy until
termination) and P^o φ(s) ≈ E[γᵏ φ(s_k)] (discounted termination state). From a transition
s_t → s_{t+1} the semi-gradient TD targets are (detached)

    U:  φ(s_t) + γ (1 − β(s_{t+1})) U φ(s_{t+1})                                  (Eq. 19)
    P:  γ [(1 − β(s_{t+1})) P φ(s_{t+1}) + β(s_{t+1}) φ(s_{t+1})]                  (Eq. 20)

and a plain SGD step U ← U + η (target − U φ(s_t)) φ(s_t)ᵀ is exactly the paper's rule.

:func:`uom_targets` writes both in the composed form that also covers a step made by an inner
option c (call-and-return): the occupancy of the step is U^c φ(s_t) instead of φ(s_t), and its
successors s' are weighted by [P^c φ(s_t)]_{s'} (which already carries γᵏ) instead of γ.
Weights over several successors give the expected target under a model (a simulated backup).
"""

from __future__ import annotations

import torch


def uom_targets(
    occupancy_t: torch.Tensor,
    weights_tp1: torch.Tensor,
    beta_tp1: torch.Tensor,
    u_tp1: torch.Tensor,
    p_tp1: torch.Tensor,
    phi_tp1: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """TD targets for U φ(s_t) and P φ(s_t): both ``[B, d]``.

    Args:
        occupancy_t: ``[B, d]`` discounted occupancy of the step: φ(s_t) for a primitive.
        weights_tp1: ``[B, K]`` weight of each successor: γ·P(s'|s_t, a) for a primitive
            (γ for one sampled s', as in Eqs. 19–20).
        beta_tp1: ``[B, K]`` termination probability β(s') of the option being modelled.
        u_tp1, p_tp1: ``[B, K, d]`` current U φ(s') and P φ(s') (detached).
        phi_tp1: ``[B, K, d]`` φ(s').
    """
    if occupancy_t.ndim != 2 or weights_tp1.shape != beta_tp1.shape or u_tp1.shape != phi_tp1.shape:
        raise ValueError("uom_targets: shapes must be [B, d], [B, K], [B, K] and [B, K, d]")
    continues = (weights_tp1 * (1.0 - beta_tp1)).unsqueeze(1)  # [B, 1, K]: sums over K as batched matmuls
    stops = (weights_tp1 * beta_tp1).unsqueeze(1)
    u_target = occupancy_t + (continues @ u_tp1).squeeze(1)
    p_target = (continues @ p_tp1 + stops @ phi_tp1).squeeze(1)
    return u_target.detach(), p_target.detach()
