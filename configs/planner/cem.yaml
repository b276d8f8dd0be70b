# Cross-Entropy-Method MPC (rssm_mpc.planners.CEMPlanner); reference recipe defaults.
# Built from _target_; every setting but name, terminal_value and dtype goes to the constructor
# (horizon -> planning_horizon, iterations -> optim_steps).
defaults:
  - _self_
  - uncertainty: default   # configs/planner/uncertainty/default.yaml
_target_: rssm_mpc.planners.CEMPlanner
name: cem
horizon: 5                # planning horizon H (steps imagined per candidate); auto: the diagnostic's recommended horizon
num_candidates: 500       # sequences sampled per iteration (N)
top_k: auto               # elites refitted per iteration (K <= N; auto: 10% of N, the recipe's 50 of 500)
iterations: 5             # CEM iterations per control step
momentum: 0.1             # weight of the previous mean in each refit
gamma: 0.99               # discount of imagined rewards
init_std: auto            # initial std of the sampling Gaussian (continuous actions; auto: 1.0)
min_std: auto             # std floor after each refit (continuous actions; auto: 0.01)
min_prob: auto            # probability floor of each action after each refit (discrete actions; auto: 0.1 / n)
warm_start: true          # start from the previous plan shifted by one step
return_best: false        # execute the best sequence's first action instead of the mean's
policy_prior: false       # true: policy_samples of the candidates come from the terminal value's actor (TD-MPC2)
policy_samples: 24
terminal_value: auto      # add a learned latent value at the end of each imagined trajectory (auto: on for continuous actions)
dtype: auto               # fast-path precision: auto (bfloat16 only with bfloat16 matrix units and the same ranking) | float32 | bfloat16
