import torch

# The models are small: one intra-op thread is faster than two, and matches hel-train's default.
torch.set_num_threads(1)
