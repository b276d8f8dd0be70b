# rssm_mpc: one run = collect data on an env, train a world model, report on it.
# Groups compose: env=<name> model=<name> preset=<name>; any value can be
# overridden on the command line (python scripts/train.py train.epochs=5).
defaults:
  - train_schema         # typed settings (rssm_mpc/jobs/schema.py): wrong types and unknown keys fail at composition
  - _self_
  - planner: cem          # before env: an env may set the planner settings measured best on it
  - schedule: one_pass    # one_pass (random data, then fit) | online (learn as it collects); before env: env=dmc picks online
  - env: pendulum
  - model: rssm
  - preset: none          # preset=debug shrinks everything to run in seconds
  - launcher: basic       # multirun cells: basic (one at a time) | joblib (parallel here) | submitit_local | submitit_slurm
  - override hydra/sweeper: checked   # multirun: every cell is checked before the first one runs

seed: 0                   # seeds torch, numpy and the env resets
device: auto              # auto (CUDA if present, else CPU) | cpu | cuda | cuda:N
threads: null             # torch CPU threads; null: torch's default (one per core). Use 1 per job for parallel sweeps
progress: true            # progress bars
overwrite: false          # start afresh in a run directory that holds a run (its files are moved to replaced_<time>/)
resume: null              # a stopped run's directory: continue it exactly where it stopped | auto: continue the run
                          # in this job's own directory if there is one (a rerun of a sweep finishes its missing cells)

collect:
  episodes: 100           # random-policy episodes to train on (the reference recipe: 100)
  heldout_episodes: 10    # extra episodes, other seeds, never trained on: the report uses them
  frames_per_batch: 1000  # collector batch size (frames)
  load_from: null         # a saved dataset folder (a run's data/): train on it, collect nothing
  planner_rounds: 0       # after training: this many rounds of collecting with the MPC agent and training on (0: random data only)
  planner_episodes: 10    # episodes the agent collects per round
  planner_epochs: 50      # training epochs after each round (on all data so far)
  random_action_scale: 1.0  # the random episodes' actions: uniform over this central share of the bounds
                          # (< 1: data that covers part of the state space; continuous actions only)
  exploration_bonus: 0.0  # > 0: the rounds' planner adds this times the ensemble's disagreement to each imagined
                          # reward (targeted collection: new data where the model is unsure; model=rssm_ensemble)

train:
  epochs: 200             # one epoch samples as many steps as the dataset holds
  updates_per_epoch: null # null: derived, ceil(frames / (batch_size * seq_len))
  batch_size: 32          # windows per update
  seq_len: 50             # steps per window; windows never cross an episode boundary
  lr: 3.0e-4              # Adam
  grad_clip: 100.0        # max global gradient norm
  checkpoint_every: 5     # save the resumable state (model, optimiser, RNG, history) every this many epochs
  nonfinite: raise        # a non-finite loss or gradient: raise (stop, naming the epoch and the last good state)
                          # | skip (skip that update and count it, as skipped_updates in the history)
  kl_balance: 0.8         # share of the KL gradient that trains the prior
  free_nats: 1.0          # KL below this (per step) is not penalised
  obs_weight: 1.0
  reward_weight: 1.0
  kl_weight: 1.0
  overshooting:           # latent overshooting (PlaNet): multi-step priors against the posterior
    enabled: false
    distance: 5           # longest prior rollout D (< seq_len)
    weight: 0.5           # weight of the term (each distance k weighted 1/k inside it)

value:                    # the planner's terminal value: an actor-critic learned in imagination
  updates: 1500           # gradient updates (after the world model is trained); 3000: twice the time, returns within noise (docs/results.md)
  horizon: 15             # imagined steps per update
  batch_size: 256         # imagined trajectories per update
  gamma: ${planner.gamma} # the planner's discount
  lam: 0.95               # TD(lambda)
  actor_lr: 3.0e-4
  critic_lr: 3.0e-4
  entropy_weight: 1.0e-3
  target_tau: 0.05        # Polyak rate of the target critic the returns bootstrap from
  hidden_size: 128
  per_member: auto        # ensembles: one actor-critic per member, in its own latent space and imagination (the
                          # terminal value is the members' mean, a proposal row i comes from member i mod E's actor);
                          # false: one on the members' joint state; auto: per member for every ensemble of 2+ members

eval:
  enabled: true           # false: stop after training and diagnosing the world model (no value, no planning)
  episodes: 20            # seeded evaluation episodes, stepped together as one batch
  first_seed: 1000        # episode i starts from seed first_seed + i (the same starts for every method)
  random_baseline: true   # also evaluate a uniform random policy on the same starts
  save_episodes: false    # true: save the planner's episodes as a dataset folder, <run dir>/episodes (for the
                          # diagnostic, the forecast and the calibration benchmark: data=<that folder>)
  batch_episodes: null    # episodes stepped together; null: all of them in one batch. A run stopped during its
                          # evaluation resumes after its last finished batch
  every: null             # schedule=online: evaluate every this many env steps too (the learning curve); null: at
                          # the end only

diagnose:
  max_horizon: 15         # longest open-loop rollout of the compound-error report
  warmup: 5               # real steps filtered before the first start point
  stride: 5               # steps between start points within an episode
  interval: 0             # also diagnose every this many training epochs (logged, in the history); 0: at the end only
  calibration_quantile: 0.99  # confidence thresholds: this quantile of each signal's one-step values on the held-out
                          # episodes (saved with the checkpoint; a prediction beyond one is flagged not confident)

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
  tighten: null           # null | calibrated: in imagination keep |obs[index]| + margin_k <= limit, margin_k the
                          # confidence quantile of the model's held-out k-step errors (grows with k) | growth: the
                          # one-step quantile times the fitted growth per step (the recipe's geometric bound)
  confidence: 0.9         # the quantile of the errors the margin is, in (0, 1)

logger:
  backend: wandb          # wandb | csv | none
  mode: offline           # wandb: offline (no network, no account; `wandb sync` later) | online | disabled
  project: rssm_mpc
  group: null             # null: the run's env__model name; in a multirun, the sweep's name (its directory)

hydra:
  # Nothing in the run directory before the job has checked it is its own: the job writes .hydra/ itself
  # (rssm_mpc.jobs.hydra_job: HydraJob.write_record).
  output_subdir: null
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${env.name}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  sweeper:
    check: rssm_mpc.jobs.checks.check_train_config
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [launcher, collect.load_from, hydra.launcher.n_jobs, resume, overwrite, progress]
