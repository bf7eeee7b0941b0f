# A few seconds on FourRooms: what the tests and CI run.
env:
  id: hel_torch/FourRooms-v0
planning:
  every: 50
  iterations: 20
eval:
  every: 200
  samples_per_pair: 2
run:
  total_steps: 600
  checkpoint_every: 200
