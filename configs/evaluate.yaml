# Evaluate a saved world model with any planner settings, without retraining:
#   python scripts/evaluate.py checkpoint=outputs/<run>/checkpoint.pt planner.horizon=10 planner.num_candidates=1000
defaults:
  - evaluate_schema         # typed settings (rssm_mpc/jobs/schema.py): wrong types and unknown keys fail at composition
  - _self_
  - planner: cem
  - launcher: basic       # multirun cells: basic | joblib | submitit_local | submitit_slurm
  - override hydra/sweeper: checked   # multirun: every cell is checked before the first one runs

checkpoint: ???           # a run's checkpoint.pt, or the run directory holding it
value_checkpoint: auto    # auto: the value.pt beside the checkpoint, if any; null: none; or a path
seed: 0
device: auto              # auto | cpu | cuda | cuda:N
threads: null             # torch CPU threads; null: torch's default (one per core)
resume: null              # auto: skip a job whose results already exist (a rerun of a sweep finishes its missing cells)

eval:
  episodes: 20
  first_seed: 1000        # the same starts as the training run's evaluation
  random_baseline: true
  save_episodes: false    # true: save the planner's episodes as a dataset folder, <run dir>/episodes (for the
                          # diagnostic, the forecast and the calibration benchmark: data=<that folder>)

agent:                    # the MPC agent that executes the planner's actions
  safe: false             # true: gate each planned action by the model's calibrated confidence; a flagged one is
                          # replaced by a smaller step from the last action whose outcome the model predicted right
  signal: null            # the gated signal: disagreement (ensembles) | prior_entropy | mutual_information;
                          # null: disagreement where the model gives it, else prior_entropy
  steps: 4                # smaller steps tried: a_ref + 2^-k (a_plan - a_ref), k = 1..steps (else a_ref)
  surprise: true          # also flag the plan when the model mispredicted the last step's outcome (beyond its
                          # calibrated one-step error): members can agree where they are all wrong

constraint:               # safety limits |observation[index]| <= limit (and on action changes): a cost to the planner,
                          # counted on the real env as violations (e.g. pendulum's angular speed: index 2, limit 6)
  index: null             # the observation dimension limited; null: no constraint
  limit: null
  mode: feasibility       # feasibility: candidates within the limit in imagination first (by return), the others
                          # by their predicted excess (constrained CEM) | penalty: return - weight * excess
  weight: 10.0            # mode=penalty only
  action_change: null     # a limit |a_t - a_(t-1)| <= action_change on every action dimension (null: none); the
                          # planner ranks by it and keeps its executed action within it

logger:
  backend: none           # wandb | csv | none
  mode: offline
  project: rssm_mpc
  group: evaluate         # in a multirun, the sweep's name (its directory) unless given on the command line

hydra:
  # Nothing in the run directory before the job has checked it is its own: the job writes .hydra/ itself
  # (rssm_mpc.jobs.hydra_job: HydraJob.write_record).
  output_subdir: null
  run:
    dir: outputs/evaluate/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/evaluate/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  sweeper:
    check: rssm_mpc.jobs.checks.check_evaluation_config
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [checkpoint, value_checkpoint, launcher, hydra.launcher.n_jobs, resume]
