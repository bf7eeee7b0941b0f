# Household Pickup-and-Place world, 3x3 rooms of 10x10 cells (910 cells), phase 1: exploration.
env:
  id: hel_torch/HouseholdExplore-10x10-v0
  slip: 0.2
agent: surprise_hel
model:
  features: onehot
  lr: 1.0
  batch_size: 32
planning:
  gamma: 0.99
  every: 100
  iterations: 15
replay:
  capacity: 100000
eval:
  every: 1000
run:
  total_steps: 50000
  checkpoint_every: 10000
