# Household Pickup-and-Place world, 3x3 rooms of 20x20 cells (3610 cells), phase 1: exploration.
env:
  id: hel_torch/HouseholdExplore-20x20-v0
  slip: 0.2
agent: surprise_hel
model:
  features: onehot
  lr: 1.0
  batch_size: 32
planning:
  gamma: 0.99
  every: 200
  iterations: 15
replay:
  capacity: 200000
eval:
  every: 2000
run:
  total_steps: 100000
  checkpoint_every: 20000
