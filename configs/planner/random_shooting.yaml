# Random shooting (rssm_mpc.planners.RandomShootingPlanner): one round of sampled sequences, the best one
# executed. No refinement, no warm start: the baseline every iterative planner must beat.
_target_: rssm_mpc.planners.RandomShootingPlanner
name: random_shooting
horizon: 5                # planning horizon H
num_candidates: 500       # sequences sampled (N)
gamma: 0.99               # discount of imagined rewards
init_std: auto            # std of the sampling Gaussian around the action range's centre (continuous actions; auto: 1.0)
policy_prior: false       # true: policy_samples of the sequences come from the terminal value's actor
policy_samples: 24
terminal_value: false     # add the learned latent value at the end of each imagined trajectory
uncertainty:              # uncertainty-aware planning (rssm_mpc.planners.objective.Uncertainty)
  penalty: 0.0            # lambda of the penalised reward r - lambda*u (MOPO); 0: the plain return
  signal: disagreement    # u: disagreement | mutual_information (ensembles) | prior_entropy (any learned model)
  halt_threshold: null    # MOReL halt once u exceeds it: null (none) | calibrated (the checkpoint's threshold) | a number
  halt_reward: null       # reward per halted step; null: the lowest reward imagined in the same call
  propagation: null       # ensembles: all | ts_inf | ts1 (see rssm_mpc.models.ensemble); null: the model's setting
dtype: auto               # fast-path precision: auto (bfloat16 only with bfloat16 matrix units and the same ranking) | float32 | bfloat16
