# MPPI as TD-MPC2 plans (rssm_mpc.planners.MPPIPlanner): elites weighted by exp(temperature (R - max R)),
# std clamped to [min_std, max_std]. Discrete actions: the same rule on per-step categorical distributions.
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
policy_prior: auto        # auto: on wherever the run plans with its learned terminal value (its actor proposes
                          # policy_samples of the candidates; TD-MPC2: 24 of 512); true | false. Pendulum, 3 start sets:
                          # +11.7 to +15.4 paired against false (docs/planners.md)
policy_samples: 4
terminal_value: auto
uncertainty:              # uncertainty-aware planning (rssm_mpc.planners.objective.Uncertainty)
  penalty: 0.0            # lambda of the penalised reward r - lambda*u (MOPO); 0: the plain return
  signal: disagreement    # u: disagreement | mutual_information (ensembles) | prior_entropy (any learned model)
  halt_threshold: null    # MOReL halt once u exceeds it: null (none) | calibrated (the checkpoint's threshold) | a number
  halt_reward: null       # reward per halted step; null: the lowest reward imagined in the same call
  propagation: null       # ensembles: all | ts_inf | ts1 (see rssm_mpc.models.ensemble); null: the model's setting
dtype: auto
