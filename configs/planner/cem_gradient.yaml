# CEM + gradient (rssm_mpc.planners.CEMGradientPlanner, GradCEM): every CEM sample takes grad_steps Adam steps
# on the imagined return before it is ranked. Continuous actions only.
defaults:
  - _self_
  - uncertainty: default   # configs/planner/uncertainty/default.yaml
_target_: rssm_mpc.planners.CEMGradientPlanner
name: cem_gradient
horizon: 5
num_candidates: 16        # samples per iteration; defaults: 480 imagined steps per control step at H=5 (forward)
top_k: 2
iterations: 3
grad_steps: 1             # gradient steps per sample and iteration
lr: 0.05                  # learning rate (action units)
optimizer: adam           # adam | rmsprop | sgd
momentum: 0.1
init_std: auto
min_std: auto
gamma: 0.99
warm_start: true
return_best: false
policy_prior: false
policy_samples: 4
terminal_value: auto
dtype: float32
