# Compound-error diagnostic of a saved model on saved episodes:
#   python scripts/diagnose.py checkpoint=outputs/<run>/checkpoint.pt max_horizon=15
defaults:
  - diagnose_schema      # typed settings (rssm_mpc/jobs/schema.py)
  - _self_

checkpoint: ???           # a run's checkpoint.pt, or the run directory holding it
data: auto                # auto: the held-out episodes saved beside it (<run>/data/heldout); or a dataset folder
max_horizon: 15           # longest open-loop rollout
warmup: 5                 # real steps filtered before the first start point
stride: 5                 # steps between start points within an episode
sample: true              # sample the prior (as the planner does) or take its mode
seed: 0
device: auto
threads: null             # torch CPU threads; null: torch's default (one per core)

hydra:
  # Nothing in the run directory before the job has checked it is its own: the job writes .hydra/ itself
  # (rssm_mpc.jobs.hydra_job: HydraJob.write_record).
  output_subdir: null
  run:
    dir: outputs/diagnose/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
