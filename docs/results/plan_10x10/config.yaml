task:
  map_file: household_10x10
  slip: 0.2
  object_at: g5
  destination: g9
  max_steps: 400
  step_reward: -1.0
  pickup_reward: 10.0
  place_reward: 10.0
mcts:
  exploration: 0.5
  gamma: 0.99
  max_depth: 400
  rollout: option_models
  primitives: where_no_option
  backup: auto
  rollout_steps: 400
experiment:
  planners: both
  min_log2_simulations: 0
  max_log2_simulations: 10
  runs: 20
  seed: 0
  confidence: 0.95
  bootstrap_resamples: 2000
  optimal_tolerance: 2.0
  options_run: /work/main/runs/plan_options/HouseholdExplore-10x10-v0__surprise_hel__0__1797528784
  out_dir: /work/main/runs/plan_s11
  progress: false
