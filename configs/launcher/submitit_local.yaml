# @package _global_
# Cells as local subprocesses through submitit: the Slurm launcher's code path, without a cluster.
# submitit starts every cell at once; keep local sweeps small or use launcher=joblib.
defaults:
  - override /hydra/launcher: submitit_local
threads: 1
hydra:
  launcher:
    cpus_per_task: 1
    timeout_min: 60
