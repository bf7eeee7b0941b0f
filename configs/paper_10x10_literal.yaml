# The paper's experiment on household 10x10 with the literal reading of the method, as it stood before
# the readings that make it work (docs/results/README.md): Eq. 10 with Eq. 11's alpha (r_int stops falling once
# the model is right), the override measured by a replay sample's KL, options that act everywhere in I^o,
# trusting every pair of the model in the exploration plan and in the skills, option models learned by
# simulation in the learned model, skills that do not hope for the pairs never tried. docs/results/paper_10x10_literal/ holds its results.
#   hel-sweep --config configs/paper_10x10_literal.yaml
sweep:
  explorers: [surprise_hel, surprise, ex2, count, random]
  domains: [hel_torch/HouseholdExplore-10x10-v0]
  seeds: 100
  workers: 2
  batch: 25          # runs of one explorer stepping together as one population (the batched engine)
  out_dir: runs/paper_10x10_literal
train:
  env:
    slip: 0.2
  intrinsic:
    rule: paper
  planning:
    trust_visits: 0.0
  options:
    every: 1000
    area_measure: kl
    stop_where_lost: false
    trust_visits: 0.0
    model_learning: simulated
    known_below: 0.0
    untried_hope: 0.0
  eval:
    every: 1000
    image_every: 20000
  run:
    total_steps: 20000
    checkpoint_every: 10000
