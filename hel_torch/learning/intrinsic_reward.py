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

``rule`` says which reading applies (``intrinsic.rule``):

* ``paper``: Eq. 10 with Eq. 11's α, as above, to the letter. Its fixed point is wrong for
  exploration: once m(s, a) → 1 the step vanishes, so a known pair keeps what is left of r_int
  forever and keeps paying r/(1 − γ) (a self-loop on a corner that the robot takes hundreds of
  times while three actions next to it are never tried);
* ``visits``: Eq. 6's intent, "the intrinsic reward in unfamiliar regions will be higher than
  in familiar ones ... after full exploration it will decrease to zero", by applying the step
  size to r_int itself at every visit as well:

      r_int(s, a) ← (1 − δ) · [r_int(s, a) + α · log m(s, a)],      δ = ``decay``     (Eqs. 10–11, visits)

  with α still from Eq. 11. After n visits of a pair whose model is right (m = 1) r_int is
  (1 − δ)ⁿ: it keeps falling where the model is right, it falls faster where the model was
  surprised (log m < 0), and never below ``floor``. δ = 0 is the paper's rule.

r_int is an ``nn.Linear`` of φ(s) (one output per action, bias = ``initial``). The change at
(s, a) is applied along φ(s), scaled by 1/‖φ(s)‖² so that r_int(s, a) itself moves by exactly the
computed step; with one-hot features this is the tabular rule. With compact features other
states sharing features move too (only downwards); readings are clipped to [``floor``, initial].
"""

from __future__ import annotations

import torch
from torch import nn

from hel_torch.learning.features import FeatureLinear, Features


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
        decay: float = 0.0,
    ):
        super().__init__()
        self.features = features
        self.initial, self.alpha, self.threshold, self.shrink, self.floor = initial, alpha, threshold, shrink, floor
        self.decay = decay  # δ of the ``visits`` rule; 0 is the paper's rule (module docstring)
        self.table = FeatureLinear(features, n_actions, bias=True, init=initial)

    def forward(self, cells: torch.Tensor) -> torch.Tensor:
        """r_int(s, ·) for a batch of cells: ``[B, n_actions]``."""
        return self.table(cells).clamp(self.floor, self.initial)

    def update(self, cell: int, action: int, log_m: float) -> tuple[float, float]:
        """Apply the rule at (s, a) after a visit; returns (new r_int(s, a), α used)."""
        log_m = min(log_m, 0.0)  # m ≤ 1 in exact arithmetic; rounding must not raise the reward
        cells = torch.tensor([cell])
        r = float(self(cells)[0, action])
        a = alpha_rule(r, log_m, self.alpha, self.threshold, self.shrink)
        step = a * log_m  # Eq. 10
        step -= self.decay * (r + step)  # the visits rule: (1 − δ)(r + α log m) − r in all
        if step and self.features.one_hot:
            self.table.rows[cell, action] += step  # φ(s) = e_s: the tabular rule
        elif step:
            phi = self.features.encode(cells)[0]
            self.table.rows[:, action] += step * phi / phi.dot(phi)
        return min(r, max(r + step, self.floor)), a
