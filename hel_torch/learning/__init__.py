"""What learns from transitions: features φ(s), the replay buffer, the transition model P, the
intrinsic reward r_int (Eqs. 9–11), the value functions θ and the evaluation against the true Q.

Imports only :mod:`hel_torch.envs` (and torch, numpy): never the skills, explorers, planning or experiments.
"""
