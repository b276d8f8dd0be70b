# @package _global_
# CartPole-v1: keep a pole upright on a cart; obs (x, ẋ, θ, θ̇), actions push left / right (one-hot),
# +1 per step, the episode ends when the pole falls past 12° or the cart leaves ±2.4, at most 500 steps.
env:
  name: cartpole
  id: CartPole-v1
  max_episode_steps: 500   # gymnasium's time limit
  terminates: true         # episodes end on failure: the RSSM learns to predict it, the planner masks what follows
  oracle: rssm_mpc.models.CartPoleOracle   # model=oracle: the known dynamics

# Random-policy episodes last about 22 steps (some under 10): short windows, more episodes.
collect:
  episodes: 300
train:
  seq_len: 10
diagnose:
  max_horizon: 10
  warmup: 2
  stride: 2
