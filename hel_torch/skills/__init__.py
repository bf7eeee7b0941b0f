"""The skills: options (subgoals, initiation sets, intra-option policies, termination, the
call-and-return execution stack) and their universal models U^o, P^o (Eqs. 19–20).

Imports :mod:`hel_torch.learning`, :mod:`hel_torch.envs` and the run config; never the explorers,
planning or experiments.
"""
