"""The learned transition model P(s'|s, a) of primitive actions (SPEC "The method", item 1).

Logits are an ``nn.Linear`` of φ(s) with one block of ``n_cells`` outputs per action; P is their
softmax. It is trained to maximise the log-likelihood of replayed transitions, i.e. to minimise
the paper's loss ℓ(P; D) = −(1/|D|) Σ log P(s'|s, a) (§5.2). Logits start at zero (P uniform),
so no next state ever has probability zero; reported log-probabilities are also floored at
``log(prob_floor)`` so that no loss, surprise or KL is ever infinite.

With one-hot features the model also keeps each pair's *support*: the next states it has been
trained towards. Every other next state of the pair has only ever been pushed down by its own
softmax share, starting from the same zero logit, so all of them keep one shared logit: P(·|s, a)
is its values on the support plus a uniform remainder. :meth:`next_values` uses that to compute
E_P[V(s')] exactly in O(|support|) per pair instead of O(n_cells), which is what makes planning
over every replayed state cheap.

**Members** (the population engine, :class:`~hel_torch.explorers.population.Population`): with one-hot
features, ``members`` = B models of B runs are one table whose rows are indexed by *global*
cells, g = b · n_cells + s for cell s of member b; next cells stay each member's own. Every method
takes global cells (for one member they are the cells themselves), so one call learns or reads
for all members at once, and each member's rows see only its own samples: the numbers are those
of B separate models. :meth:`member` gives member b as a model of its own, sharing the storage.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from hel_torch.envs.world import N_ACTIONS, World
from hel_torch.learning.features import FeatureLinear, Features, OneHotFeatures

# Below this many cells next_values() multiplies the dense rows: fewer operations than the support path.
_DENSE_BELOW = 16
_ROWS = 2048  # pairs whose dense rows of P are made at once in most_likely (bounds the transient memory)


def _logsumexp(x: np.ndarray) -> np.ndarray:
    """log Σ exp over the last axis, ``x`` float32 with at least one finite entry per row."""
    top = x.max(-1)
    return top + np.log(np.exp(x - top[..., None]).sum(-1))


class TransitionModel(nn.Module):
    def __init__(
        self,
        features: Features,
        n_cells: int,
        n_actions: int,
        lr: float,
        prob_floor: float = 1e-12,
        members: int = 1,
    ):
        super().__init__()
        if members > 1 and not features.one_hot:
            raise ValueError("a model of several members needs one-hot features (model.features=onehot)")
        self.features = features  # each member's φ
        self.n_cells = n_cells
        self.n_actions = n_actions
        self.lr = lr
        self.prob_floor = prob_floor
        self.log_floor = math.log(prob_floor)
        self.members = members
        table_features = features if members == 1 else OneHotFeatures(members * n_cells)
        self.logits = FeatureLinear(table_features, n_actions * n_cells)
        # One-hot only: row g·A + a lists the next states (g, a) was trained towards, −1 padded.
        self._support = np.full((table_features.dim * n_actions, 4), -1, dtype=np.int64)
        self._support_size = np.zeros(table_features.dim * n_actions, dtype=np.int64)
        self._owner: tuple[TransitionModel, int] | None = None  # (population model, b) of a member

    def member(self, b: int) -> TransitionModel:
        """Member b as a model of its own (cells 0..n_cells-1), sharing this model's storage."""
        if self.members == 1:
            return self
        one = TransitionModel(self.features, self.n_cells, self.n_actions, self.lr, self.prob_floor)
        rows = slice(b * self.n_cells, (b + 1) * self.n_cells)
        one.logits = FeatureLinear(self.features, self.n_actions * self.n_cells, rows=self.logits.rows[rows])
        one._owner = (self, b)
        return one

    def _pair_rows(self) -> slice:
        """This model's rows of the support arrays of the model that owns them."""
        if self._owner is None:
            return slice(None)
        pairs = self.n_cells * self.n_actions
        return slice(self._owner[1] * pairs, (self._owner[1] + 1) * pairs)

    @property
    def support(self) -> np.ndarray:
        return self._support if self._owner is None else self._owner[0]._support[self._pair_rows()]

    @property
    def support_size(self) -> np.ndarray:
        return self._support_size if self._owner is None else self._owner[0]._support_size[self._pair_rows()]

    @classmethod
    def exact(cls, world: World, lr: float = 1.0) -> TransitionModel:
        """A one-hot model whose P is the world's true Q (logits log Q; impossible outcomes at
        e^-30): the reference that option models and planners are checked against."""
        n = world.n_cells
        model = cls(OneHotFeatures(n), n, N_ACTIONS, lr)
        q = torch.from_numpy(world.transition_matrix()).float()
        with torch.no_grad():
            model.logits.rows.view(n, N_ACTIONS, n).copy_(q.clamp(min=1e-30).log())
        pairs, next_cells = np.nonzero(q.view(n * N_ACTIONS, n).numpy())  # every other logit is log 1e-30
        model._add_support(pairs, next_cells)
        return model

    def _add_support(self, pairs: np.ndarray, next_cells: np.ndarray) -> None:
        """Put each (pair, next cell) in the support unless it is there already."""
        if self._owner is not None:
            raise RuntimeError("a member's model learns through its population's model")
        known = (self._support[pairs] == next_cells[:, None]).any(1)
        for pair, nxt in zip(pairs[~known].tolist(), next_cells[~known].tolist()):
            size = self._support_size[pair]
            if nxt in self._support[pair, :size]:
                continue  # a duplicate within this batch
            if size == self._support.shape[1]:
                self._support = np.pad(self._support, ((0, 0), (0, size)), constant_values=-1)
            self._support[pair, size] = nxt
            self._support_size[pair] = size + 1

    def next_values(self, cells: torch.Tensor, dense: bool | None = None):
        """E_P[V(s')|s, a] for every action at a batch of cells, as a function of V over all
        cells: ``v_all [n_cells] -> [B, n_actions]``. The rows of P are computed once, so the
        function can be called for many V (the sweeps of value iteration).

        With one-hot features it reads P as its support plus the uniform remainder (module doc),
        unless ``dense`` (or, if None, the batch has at most 16 cells) asks for the dense product
        of P's rows with V; other features always take the dense product. Both are exact, up to
        rounding, and both compute each cell's row alone, so a member's numbers do not depend on
        the cells of the members beside it; a population takes one path for any batch size.
        """
        # Global cells (module doc): V_all holds every member's values, member b's at b·n_cells + s'.
        member = torch.div(cells, self.n_cells, rounding_mode="floor")
        if dense is None:
            dense = len(cells) <= _DENSE_BELOW
        if dense or not self.features.one_hot:
            probs = self.probs_all_actions(cells)  # [B, A, n]
            return lambda v_all: (probs * v_all.view(-1, self.n_cells)[member][:, None, :]).sum(-1)
        offset = (member * self.n_cells)[:, None, None]
        pairs = cells.numpy()[:, None] * self.n_actions + np.arange(self.n_actions)  # [B, A]
        index, on_support, p, per_other, _ = (torch.from_numpy(a) for a in self._on_support(pairs))

        def expected(v_all: torch.Tensor) -> torch.Tensor:
            v_support = v_all[index + offset] * on_support
            total = v_all.view(-1, self.n_cells).sum(1)[member][:, None]  # Σ_s' V(s') of each cell's member
            return (p * v_support).sum(-1) + per_other * (total - v_support.sum(-1))

        return expected

    def _on_support(self, pairs: np.ndarray):
        """P of one-hot pairs (any shape ``[...]``) read from their supports, as numpy arrays (small
        batches cost less there than as tensors): the support cells ``index [..., k]`` (0 where
        padded), the mask ``on_support``, P on them ``p`` (0 where padded), the probability
        ``per_other`` of each off-support cell, and ``off_support`` (how many there are)."""
        size = self.support_size[pairs]
        width = max(int(size.max()), 1)
        support = self.support[pairs, :width]  # [..., k], −1 padded
        # One off-support cell of each pair: the smallest cell not on it (one of 0..k is not).
        candidates = np.arange(min(width + 1, self.n_cells))
        other = (support[..., None] == candidates).any(-2).argmin(-1)  # [...]
        rows = self.logits.rows.view(-1, self.n_cells).numpy()
        on_support = support >= 0
        index = np.maximum(support, 0)
        z = np.where(on_support, rows[pairs[..., None], index], -np.inf)  # [..., k]
        z_other = rows[pairs, other]  # the logit every off-support cell shares
        off_support = (self.n_cells - size).astype(np.float32)
        top = np.maximum(z.max(-1), z_other)
        log_normaliser = top + np.log(np.exp(z - top[..., None]).sum(-1) + off_support * np.exp(z_other - top))
        p = np.exp(z - log_normaliser[..., None])  # 0 off the support (z = −inf)
        per_other = np.exp(z_other - log_normaliser)
        return index, on_support, p, per_other, off_support

    def most_likely(self, cells: torch.Tensor, actions: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The ``k`` most likely next cells of each pair of a batch and P there: ``[B, ≤ k]`` each, cells −1
        (and P 0) where a pair has fewer. One-hot: of the cells the pair has shown (its support, read
        from it), since P is even over all the others (a pair never tried: 1/n everywhere) and which of
        those equal shares a cut of the dense row keeps is arbitrary, so none is. Other features: the top
        of the dense row, a chunk of pairs at a time."""
        if not len(cells):
            return torch.zeros(0, 0, dtype=torch.int64), torch.zeros(0, 0)
        if self.features.one_hot:
            index, on_support, p, _, _ = self._on_support(cells.numpy() * self.n_actions + actions.numpy())
            order = np.argsort(-p, axis=1, kind="stable")[:, :k]
            top = np.take_along_axis(np.where(on_support, index, -1), order, 1)
            return torch.from_numpy(top), torch.from_numpy(np.take_along_axis(p, order, 1)).float()
        chunks = range(0, len(cells), _ROWS)
        tops = [self.probs(cells[i : i + _ROWS], actions[i : i + _ROWS]).topk(k, -1) for i in chunks]
        return torch.cat([t.indices for t in tops]), torch.cat([t.values for t in tops])

    def _block_logits(self, cells: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Logits of P(·|s, a) for a batch of pairs: ``[B, n_cells]``."""
        if self.features.one_hot:
            return self.logits.rows.view(-1, self.n_cells).index_select(0, cells * self.n_actions + actions)
        all_logits = self.logits(cells).view(-1, self.n_actions, self.n_cells)
        return all_logits[torch.arange(len(cells)), actions]

    def log_probs(self, cells: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log P(·|s, a): ``[B, n_cells]``, floored."""
        return torch.log_softmax(self._block_logits(cells, actions), -1).clamp(min=self.log_floor)

    def log_mass(self, cell: int, action: int, next_cells: list[int]) -> float:
        """log Σ_{s' in next_cells} P(s'|s, a) of one pair (Eq. 10's log m(s, a))."""
        seen = torch.tensor([next_cells])
        return float(self.log_masses(torch.tensor([cell]), torch.tensor([action]), seen)[0])

    def log_masses(self, cells: torch.Tensor, actions: torch.Tensor, seen: torch.Tensor) -> torch.Tensor:
        """log Σ_{s' in seen[i]} P(s'|s_i, a_i) for a batch of pairs: ``[B]``; ``seen`` is ``[B, k]``
        next cells, −1 padded (Eq. 10's log m(s, a))."""
        if not self.features.one_hot:
            logits = self._block_logits(cells, actions)
            on_seen = logits.gather(1, seen.clamp(min=0)).masked_fill(seen < 0, -torch.inf)
            return torch.logsumexp(on_seen, 1) - torch.logsumexp(logits, 1)
        # One-hot: the pairs' rows read in numpy (a few pairs a step: cheaper than as tensors).
        logits = self.logits.rows.view(-1, self.n_cells).numpy()[(cells * self.n_actions + actions).numpy()]
        seen_np = seen.numpy()
        on_seen = np.where(seen_np >= 0, np.take_along_axis(logits, np.maximum(seen_np, 0), 1), -np.inf)
        return torch.from_numpy(_logsumexp(on_seen) - _logsumexp(logits))

    def log_prob(self, cells: torch.Tensor, actions: torch.Tensor, next_cells: torch.Tensor) -> torch.Tensor:
        """log P(s'|s, a): ``[B]``, floored."""
        return self.log_probs(cells, actions).gather(1, next_cells[:, None])[:, 0]

    def probs(self, cells: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """P(·|s, a) for a batch of pairs: ``[B, n_cells]`` (the rows of :meth:`probs_all_actions` at those actions)."""
        return torch.softmax(self._block_logits(cells, actions), -1)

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

    def learn(self, cells: torch.Tensor, actions: torch.Tensor, next_cells: torch.Tensor) -> torch.Tensor:
        """One SGD step on the minibatch's negative log-likelihood. Returns each sample's
        log P(s'|s, a) before the step, floored (``[B]``; the loss is minus its mean).

        The gradient of −log softmax(z)[s'] w.r.t. the block's logits z is softmax(z) − e_{s'}.
        It is averaged per (feature, action), as :meth:`FeatureLinear.sgd_step` does per feature.

        With one-hot features the step is taken on the support alone: off the support the gradient
        is the same softmax share P_other at every cell, so the step there lowers every off-support
        logit by η P_other; adding η P_other to the whole block instead (softmax does not change when
        a constant is added to all its logits) leaves those logits where they are and moves each
        support logit by −η (P(k) − f(k)) + η P_other, f(k) the share of the pair's samples that went
        to k. P after the step is the dense step's, and the cost is the support's, not n_cells.
        """
        if self.logits.features.one_hot:
            return self._learn_on_support(cells, actions, next_cells)
        grad = torch.softmax(self._block_logits(cells, actions), -1)  # becomes softmax(z) − e_{s'} below
        target = next_cells[:, None]
        log_likelihood = grad.gather(1, target)[:, 0].log().clamp(min=self.log_floor)
        grad.scatter_add_(1, target, torch.full(target.shape, -1.0))
        blocks = self.logits.rows.view(-1, self.n_actions, self.n_cells)
        phi = self.features.encode(cells)
        for a in torch.unique(actions).tolist():
            mask = actions == a
            phi_a = phi[mask]
            step = phi_a.t() @ grad[mask] / phi_a.sum(0).clamp(min=1.0)[:, None]
            blocks[:, a, :] -= self.lr * step
        return log_likelihood

    def _learn_on_support(self, cells: torch.Tensor, actions: torch.Tensor, next_cells: torch.Tensor) -> torch.Tensor:
        pair = (cells * self.n_actions + actions).numpy()
        next_np = next_cells.numpy()
        self._add_support(pair, next_np)  # first: each sample's next cell is then on its pair's support
        pairs, sample_pair, per_pair = np.unique(pair, return_inverse=True, return_counts=True)
        index, on_support, p, per_other, off_support = self._on_support(pairs)
        slot = (self._support[pairs[sample_pair], : index.shape[1]] == next_np[:, None]).argmax(1)
        log_likelihood = np.maximum(np.log(p[sample_pair, slot]), self.log_floor)
        share = np.zeros_like(p)  # f(k): the share of the pair's samples that went to k
        np.add.at(share, (sample_pair, slot), (1.0 / per_pair[sample_pair]).astype(p.dtype))
        shift = np.where(off_support > 0, per_other, 0.0).astype(p.dtype)  # no off-support cell: the plain step
        step = self.lr * (share - p + shift[:, None])
        rows = self.logits.rows.view(-1, self.n_cells).numpy()
        where = np.broadcast_to(pairs[:, None], index.shape)
        rows[where[on_support], index[on_support]] += step[on_support]  # distinct (pair, cell) entries
        return torch.from_numpy(log_likelihood.astype(np.float32))

    # What a checkpoint needs beyond the logits (nn.Module puts it in ``state_dict``).
    def get_extra_state(self) -> dict:
        return {"support": self.support.copy(), "support_size": self.support_size.copy()}

    def set_extra_state(self, state: dict) -> None:
        support, size = state["support"], state["support_size"]
        if self._owner is None:
            self._support, self._support_size = support.copy(), size.copy()
            return
        owner, rows = self._owner[0], self._pair_rows()
        if support.shape[1] > owner._support.shape[1]:  # a member's checkpoint with a wider support
            owner._support = np.pad(
                owner._support, ((0, 0), (0, support.shape[1] - owner._support.shape[1])), constant_values=-1
            )
        owner._support[rows] = -1
        owner._support[rows, : support.shape[1]] = support
        owner._support_size[rows] = size
