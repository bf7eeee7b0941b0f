# The paper's experiment (§5.2, Fig. 4, Table 1) on household 20x20 (3,610 cells):
# Surprise-HEL, its ablations, the baselines and the oracle (the limit) x 100 seeds, 40,000 steps each, the same shared settings for every explorer.
#   hel-sweep --config configs/paper_20x20.yaml
#   hel-report runs/paper_20x20 --out docs/results/paper_20x20
sweep:
  explorers: [surprise_hel, surprise_options, surprise, count_hel, count, ex2, random, oracle]
  domains: [hel_torch/HouseholdExplore-20x20-v0]
  seeds: 100
  workers: 2
  batch: 10          # runs of one explorer stepping together as one population (the batched engine)
  out_dir: runs/paper_20x20
train:
  env:
    slip: 0.2
  model:
    features: onehot
  planning:
    gamma: 0.99
    every: 100
  options:
    every: 1000
  eval:
    every: 1000
    image_every: 40000   # map pictures at the end only (they cost about a quarter of a run's time)
  run:
    total_steps: 40000
    checkpoint_every: 20000
    keep_checkpoint: false   # about 375 MB a run: a finished run keeps its events and final_metrics.json only
