"""Feature maps φ(s) and the linear maps W φ(s) that every model of the paper is built from.

Two feature maps share one interface:

* :class:`OneHotFeatures` (default): φ(s) = e_s. Every linear model becomes a table and is
  exact; ``FeatureLinear`` then reads W φ(s) = W[:, s] by gathering instead of multiplying.
* :class:`CompactFeatures`: φ(s) = onehot(row) ⊕ onehot(col) ⊕ onehot(room), so models are a
  genuine approximation (dimension 2·side + n_rooms + 1 instead of n_cells).

:class:`FeatureLinear` is an ``nn.Linear`` on φ(s) indexed by cells. Its weight is stored
input-major (``weight.t()`` is contiguous), so with one-hot features the column of a state is
one contiguous row in memory, and its SGD step touches only the columns of the batch's states.
Its parameters do not require gradients: every model built on it is updated by an explicit
rule (a TD or log-likelihood step), so no autograd graph is ever recorded, with or without
``torch.no_grad``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from hel_torch.envs.world import World


class Features:
    """φ: cells -> R^dim. ``one_hot`` tells models they may gather instead of multiply."""

    dim: int
    one_hot: bool
    active: int  # features set to 1 in every φ(s): 1 for one-hot, 3 for compact

    def encode(self, cells: torch.Tensor) -> torch.Tensor:
        """φ(s) for a batch of cells: ``[B] -> [B, dim]`` float32."""
        raise NotImplementedError


class OneHotFeatures(Features):
    one_hot = True
    active = 1

    def __init__(self, n_cells: int):
        self.dim = n_cells

    def encode(self, cells: torch.Tensor) -> torch.Tensor:
        return nn.functional.one_hot(cells, self.dim).to(torch.float32)

    def counts(self, cells: torch.Tensor) -> torch.Tensor:
        """How often each cell occurs in a batch: ``[dim]``."""
        return torch.bincount(cells, minlength=self.dim).to(torch.float32)


class CompactFeatures(Features):
    """onehot(row) ⊕ onehot(col) ⊕ onehot(room); doorways use room slot 0."""

    one_hot = False
    active = 3

    def __init__(self, world: World, cells: np.ndarray | None = None):
        """``cells``, if given: φ of those global cells only, indexed 0..len(cells)−1 (an option's
        local cells L^o), with the same dimension as the world's."""
        rows, cols = world.map.shape
        rc = torch.as_tensor(world.cell_rc)
        room = torch.as_tensor(world.cell_room)
        self.dim = rows + cols + world.n_rooms + 1
        table = torch.zeros(world.n_cells, self.dim)
        index = torch.arange(world.n_cells)
        table[index, rc[:, 0]] = 1.0
        table[index, rows + rc[:, 1]] = 1.0
        table[index, rows + cols + room] = 1.0
        self.table = table if cells is None else table[torch.as_tensor(cells)]

    def encode(self, cells: torch.Tensor) -> torch.Tensor:
        return self.table[cells]


def make_features(kind: str, world: World, cells: np.ndarray | None = None) -> Features:
    """φ of every cell of ``world``, or (``cells``) of those cells only, indexed in their order."""
    if kind == "onehot":
        return OneHotFeatures(world.n_cells if cells is None else len(cells))
    if kind == "compact":
        return CompactFeatures(world, cells)
    raise ValueError(f"unknown features {kind!r}; use onehot or compact")


class FeatureLinear(nn.Module):
    """y(s) = W φ(s) + b for cells s, with a normalised SGD step.

    ``sgd_step(cells, grad_out, lr)`` applies W ← W − lr · G, where column j of G is the mean
    of ``grad_out[b] φ_j(s_b)`` over the samples that activate feature j (a diagonal
    preconditioning of the minibatch gradient). With one-hot features and lr = 1 this moves
    each visited state's entry exactly by its (mean) error: the tabular update.
    """

    def __init__(
        self,
        features: Features,
        out_features: int,
        bias: bool = False,
        init: float = 0.0,
        rows: torch.Tensor | None = None,
    ):
        """``rows``, if given, is the ``[dim, out_features]`` storage to use (shared, not copied: a
        member of a population's table, :mod:`hel_torch.learning.transition_model`); zeros otherwise."""
        super().__init__()
        self.features = features
        # Built on the meta device: no storage is allocated or initialised, the weights are set below.
        self.linear = nn.Linear(features.dim, out_features, bias=bias, device="meta")
        weight = torch.zeros(features.dim, out_features) if rows is None else rows  # input-major, see module doc
        if weight.shape != (features.dim, out_features):
            raise ValueError(f"rows must be [{features.dim}, {out_features}], got {list(weight.shape)}")
        self.linear.weight = nn.Parameter(weight.t(), requires_grad=False)
        self.rows = weight  # the weight as [in_features, out_features] (contiguous): row s is W φ(e_s)
        if bias:
            self.linear.bias = nn.Parameter(torch.full((out_features,), float(init)), requires_grad=False)
        elif init:
            raise ValueError("a non-zero init needs bias=True")

    def _apply(self, fn, recurse=True):
        """Keep ``rows`` the weight's view if a conversion replaces the parameter's tensor."""
        out = super()._apply(fn, recurse)
        self.rows = self.linear.weight.t()
        return out

    def forward(self, cells: torch.Tensor) -> torch.Tensor:
        if self.features.one_hot:
            out = self.rows[cells]
            return out if self.linear.bias is None else out + self.linear.bias
        return self.linear(self.features.encode(cells))

    def dense(self, cells: torch.Tensor) -> torch.Tensor:
        """The same numbers by an explicit matmul with φ (the reference for the gather path)."""
        return self.linear(self.features.encode(cells))

    def sgd_step(
        self,
        cells: torch.Tensor,
        grad_out: torch.Tensor,
        lr: float,
        distinct: bool = False,
    ) -> None:
        """The step for the samples at ``cells`` with output gradients ``grad_out``; ``distinct``: no cell
        occurs twice (a sweep over states), so with one-hot features each is its own mean."""
        if self.features.one_hot:
            step = grad_out if distinct else grad_out * (1.0 / self.features.counts(cells)[cells])[:, None]
            self.rows.index_add_(0, cells, step, alpha=-lr)
        else:
            phi = self.features.encode(cells)
            grad = phi.t() @ grad_out / phi.sum(0).clamp(min=1.0)[:, None]
            self.rows.sub_(lr * grad)
        if self.linear.bias is not None:
            self.linear.bias.sub_(lr * grad_out.mean(0))
