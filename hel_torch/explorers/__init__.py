"""The exploring agent and the explorers that drive it:

* :mod:`~hel_torch.explorers.agent`: one run's agent (model learning, exploration rewards, options,
  exploration values) and the exploration plan's Q_int;
* :mod:`~hel_torch.explorers.population`: the engine, B runs of one explorer learning as one batched
  computation (a run on its own is a population of one);
* :mod:`~hel_torch.explorers.explorer`: what each explorer decides: Surprise-HEL, its ablations, the
  baselines, the oracle; :mod:`~hel_torch.explorers.bonuses`: the baselines' bonuses (count, EX2).

Imports :mod:`hel_torch.skills`, :mod:`hel_torch.learning`, :mod:`hel_torch.envs` and the run
config; never planning or experiments.
"""
