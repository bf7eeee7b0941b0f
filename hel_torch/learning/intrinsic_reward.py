"""The surprise-based intrinsic reward r_int(s, a) (paper §4.1, Eqs. 6, 9–11; SPEC item 3).

r_int starts at ``initial`` (1) for every pair and changes at each visit of (s, a), by one of the
readings below (``intrinsic.rule``; the default, ``expected``, is Eq. 6 estimated from the pair's
experience, the last one). The paper's Eqs. 9–11: after each visit of (s, a) r_int becomes

    r_int(s, a) + α · log m(s, a),      m(s, a) = Σ_{s' seen from (s, a)} P(s'|s, a)      (Eq. 10)

where the sum runs over the distinct next states observed so far from (s, a): the sample form of
Eq. 9's Σ over s' ~ Q. m ≤ 1, so r_int never rises, and m → 1 as P → Q, so it stops falling once
the model knows the pair.

α (Eq. 11, garbled in the source; our reading, with named constants):

* ``r_int > threshold`` (0.1): α = ``alpha`` (0.05), but never so large that the step ends
  below ``shrink · threshold``;
* otherwise: α = min(``alpha``, ``shrink · r_int / (−log m)``), so one step removes at most the
  fraction ``shrink`` (0.5) of what is left: r_int stays in (0, previous r_int].

The readings (``intrinsic.rule``):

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
  surprised (log m < 0), and never below ``floor``. δ = 0 is the paper's rule;
* ``root``: the same step with the share the k-th visit removes set by the rate at which a
  pair's model converges instead of a constant: the error of an estimate from k samples falls as
  1/√k, so

      r_int(s, a) ← √(k / (k + 1)) · [r_int(s, a) + α · log m(s, a)]      (Eqs. 10–11, root)

  and after k visits of a pair whose model is right r_int is initial / √(k + 1): it falls as the
  model's expected error does, not geometrically (after 10 visits 0.30 of ``initial``, against
  0.5¹⁰ ≈ 0.001 with δ = 0.5), so a pair tried a few times still pays more than one tried often
  once the first visits are over;
* ``expected``: Eq. 6 itself, estimated from the pair's own experience instead of approximated
  by Eqs. 9–11. Eq. 6's r_int is the surprise KL(Q‖P) of the pair; what its k visits leave of
  it is the error of the best model the data allow, whose expectation for a maximum-likelihood
  estimate over K outcomes is (K − 1) / (2k) (2k·KL → χ² with K − 1 degrees of freedom). K is
  estimated (``intrinsic.support``, default ``capped``, session 21) by the distinct next states
  seen, k̂, plus one for an outcome not seen yet, but never more than the most distinct next states
  any pair of the run has shown, K_run (a pair that has shown as many as any pair ever has is not
  paid for one more it cannot have):

      r_int(s, a) = min(initial, min(k̂(s, a), K_run − 1) / (2 k(s, a)))      (Eq. 6, expected)

  (so until some pair of the run has shown a second next state, K_run = 1, every tried pair is at
  ``floor``: the world looks deterministic and a pair seen once is known; when K_run grows every
  tried pair is set again)

  (paired against ``support=pair``, k̂ / (2k) uncapped, sessions 18–20: household 10x10, 100 seeds,
  level to 14k, −0.0055 nats at 20k; 20x20, 10 seeds, lower at every step from 5k, −0.095 at 7k;
  DeadEnds, 20 seeds, lower at every step. With ``support=pooled`` K is K_run for every pair:
  r_int = (K_run − 1) / (2k), which falls as 1/k everywhere;
  with ``intrinsic.prior_counts`` α > 0 the estimate is the posterior mean under a Dirichlet(α)
  prior over the K next states, whose expected KL is about (K − 1) / (2(k + αK)): lower after a
  few visits than the asymptotic form, whose first visit reads (K − 1)/2, as much as an untried pair)

  It falls as 1/k where the outcomes agree and stays higher where they differ (a slippery pair
  needs more samples for the same error); it is not monotone: an outcome seen for the first time
  after many visits raises it (the pair was less known than it looked). log m is not used;
* ``unseen``: Eq. 6 where the surprise of a pair comes from: late in a run almost all of the
  KL(Q‖P) left sits on next states the pair has never shown, where the model has next to no mass
  (household 10x10, Surprise-HEL at 20k steps: 94% of it on the 81% of pairs with such an outcome;
  a pair tried 5 times that showed one next state carries 1.69 nats, two 0.93, three 0.41). So
  r_int is the chance that the next visit shows one, under a uniform Dirichlet prior over the K
  next states a pair can have (Laplace's rule): with k̂ of them seen in k visits,

      r_int(s, a) = min(initial, (K − k̂(s, a)) / (k(s, a) + K))      (Eq. 6, unseen)

  K (``intrinsic.support``): ``pair``, k̂ + 1 (r_int = 1/(k + k̂ + 1)), ``pooled``, the most distinct
  next states any pair of the run has shown so far (the world's slip is the same everywhere; when it
  grows, every pair's r_int is set again), or ``capped``, the smaller of both. Unlike
  ``expected``, a pair that has shown more next states is worth less: it has fewer left to show;
* ``gain``: Eq. 6 as the information the next visit brings (issue 12's "information gain"):
  what it takes off the ``expected`` rule's surprise left, (K − 1)/(2k) − (K − 1)/(2(k + 1)),

      r_int(s, a) = min(initial, (K − 1) / (2k(k + 1)))      (Eq. 6, gain; K as for ``expected``)

  The planner sums the rewards of a route, so with ``expected`` one more visit is paid all the
  surprise left, with ``gain`` what it removes of it; it falls as 1/k², so the fewest-tried pairs
  weigh far more than a pair tried a few more times. (Session 22, household 10x10, 25 seeds paired
  against ``expected``: −0.09 nats at 7k, not clear of 0, +0.0075 [+0.0003, +0.0152] at 20k; with K
  pooled +0.10 at 10k, +0.0085 at 20k: both left off.)

``intrinsic.covered_rule``: the reading once the run has tried every pair of its world (until then,
the rule). ``same``: the rule throughout (sessions 4–22); ``unseen``: the ``unseen`` rule with K pooled over the run,
(K_run − k̂)/(k + K_run), at every pair from the visit that tries the last one. Late in a run a
pair's KL(Q‖P) is set by the next states it has not shown, hardly by its tries (household 10x10,
20k steps, 25 seeds: 1.62–1.83 nats for a pair that has shown one of its three next states,
from 3 to 9 tries; 0.97–0.90 with two, from 4 to 9; 0.91 down to 0.33 with all three), which
ranks pairs the other way round from ``expected``'s k̂/(2k); until every pair is tried, that
ranking is what sends the robot on to untried ones (session 20). Measured and left off (session 22, household 10x10,
25 seeds paired against the default): +0.006 to +0.012 nats from 12k to 17k (clear of 0 at
12k–15k), as the seeds switch, and −0.004 [−0.011, +0.005] at 20k: the pairs that have shown all
three next states, at the floor after the switch, still had much to give of their first few tries.
``left``: Eq. 6 as the whole surprise a pair has left, in its two parts: the chance of a next state it has not
shown (``unseen``'s, K pooled) and the error of its estimate over the k̂ it has, whose expectation for the
maximum-likelihood estimate over k̂ outcomes is (k̂ − 1)/(2k) (``expected``'s form with K = k̂):

    r_int(s, a) = min(initial, (K_run − k̂)/(k + K_run) + (k̂ − 1)/(2k))      (Eq. 6, left; every pair tried)

so a pair that has shown one next state is paid for the ones it may still show, and one that has shown all of
them for its few tries (at k = 3 with K_run = 3 every k̂ reads 1/3; at k = 8, k̂ = 1 0.18, 2 0.15, 3 0.125).
``left`` is the default (session 23), with the plan's doubt of little-tried pairs ending at the same moment
(``planning.covered_doubt=false``): while the doubt stays, κ/(n + κ)·V_opt outweighs any r_int and the late steps
go by tries alone, so no reading of r_int mattered there (household 10x10, 25 seeds paired against ``same``:
``unseen`` +0.012 at 14k, ``left`` +0.011 at 15k, both −0.003/−0.004 at 20k and not clear; (K_run − 1)/(2k) and
1/√k at every pair level at every step). Without the doubt r_int decides, and the reading matters: ``left``
−0.0165 [−0.0226, −0.0103] nats at 20k, ``same`` +0.025 [+0.019, +0.030] (it pays least the pairs that carry most).

r_int is an ``nn.Linear`` of φ(s) (one output per action, bias = ``initial``). The change at
(s, a) is applied along φ(s), scaled by 1/‖φ(s)‖² so that r_int(s, a) itself moves by exactly the
computed step; with one-hot features this is the tabular rule. With compact features other
states sharing features move too (only downwards); readings are clipped to [``floor``, initial].
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from hel_torch.learning.features import FeatureLinear, Features, OneHotFeatures

RULES = ("paper", "visits", "root", "expected", "unseen", "gain")  # intrinsic.rule (module docstring)
COVERED_RULES = ("same", "unseen", "left")  # intrinsic.covered_rule (module docstring)


def alpha_rule(r_int: float, log_m: float, alpha: float, threshold: float, shrink: float) -> float:
    """The step size α of Eq. 11 (our reading, see the module docstring). ``log_m`` ≤ 0."""
    return float(alpha_rules(np.array([r_int]), np.array([log_m]), alpha, threshold, shrink)[0])


def alpha_rules(r_int: np.ndarray, log_m: np.ndarray, alpha: float, threshold: float, shrink: float) -> np.ndarray:
    """:func:`alpha_rule` for many pairs at once (float64 arrays)."""
    drop = -log_m
    safe = np.where(drop > 0.0, drop, 1.0)
    bound = np.where(r_int > threshold, (r_int - shrink * threshold) / safe, shrink * r_int / safe)
    return np.where(drop > 0.0, np.minimum(alpha, bound), alpha)


class IntrinsicReward(nn.Module):
    """r_int for one run, or (``members`` = B, one-hot features) for B runs as one table indexed
    by global cells b · n_cells + s (see :mod:`hel_torch.learning.transition_model`)."""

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
        members: int = 1,
        rule: str = "visits",
        support: str = "pair",
        prior_counts: float = 0.0,
        covered_rule: str = "same",
    ):
        super().__init__()
        if members > 1 and not features.one_hot:
            raise ValueError("an intrinsic reward of several members needs one-hot features (model.features=onehot)")
        self.features = features if members == 1 else OneHotFeatures(members * features.dim)
        self.n_actions = n_actions
        self.initial, self.alpha, self.threshold, self.shrink, self.floor = initial, alpha, threshold, shrink, floor
        if rule not in RULES:
            raise ValueError(f"intrinsic.rule must be one of {', '.join(RULES)}, got {rule!r}")
        self.rule = rule  # module docstring; ``paper`` is ``visits`` with δ = 0
        if support not in ("pair", "pooled", "capped"):
            raise ValueError(f"intrinsic.support must be pair, pooled or capped, got {support!r}")
        self.support = support  # K of the ``expected`` and ``unseen`` rules
        self.prior_counts = prior_counts  # α of the ``expected`` rule
        self.decay = decay if rule == "visits" else 0.0  # δ of the ``visits`` rule
        if covered_rule not in COVERED_RULES:
            raise ValueError(f"intrinsic.covered_rule must be one of {', '.join(COVERED_RULES)}, got {covered_rule!r}")
        # the reading once a run has tried every pair (module docstring), of the rules that set r_int from counts;
        # the stepping rules (paper, visits, root) keep their own fixed point throughout
        self.covered_rule = covered_rule if self.sets_values else "same"
        self.table = FeatureLinear(self.features, n_actions, bias=True, init=initial)

    def member(self, b: int, features: Features) -> IntrinsicReward:
        """Member b (``features``: its own φ) as an r_int of its own, sharing this table's storage."""
        if self.features is features:
            return self
        one = IntrinsicReward(features, self.n_actions, self.initial, self.alpha, self.threshold, self.shrink,
                              self.floor, self.decay, rule=self.rule, support=self.support,
                              prior_counts=self.prior_counts, covered_rule=self.covered_rule)  # fmt: skip
        n = features.dim
        one.table = FeatureLinear(
            features, self.n_actions, bias=True, init=self.initial, rows=self.table.rows[b * n : (b + 1) * n]
        )
        one.table.linear.bias = self.table.linear.bias
        return one

    def forward(self, cells: torch.Tensor) -> torch.Tensor:
        """r_int(s, ·) for a batch of cells: ``[B, n_actions]``."""
        return self.table(cells).clamp(self.floor, self.initial)

    def every_pair(self) -> torch.Tensor:
        """r_int(s, ·) of every state, ``[dim, n_actions]`` (the same numbers as ``self(arange)``,
        without the gather: what decisions read every step)."""
        if self.features.one_hot:
            return (self.table.rows + self.table.linear.bias).clamp(self.floor, self.initial)
        return self(torch.arange(len(self.features.table)))  # compact: φ of every cell

    @property
    def needs_masses(self) -> bool:
        """Whether the rule reads Eq. 10's log m (every rule but those that set r_int from counts)."""
        return not self.sets_values

    @property
    def pools_support(self) -> bool:
        """Whether the rule reads K pooled over the run (``intrinsic.support=pooled`` or ``capped``, or a
        ``covered_rule``): set anew when K grows."""
        return self.sets_values and (self.support in ("pooled", "capped") or self.covered_rule != "same")

    @property
    def sets_values(self) -> bool:
        """Whether the rule sets r_int from the pair's counts (``expected``, ``unseen``, ``gain``) instead of stepping
        it."""
        return self.rule in ("expected", "unseen", "gain")

    def update(
        self,
        cell: int,
        action: int,
        log_m: float = 0.0,
        visits: int | None = None,
        outcomes: int | None = None,
        most_outcomes: int | None = None,
        covered: bool = False,
    ) -> tuple[float, float]:
        """Apply the rule at (s, a) after a visit (``visits``: its k, this one included; ``outcomes``: the
        distinct next states seen from it, this one's included; ``most_outcomes``: the most any pair of its
        run has shown, with ``support=pooled`` or ``capped``; ``covered``: whether its run has tried every pair);
        returns (new r_int(s, a), α used)."""
        k = None if visits is None else np.array([visits])
        seen = None if outcomes is None else np.array([outcomes])
        most = None if most_outcomes is None else np.array([most_outcomes])
        new, alpha = self.update_many(
            np.array([cell]), np.array([action]), np.array([log_m]), k, seen, most, np.array([covered])
        )
        return float(new[0]), float(alpha[0])

    def update_many(
        self,
        cells: np.ndarray,
        actions: np.ndarray,
        log_m: np.ndarray,
        visits: np.ndarray | None = None,
        outcomes: np.ndarray | None = None,
        most_outcomes: np.ndarray | None = None,
        covered: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Apply the rule at each (s_i, a_i) (distinct pairs) after a visit; returns the new r_int and
        the α used (0 for the rules that set r_int from counts: ``expected``, ``unseen``, ``gain``), float64
        arrays. ``visits``: how often each pair has been visited, this visit included (k ≥ 1; ``root`` and
        those rules); ``outcomes``: the distinct next states seen from each, this visit's included (those
        rules); ``most_outcomes``: the most distinct next states any pair of each one's run has shown
        (``support=pooled`` or ``capped``, or a ``covered_rule``); ``covered``: whether each one's run has tried
        every pair (``covered_rule``: read there instead of the rule)."""
        if (self.rule == "root" or self.sets_values) and visits is None:
            raise ValueError(f"intrinsic.rule={self.rule} needs each pair's visit count")
        if self.sets_values and outcomes is None:
            raise ValueError(f"intrinsic.rule={self.rule} needs each pair's count of distinct next states")
        if self.pools_support and most_outcomes is None:
            raise ValueError(f"intrinsic.support={self.support} needs the most distinct next states of a pair")
        log_m = np.minimum(log_m, 0.0)  # m ≤ 1 in exact arithmetic; rounding must not raise the reward
        if self.features.one_hot:  # read and written in numpy: a few pairs a step
            rows, bias = self.table.rows.numpy(), self.table.linear.bias.detach().numpy()
            r = np.clip(rows[cells, actions] + bias[actions], self.floor, self.initial).astype(np.float64)
        else:  # compact: other cells' updates can leave the linear map outside [floor, initial] here
            raw = self.table(torch.from_numpy(cells))[torch.arange(len(cells)), torch.from_numpy(actions)].detach()
            r = raw.clamp(self.floor, self.initial).double().numpy()  # what the pair reads (forward)
            raw = raw.double().numpy()
        if self.sets_values:
            a = np.zeros(len(r))
            if self.support == "pair":
                k_support = outcomes + 1
            elif self.support == "pooled":
                k_support = np.maximum(most_outcomes, outcomes)
            else:  # capped: one more than the pair has shown, but no more than any pair has shown
                k_support = np.minimum(outcomes + 1, np.maximum(most_outcomes, outcomes))
            if self.rule == "expected":  # Eq. 6 from the pair's experience: (K − 1) / (2k), k̂ / (2k) with K = k̂ + 1
                estimate = visits if self.prior_counts == 0 else visits + self.prior_counts * k_support
                new = np.clip((k_support - 1) / (2.0 * estimate), self.floor, self.initial)
            elif self.rule == "gain":  # what the next visit takes off Eq. 6's expected KL: (K − 1) / (2k(k + 1))
                new = np.clip((k_support - 1) / (2.0 * visits * (visits + 1.0)), self.floor, self.initial)
            else:  # Eq. 6 as the chance of a next state never seen: (K − k̂) / (k + K)
                new = np.clip((k_support - outcomes) / (visits + k_support), self.floor, self.initial)
            if self.covered_rule != "same" and covered is not None and covered.any():
                # Every pair of the run tried: the chance of a next state never seen, K pooled over the run ...
                pooled = np.maximum(most_outcomes, outcomes)
                late = (pooled - outcomes) / (visits + pooled)
                if self.covered_rule == "left":  # ... plus the error left on the ones seen: (k̂ − 1) / (2k)
                    late = late + (outcomes - 1) / (2.0 * visits)
                new = np.where(covered, np.clip(late, self.floor, self.initial), new)
        else:  # Eq. 10, and for visits and root (1 − δ)(r + α log m)
            a = alpha_rules(r, log_m, self.alpha, self.threshold, self.shrink)
            decay = 1.0 - np.sqrt(visits / (visits + 1.0)) if self.rule == "root" else self.decay
            step = (1.0 - decay) * (r + a * log_m) - r
            new = np.minimum(r, np.maximum(r + step, self.floor))
        if self.features.one_hot and self.sets_values:  # φ(s) = e_s: the table holds the estimate
            rows[cells, actions] = (new - bias[actions]).astype(np.float32)
        elif self.features.one_hot:
            # φ(s) = e_s: stepped, not set (distinct pairs). The table stores r_int − bias in float32: a value set
            # to floor − 1 reads back 1.3% above the floor, while a step past it reads exactly the floor (clamped).
            rows[cells, actions] += step.astype(np.float32)
        else:  # along φ(s), scaled so that the map at (s, a) itself moves to the new value
            for cell, action, change in zip(cells.tolist(), actions.tolist(), (new - raw).tolist()):
                if change:
                    phi = self.features.encode(torch.tensor([cell]))[0]
                    self.table.rows[:, action] += change * phi / phi.dot(phi)
        return new, a
