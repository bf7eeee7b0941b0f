"""Planning a task with a generative model: UCT (MCTS), flat or over options, and its config.

Imports :mod:`hel_torch.skills`, :mod:`hel_torch.envs` and :mod:`hel_torch.configtools`; never the
explorers or experiments.
"""
