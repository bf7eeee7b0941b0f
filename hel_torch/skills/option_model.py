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
Options use local one-hot features, so with w(s') the weight of successor s' the targets of a
batch of steps are matrix products with the rows of U and P:

    U:  occupancy + C U,        P:  C P + B,
    C = Σ_{s'} w(s') (1 − β(s')) φ(s')ᵀ  (going on from s'),   B = Σ_{s'} w(s') β(s') φ(s')ᵀ  (stopping there),

one row per step; C has a few non-zeros per row, so it may be a sparse tensor.

Swept with η = 1 over all the acting states at once, these targets are Jacobi steps of a linear
system, and :func:`uom_fixed_point` solves it directly: least-squares TD (LSTD, Bradtke & Barto
1996; Boyan 2002), which for tables is the fixed point of the same updates.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy import sparse
from scipy.sparse.linalg import splu


def uom_targets(
    occupancy: torch.Tensor,
    continues: torch.Tensor,
    stops: torch.Tensor,
    u_rows: torch.Tensor,
    p_rows: torch.Tensor,
    u_out: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """TD targets for U φ(s_t) and P φ(s_t) of a batch of steps: both ``[B, d]``.

    Args:
        occupancy: ``[B, d]`` discounted occupancy of the step: φ(s_t) for a primitive.
        continues: ``[B, d]`` C, dense or sparse COO: row b holds w(s')(1 − β(s')) at each
            successor s' (w = γ·P(s'|s_t, a) for a primitive; γ for one sampled s', as in
            Eqs. 19–20).
        stops: ``[B, e]`` B: w(s') β(s') at each successor s', in P's columns.
        u_rows: ``[d, d]`` current U φ(s') for every s' (detached).
        p_rows: ``[d, e]`` current P φ(s') for every s' (detached): all d columns, or only the e
            where the option can end (P is 0 in the others, and so is its target).
        u_out: ``[B, d]`` storage for U's targets (a loop of sweeps reuses one; the same numbers).
    """
    d = u_rows.shape[1]
    if (
        occupancy.shape[1] != d
        or continues.shape != (occupancy.shape[0], d)
        or u_rows.shape != (d, d)
        or p_rows.shape[0] != d
        or stops.shape != (occupancy.shape[0], p_rows.shape[1])
    ):
        raise ValueError("uom_targets: shapes must be [B, d], [B, d], [B, e], [d, d] and [d, e]")
    u_target = torch.addmm(occupancy, continues, u_rows, out=u_out)  # occupancy + C U, in one pass
    p_target = torch.addmm(stops, continues, p_rows)
    return u_target.detach(), p_target.detach()


def uom_fixed_point(
    occupancy: torch.Tensor,
    continues: torch.Tensor,
    stops: torch.Tensor,
    acting: torch.Tensor,
    u_rows: torch.Tensor,
    p_rows: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The tables' rows at the acting states where :func:`uom_targets` equals the current value,
    ``U φ(s) = occupancy + C U`` and ``P φ(s) = C P + B`` (one-hot features: row b of the
    batch is the step from the local cell ``acting[b]``, all distinct): ``[B, d]`` and ``[B, e]``.

    The rows of cells not in ``acting`` are the fixed ones of ``u_rows``, ``p_rows``. With X the
    unknown rows, (I − C_AA) X = [occupancy | B] + C_AO [U_O | P_O], solved by a sparse LU in float64.
    It has one solution: a row of C sums to at most γ < 1 (a step's successors carry γ, or an inner
    option's γᵏ), so I − C_AA is strictly diagonally dominant.
    """
    n, d = occupancy.shape
    c = (continues if continues.is_sparse else continues.to_sparse()).coalesce()
    going = c.values() != 0  # a step that stops (β = 1) has weight 0 in C: not part of the system
    row, col = c.indices()[:, going].numpy()
    weight = c.values()[going].double().numpy()
    unknown = np.full(d, -1)
    unknown[acting.numpy()] = np.arange(n)
    inner = unknown[col] >= 0
    going_on = sparse.csc_matrix((weight[inner], (row[inner], unknown[col[inner]])), shape=(n, n))
    rhs = np.empty((n, d + stops.shape[1]))  # [occupancy | B] in float64, cast in the copy
    rhs[:, :d], rhs[:, d:] = occupancy.numpy(), stops.numpy()
    if not inner.all():  # steps that go on from a cell with a fixed row (none in an option's own TD)
        fixed = sparse.csr_matrix((weight[~inner], (row[~inner], col[~inner])), shape=(n, d))
        rhs += fixed @ np.hstack([u_rows.double().numpy(), p_rows.double().numpy()])
    x = torch.from_numpy(splu(sparse.identity(n, format="csc") - going_on).solve(rhs)).to(occupancy.dtype)
    return x[:, :d], x[:, d:]
