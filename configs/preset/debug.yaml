# @package _global_
# Shrinks every setting so the whole pipeline runs in seconds on a CPU (smoke tests, debugging).
# The model keeps its sizes (it works with model=oracle too); shrink them with model.det_size=...
collect:
  episodes: 3
  heldout_episodes: 2
  frames_per_batch: 200
  planner_episodes: 1     # planner rounds (CartPole's default: 3) collect one episode each
  planner_epochs: 2
train:
  epochs: 2
  updates_per_epoch: 2
  batch_size: 4
  seq_len: 8              # short enough for CartPole's shortest random episodes
diagnose:
  max_horizon: 5
  stride: 20
logger:
  backend: csv
progress: false
planner:                  # settings every planner has (CEM's elites follow: 10% of N)
  horizon: 3
  num_candidates: 16
value:
  updates: 3
  horizon: 3
  batch_size: 8
  hidden_size: 16
eval:
  episodes: 2
  every: 2000              # schedule=online: one evaluation inside the loop
schedule:                 # schedule=online (env=dmc's default): a seed episode and two or three short iterations
  seed_episodes: 1
  heldout_episodes: 2
  env_steps: 3000         # DeepMind Control: 3 episodes of 1,000 env steps
  train_ratio: 0.05
  value_ratio: 0.05
