# Compound-error stability of world models trained on different envs, checked against planning at several horizons:
#   python scripts/compare_stability.py +runs.pendulum=outputs/<pendulum run> +runs.cartpole=outputs/<cartpole run> \
#       +sweeps.pendulum=<sweep dir> +sweeps.cartpole=<sweep dir>
# A sweep dir is a scripts/sweep_planner.py multirun over planner.horizon on that run's checkpoint; several
# (+sweeps.pendulum=[<dir>,<dir>]) are pooled, e.g. a grid extended to longer horizons by a second sweep.
runs: {}                  # label -> a training run directory (its results.json profile) or a diagnosis.json (scripts/diagnose.py)
sweeps: {}                # label -> a sweep_planner directory, or a list of them: mean return per planning horizon (optional)
num_candidates: null      # keep only the sweep cells planned with this many candidates (null: the most at each horizon)
tolerance: 0.1            # a horizon is tolerated while its return stays within this share of the random-to-best range

hydra:
  # Nothing in the run directory before the job has checked it is its own: the job writes .hydra/ itself
  # (rssm_mpc.jobs.hydra_job: HydraJob.write_record).
  output_subdir: null
  run:
    dir: outputs/compare_stability/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
