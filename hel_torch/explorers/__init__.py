"""The exploring agent (model learning, exploration rewards, options, exploration values), the
population of runs it belongs to (the engine: B runs of one explorer learning as one batched
computation), and its explorers: Surprise-HEL, its ablations, the baselines and their bonuses (count, EX2), the oracle.

Imports :mod:`hel_torch.skills`, :mod:`hel_torch.learning`, :mod:`hel_torch.envs` and the run
config; never planning or experiments.
"""
