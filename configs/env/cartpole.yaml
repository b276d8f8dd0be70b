# @package _global_
# CartPole-v1: keep a pole upright on a cart; obs (x, ẋ, θ, θ̇), actions push left / right (one-hot),
# +1 per step, the episode ends when the pole falls past 12° or the cart leaves ±2.4, at most 500 steps.
env:
  name: cartpole
  id: CartPole-v1
  max_episode_steps: 500   # gymnasium's time limit
  terminates: true         # episodes end on failure: the RSSM learns to predict it, the planner masks what follows
  oracle: rssm_mpc.models.CartPoleOracle   # model=oracle: the known dynamics
  settings_for: CartPole-v1 # these settings were measured on it; another task: env=gym env.id=<id>

# Random-policy episodes last about 22 steps (some under 10): short windows, more episodes; then three rounds of
# episodes collected by the planner itself, which show the model what keeping the pole up leads to.
collect:
  episodes: 300
  planner_rounds: 3
  planner_episodes: 5
# CartPole tolerates a longer horizon than Pendulum (docs/cartpole.md): H=10 with 200 candidates (20 elites).
planner:
  horizon: 10
  num_candidates: 200
train:
  seq_len: 10
diagnose:
  max_horizon: 10
  warmup: 2
  stride: 2
