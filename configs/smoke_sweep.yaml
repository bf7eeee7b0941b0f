# A tiny sweep: every explorer (and the oracle), two seeds, FourRooms, 600 steps each (about a minute on 2 cores).
#   hel-sweep --config configs/smoke_sweep.yaml
sweep:
  explorers: [surprise_hel, surprise_options, surprise, count_hel, count, ex2, random, oracle]
  domains: [hel_torch/FourRooms-v0]
  seeds: 2
  workers: 2
  out_dir: runs/smoke_sweep
train:
  options:
    every: 200
  planning:
    every: 50
  eval:
    every: 200
    images: true
  run:
    total_steps: 600
    checkpoint_every: 300
