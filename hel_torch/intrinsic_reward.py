"""The surprise-based intrinsic reward r_int(s, a) (paper §4.1, Eqs. 9–11; SPEC item 3).

r_int starts at ``initial`` (1) for every pair. After each visit of (s, a) it becomes

    r_int(s, a) + α · log m(s, a),      m(s, a) = Σ_{s' seen from (s, a)} P(s'|s, a)      (Eq. 10)

where the sum runs over the distinct next states observed so far from (s, a): the sample form of
Eq. 9's Σ over s' ~ Q. m ≤ 1, so r_int never rises, and m → 1 as P → Q, so it stops falling once
the model knows the pair.

α (Eq. 11, garbled in the source; our reading, with named constants):

* ``r_int > threshold`` (0.1): α = ``alpha`` (0.05), but never so large that the step ends
  below ``shrink · threshold``;
* otherwise: α = min(``alpha``, ``shrink · r_int / (−log m)``), so one step removes at most the
  fraction ``shrink`` (0.5) of what is left: r_int stays in (0, previous r_int].

r_int is an ``nn.Linear`` of φ(s) (one output per action, bias = ``initial``). The change at
(s, a) is applied along φ(s), scaled by 1/‖φ(s)‖² so that r_int(s, a) itself moves by exactly the
computed step; with one-hot features this is the tabular rule. With compact features other
states sharing features move too (only downwards); readings are clipped to [``floor``, initial].
"""

from __future__ import annotations

import torch
from torch import nn

from hel_torch.features import FeatureLinear, Features


def alpha_rule(r_int: float, log_m: float, alpha: float, threshold: float, shrink: float) -> float:
    """The step size α of Eq. 11 (our reading, see the module docstring). ``log_m`` ≤ 0."""
    drop = -log_m
    if drop <= 0.0:
        return alpha
    if r_int > threshold:
        return min(alpha, (r_int - shrink * threshold) / drop)
    return min(alpha, shrink * r_int / drop)


class IntrinsicReward(nn.Module):
    def __init__(
        self,
        features: Features,
        n_actions: int,
        initial: float = 1.0,
        alpha: float = 0.05,
        threshold: float = 0.1,
        shrink: float = 0.5,
        floor: float = 1e-6,
    ):
        super().__init__()
        self.features = features
        self.initial, self.alpha, self.threshold, self.shrink, self.floor = initial, alpha, threshold, shrink, floor
        self.table = FeatureLinear(features, n_actions, bias=True, init=initial)

    def forward(self, cells: torch.Tensor) -> torch.Tensor:
        """r_int(s, ·) for a batch of cells: ``[B, n_actions]``."""
        return self.table(cells).clamp(self.floor, self.initial)

    def update(self, cell: int, action: int, log_m: float) -> tuple[float, float]:
        """Apply Eq. 10 at (s, a); returns (new r_int(s, a), α used)."""
        log_m = min(log_m, 0.0)  # m ≤ 1 in exact arithmetic; rounding must not raise the reward
        cells = torch.tensor([cell])
        r = float(self(cells)[0, action])
        a = alpha_rule(r, log_m, self.alpha, self.threshold, self.shrink)
        step = a * log_m
        if step and self.features.one_hot:
            self.table.rows[cell, action] += step  # φ(s) = e_s: the tabular rule
        elif step:
            phi = self.features.encode(cells)[0]
            self.table.rows[:, action] += step * phi / phi.dot(phi)
        return min(r, max(r + step, self.floor)), a
