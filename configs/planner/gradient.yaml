# Gradient-based MPC (rssm_mpc.planners.GradientPlanner): Adam on the action sequences through the model's
# imagination (straight-through gradients through the categorical latent), projected to the bounds.
# Continuous actions only; differentiable imagination needed (the imagination env of our models).
defaults:
  - _self_
  - uncertainty: default   # configs/planner/uncertainty/default.yaml
_target_: rssm_mpc.planners.GradientPlanner
name: gradient
horizon: 5                # planning horizon H; auto: the diagnostic's recommended horizon
num_candidates: 8         # sequences optimised in parallel (the warm-start plan and restarts around it)
iterations: 10            # gradient steps per control step
lr: 0.1                   # learning rate (action units)
optimizer: adam           # adam | rmsprop | sgd
init_std: auto            # std of the restarts around the warm-start plan (auto: 1.0)
gamma: 0.99
warm_start: true
terminal_value: auto
dtype: float32            # float32 only in effect: gradients run the generic rollout, not the fused kernel
