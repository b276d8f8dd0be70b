# MPPI as TD-MPC2 plans (rssm_mpc.planners.MPPIPlanner): elites weighted by exp(temperature (R - max R)),
# std clamped to [min_std, max_std]. Discrete actions: the same rule on per-step categorical distributions.
defaults:
  - _self_
  - uncertainty: default   # configs/planner/uncertainty/default.yaml
_target_: rssm_mpc.planners.MPPIPlanner
name: mppi
horizon: 5                # planning horizon H; auto: the diagnostic's recommended horizon
num_candidates: 32        # samples per iteration (TD-MPC2: 512); defaults: 480 imagined steps per control step at H=5
top_k: 4                  # elites weighted per iteration (TD-MPC2: 64)
iterations: 3             # iterations per control step (TD-MPC2: 6)
temperature: 0.5          # inverse temperature of the weights
init_std: auto            # std at each step's start (continuous actions; auto: max_std)
min_std: auto             # std range after each refit (continuous actions; auto: TD-MPC2's 0.05 and 2.0)
max_std: auto
min_prob: auto            # probability floor of each action after each refit (discrete actions; auto: 0.1 / n)
momentum: 0.0             # weight of the previous mean in each refit
gamma: 0.99
warm_start: true
return_best: false       # true: execute the best sequence seen in any iteration instead of the final mean
policy_prior: auto        # auto: on wherever the run plans with its learned terminal value (its actor proposes
                          # policy_samples of the candidates; TD-MPC2: 24 of 512); true | false. Pendulum, 3 start sets:
                          # +11.7 to +15.4 paired against false (docs/planners.md)
policy_samples: 4
terminal_value: auto
dtype: auto
