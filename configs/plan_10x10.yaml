# Phase 2 (paper §5.3.2, Figure 5): option-based hierarchical MCTS vs flat MCTS on the 10x10 house.
# hel-plan --config configs/plan_10x10.yaml --options runs/<a surprise_hel hel-train run>
# The paper plots budgets up to 2^18 simulations per decision, 100 runs a point; flat MCTS that never
# finishes plans 400 decisions an episode, so on one core budget 2^k costs about 2^k x 40 ms a flat episode.
# For 20x20: task.map_file=household_20x20 (and options from a 20x20 run).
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
  rollout: option_models      # leaves valued by the options' learned models (uniform: the paper's random rollouts)
  backup: auto                # max (Bellman) with model-valued leaves, mean with rollouts
  primitives: where_no_option # the option-based planner's primitives: only where no option may start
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
  out_dir: runs/plan
