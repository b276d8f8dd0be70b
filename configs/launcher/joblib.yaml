# @package _global_
# Cells in parallel on this machine: one worker process per CPU core, each job with one torch
# thread (two multi-threaded torch processes on the same cores slow each other down).
defaults:
  - override /hydra/launcher: joblib
threads: 1
hydra:
  launcher:
    n_jobs: -1            # jobs at once; -1: one per CPU core
