# Random shooting (rssm_mpc.planners.RandomShootingPlanner): one round of sampled sequences, the best one
# executed. No refinement, no warm start: the baseline every iterative planner must beat.
defaults:
  - _self_
  - uncertainty: default   # configs/planner/uncertainty/default.yaml
_target_: rssm_mpc.planners.RandomShootingPlanner
name: random_shooting
horizon: 5                # planning horizon H
num_candidates: 500       # sequences sampled (N)
gamma: 0.99               # discount of imagined rewards
init_std: auto            # std of the sampling Gaussian around the action range's centre (continuous actions; auto: 1.0)
policy_prior: false       # true: policy_samples of the sequences come from the terminal value's actor
policy_samples: 24
terminal_value: false     # add the learned latent value at the end of each imagined trajectory
dtype: auto               # fast-path precision: auto (bfloat16 only with bfloat16 matrix units and the same ranking) | float32 | bfloat16
