"""What is measured (paper §5.2; SPEC "What is measured").

On a fixed evaluation set D of (s, a, s') drawn from the true dynamics, ``samples_per_pair``
draws for every state–action pair with a fixed seed:

* model loss ℓ(P; D) = −(1/|D|) Σ log P(s'|s, a),
* model accuracy P̄(D) = (1/|D|) Σ P(s'|s, a),
* exact mean KL(Q‖P) over all state–action pairs, from the world's true Q,
* and (one-hot models) the part of it carried by next states the pair has never shown, those off the
  model's support (``kl_unseen``): the model has next to no mass there, so late in a run most of the
  KL sits on them (household 10x10 at 20k steps: about 1.00 of 1.08 nats, session 24). The rest, on the
  next states seen, may be negative (a seen one predicted above its Q), so ``kl_unseen`` can exceed ``kl``.

The set depends only on the world and the seed, so every run and every explorer is measured on
the same D.
"""

from __future__ import annotations

import numpy as np
import torch

from hel_torch.envs.world import N_ACTIONS, World
from hel_torch.learning.transition_model import TransitionModel


class ModelEvaluator:
    def __init__(self, world: World, samples_per_pair: int = 4, seed: int = 12345, chunk: int = 256):
        self.world = world
        n = world.n_cells
        rng = np.random.default_rng(seed)
        cells = np.repeat(np.arange(n), N_ACTIONS * samples_per_pair)
        actions = np.tile(np.repeat(np.arange(N_ACTIONS), samples_per_pair), n)
        self.samples_per_pair = samples_per_pair
        self.eval_next = torch.from_numpy(world.step_cells(cells, actions, rng).reshape(n, N_ACTIONS, -1))
        next_cells, probs = world.true_transitions()
        self.q_next = torch.from_numpy(next_cells)
        self.q_probs = torch.from_numpy(probs)
        self.q_log = torch.where(self.q_probs > 0, self.q_probs.log(), torch.zeros(()))
        self.chunk = chunk
        # The accuracy of the true model on D: what no learner can beat on average (Σ Q² per pair, up to
        # D's sampling). Accuracy rewards over-confidence (always predicting the likeliest outcome scores
        # more), so explorers are ranked by the exact KL too.
        q_at_eval = (self.q_probs[:, :, None, :] * (self.q_next[:, :, None, :] == self.eval_next[..., None])).sum(-1)
        self.accuracy_ceiling = float(q_at_eval.double().mean())

    @torch.no_grad()
    def __call__(self, model: TransitionModel) -> dict[str, float]:
        n = self.world.n_cells
        log_lik = 0.0
        lik = 0.0
        kl = 0.0
        kl_unseen = 0.0
        # Whether each true next state was ever a pair's training target (the one-hot model's support).
        seen = self._seen_outcomes(model) if model.features.one_hot else None
        for cells, log_p, terms in self._chunks(model):
            at_eval = log_p.gather(2, self.eval_next[cells])
            log_lik += float(at_eval.sum())
            lik += float(at_eval.exp().sum())
            kl += float(terms.sum())
            if seen is not None:
                kl_unseen += float(terms[~seen[cells]].sum())
        size = n * N_ACTIONS * self.samples_per_pair
        metrics = {
            "loss": -log_lik / size,
            "accuracy": lik / size,
            "kl": kl / (n * N_ACTIONS),
            "accuracy_ceiling": self.accuracy_ceiling,
        }
        if seen is not None:
            metrics["kl_unseen"] = kl_unseen / (n * N_ACTIONS)
        return metrics

    def _chunks(self, model: TransitionModel):
        """The cells a chunk at a time, with log P(·|s, a) there ``[c, A, n]`` and each true next state's share
        of KL(Q‖P) ``[c, A, 3]``."""
        n = self.world.n_cells
        for start in range(0, n, self.chunk):
            cells = torch.arange(start, min(start + self.chunk, n))
            log_p = model.log_probs_all_actions(cells).double()
            yield cells, log_p, self.q_probs[cells] * (self.q_log[cells] - log_p.gather(2, self.q_next[cells]))

    @torch.no_grad()
    def pair_kl(self, model: TransitionModel) -> tuple[np.ndarray, np.ndarray | None]:
        """KL(Q‖P) of every pair, ``[n, A]``, and (one-hot models) whether each pair has shown every next state
        it can have (none of its KL on next states off the support), else None."""
        kl = torch.cat([terms.sum(-1) for _, _, terms in self._chunks(model)]).numpy()
        if not model.features.one_hot:
            return kl, None
        return kl, (self._seen_outcomes(model) | (self.q_probs == 0)).all(-1).numpy()

    def _seen_outcomes(self, model: TransitionModel) -> torch.Tensor:
        """``[n, A, 3]``: whether each true next state of each pair is on the model's support."""
        support = torch.from_numpy(model.support).view(self.world.n_cells, N_ACTIONS, -1)  # −1 padded
        return (self.q_next[..., None] == support[:, :, None, :]).any(-1)
