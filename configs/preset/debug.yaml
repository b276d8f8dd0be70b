# @package _global_
# Shrinks every setting so the whole pipeline runs in seconds on a CPU (smoke tests, debugging).
collect:
  episodes: 3
  heldout_episodes: 2
  frames_per_batch: 200
train:
  epochs: 2
  updates_per_epoch: 2
  batch_size: 4
  seq_len: 20
diagnose:
  max_horizon: 5
  stride: 20
model:
  det_size: 16
  num_categoricals: 4
  num_classes: 4
  hidden_size: 16
logger:
  backend: csv
progress: false
