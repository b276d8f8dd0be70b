# Online (PlaNet, Dreamer, TD-MPC2): seed episodes of a random policy, then iterations of: collect with the MPC
# agent (the terminal value and policy prior learned so far, exploration noise), train the world model and the
# actor-critic on all the data so far, evaluate every eval.every env steps; until env_steps (rssm_mpc/jobs/online.py).
# Writes learning_curve.csv and learning_curve.png. train.epochs and value.updates are the one-pass schedule's.
name: online
seed_episodes: 5          # random-policy episodes first (their env steps count in the budget)
heldout_episodes: 3       # random episodes never trained on: the compound-error profile at each evaluation and
                          # the confidence thresholds (not counted in env_steps)
env_steps: 100000         # budget: env steps (agent steps x env.action_repeat), seed episodes included
episodes_per_iteration: 1 # episodes the MPC agent collects per iteration
train_ratio: 0.5          # world-model updates per collected agent step ([train.batch_size, train.seq_len] windows)
value_ratio: 0.25         # actor-critic updates per collected agent step (each value.batch_size x value.horizon)
exploration_noise: 0.3    # std of the Gaussian noise on the collecting agent's continuous actions, x half the range
