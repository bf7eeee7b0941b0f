# The small sanity domain: Sutton, Precup & Singh's four rooms, 104 cells.
env:
  id: hel_torch/FourRooms-v0
run:
  total_steps: 10000
  checkpoint_every: 2000
eval:
  every: 500
