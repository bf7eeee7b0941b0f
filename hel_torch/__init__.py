"""hel_torch: surprise-based hierarchical exploration for model and skill learning (Surprise-HEL).

Importing the package registers its gymnasium environments (see :data:`hel_torch.envs.ENV_IDS`).
"""

from hel_torch import envs

__version__ = "0.1.0"
__all__ = ["envs", "__version__"]
