# Pendulum-v1: swing up and balance; obs (cos θ, sin θ, θ̇), torque in [-2, 2], 200 steps.
# Planned with iCEM by default: with the terminal value and its actor's proposals it scores above CEM's reference at
# 1/10 of CEM's imagined steps (docs/planners.md); planner=cem (or any planner) on the command line still wins.
defaults:
  - override /planner@_global_.planner: icem
name: pendulum
id: Pendulum-v1
max_episode_steps: 200    # gymnasium's time limit; the longest window train.seq_len may ask for
terminates: false         # episodes end only at the time limit
oracle: rssm_mpc.models.PendulumOracle   # model=oracle: the known dynamics
settings_for: Pendulum-v1 # these settings were measured on it; another task: env=gym env.id=<id>
