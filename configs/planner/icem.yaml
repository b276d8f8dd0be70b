# iCEM (rssm_mpc.planners.ICEMPlanner, Pinneri et al. 2020): colored-noise samples, a population shrinking each
# iteration, elites kept and shifted to the next step. Continuous actions only. Pendulum's default planner: these
# defaults (1,145 imagined steps per control step at H=5, 1/11 of CEM's reference 12,500; 1,305 with the actor's
# proposals) score CEM's reference return with the terminal value, and above it with the proposals (docs/planners.md).
defaults:
  - _self_
  - uncertainty: default   # configs/planner/uncertainty/default.yaml
_target_: rssm_mpc.planners.ICEMPlanner
name: icem
horizon: 5                # planning horizon H; auto: the diagnostic's recommended horizon
num_candidates: 90        # population of the first iteration (N); iteration i samples max(2K, N / decay^i)
top_k: auto               # elites refitted per iteration (K <= N; auto: 10% of N)
iterations: 3             # iterations per control step
noise_beta: 2.0           # colored-noise exponent: 0 white, 2-3 smooth (slow tasks), 0.25 fast-changing actions
population_decay: 1.25    # the population shrinks by this factor per iteration
keep_elites: 0.3          # share of the elites kept for the next iteration and, shifted, for the next step
momentum: 0.1             # weight of the previous mean and std in each refit
init_std: auto            # sampling std at each step's start (action units; auto: 1.0)
min_std: auto             # std floor (auto: 0.01)
add_mean: true            # add the mean as a candidate at the last iteration
return_best: false        # true: execute the best sequence seen (the paper's choice); false: the elites' mean,
                          # which balances Pendulum more precisely (1.3-2 return per episode at N=36-90)
gamma: 0.99
warm_start: true
policy_prior: auto        # true: policy_samples of the candidates come from the terminal value's actor (TD-MPC2);
                          # auto: wherever the run plans with its learned terminal value (its actor comes with it)
policy_samples: auto      # proposals per call; auto: 32, fewer where the last population would keep under top_k draws
terminal_value: auto      # add the learned latent value at the end of each imagined trajectory
dtype: auto               # fast-path precision: auto (bfloat16 only with bfloat16 matrix units and the same ranking) | float32 | bfloat16
