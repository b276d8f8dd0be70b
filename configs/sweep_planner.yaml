# The planner sensitivity lab: one trained world model, a grid of planner settings, one report.
#   python scripts/sweep_planner.py checkpoint=outputs/<run>                    # N x H grid (16 cells)
#   python scripts/sweep_planner.py checkpoint=outputs/<run> launcher=joblib    # the cells in parallel
#   python scripts/sweep_planner.py checkpoint=outputs/<run> grid=iterations    # iterations vs random shooting
#   python scripts/sweep_planner.py checkpoint=outputs/<run> planner=cem planner.terminal_value=false  # recipe's CEM
#   python scripts/sweep_planner.py checkpoint=outputs/<run> planner.horizon=2,5 planner.num_candidates=50,200
# Every run is a Hydra multirun (hydra.mode below), one job per cell. The grid is hydra.sweeper.params,
# from the grid group; a setting swept on the command line (commas) replaces the grid's values for it.
# Each cell plans with the run's own planner settings (its checkpoint's: planner, horizon, candidates, iterations,
# dtype, terminal value, policy prior, ...), or with planner=<name> on the command line that group's defaults; the
# grid's grid_planner settings on top, then the cell's planner.<setting>= values; the cell prints which.
# Every cell is checked, with the planner it will plan with, before the first one runs. At the end, lab.csv,
# lab.json and lab.png are written into the sweep directory (rssm_mpc.jobs.lab.LabReport).
defaults:
  - lab_schema         # typed settings (rssm_mpc/jobs/schema.py): wrong types and unknown keys fail at composition
  - planner: cem          # the group planner.<setting>= overrides compose on; planned with only where the checkpoint
                          # records no planner of its run, or with planner=cem
  - _self_
  - grid: sensitivity     # sensitivity (N x H) | iterations (iterations, random shooting) | compute | none
  - launcher: basic       # basic (one cell at a time) | joblib (parallel here) | submitit_local | submitit_slurm
  - override hydra/sweeper: checked

checkpoint: ???           # a training run's checkpoint.pt, or the run directory holding it
value_checkpoint: auto    # auto: the value.pt beside the checkpoint, if any (used where a cell plans with the terminal
                          # value or its actor's proposals)
seed: 0                   # seeds torch in every cell
device: auto              # auto | cpu | cuda | cuda:N
threads: null             # torch CPU threads per cell; the parallel launchers set 1
resume: null              # auto: skip a job whose results already exist (a rerun of a sweep finishes its missing cells)

grid_planner: {}          # planner settings the grid fixes for every cell (configs/grid/*.yaml): over the cell's
                          # planner, under its planner.<setting>= values
elite_fraction: 0.1       # elites per candidate where planner.top_k is null (the N x H grid; the recipe's 50 of 500)
timing_steps: 10          # planning steps timed on their own (one episode, batch 1): the per-step wall time

eval:
  episodes: 10            # seeded episodes per cell (the recipe's 10), stepped as one batch
  first_seed: 1000        # episode i starts from seed first_seed + i: the same starts in every cell
  random_baseline: false  # the report evaluates the random policy once, for all cells

# agent.* and constraint.*: as in configs/config.yaml (the safe agent, safety limits), for every cell; their
# defaults are the plain MPC agent and no limit.

diagnose:                 # compound error at each cell's horizon, for the report
  profile: auto           # auto: the training run's saved profile, recomputed only if a cell plans further
  warmup: 5               # used when recomputing, as in training
  stride: 5

logger:
  backend: wandb          # wandb | csv | none: one run per cell, with its settings as hyper-parameters
  mode: offline           # offline (no network, no account; `wandb sync` later) | online | disabled
  project: rssm_mpc
  group: null             # null: the sweep's name (its directory), so each sweep's runs are grouped

hydra:
  # Nothing in the run directory before the job has checked it is its own: the job writes .hydra/ itself
  # (rssm_mpc.jobs.hydra_job: HydraJob.write_record).
  output_subdir: null
  mode: MULTIRUN
  sweeper:
    check: rssm_mpc.jobs.checks.check_lab_cell
  callbacks:
    lab_report:
      _target_: rssm_mpc.jobs.lab.LabReport
  sweep:
    dir: multirun/sweep_planner/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [checkpoint, value_checkpoint, grid, launcher, hydra.launcher.n_jobs, resume]
