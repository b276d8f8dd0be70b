# @package _global_
# Cells as Slurm jobs (one job array). Set the partition (and account, qos, ...) for your cluster:
#   python scripts/sweep_planner.py checkpoint=<run> launcher=submitit_slurm hydra.launcher.partition=cpu
defaults:
  - override /hydra/launcher: submitit_slurm
resume: auto              # a preempted cell is requeued (submitit) and continues where it stopped
threads: 2                # torch threads per job: keep equal to hydra.launcher.cpus_per_task
hydra:
  launcher:
    partition: null       # your cluster's partition
    cpus_per_task: 2      # cores per job (and threads=2 above)
    mem_gb: 8
    timeout_min: 120
    gpus_per_node: null   # e.g. 1, with device=auto, to plan on GPUs
    array_parallelism: 64 # most jobs running at once
