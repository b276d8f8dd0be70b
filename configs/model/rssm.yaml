# RSSM world model (rssm_mpc.models.RSSM). obs_dim and action_dim come from the env's specs.
_target_: rssm_mpc.models.RSSM
obs_dim: ???              # filled from the env (a value set here must match it)
action_dim: ???           # filled from the env
det_size: 128             # deterministic GRU state h
num_categoricals: 16      # stochastic state s: this many categoricals...
num_classes: 16           # ...of this many classes each
hidden_size: 128          # width of every hidden layer
unimix: 0.01              # uniform mix in every categorical
activation: elu           # elu | silu | relu | tanh
termination: ${env.terminates}   # also predict the end of an episode (tasks that end on failure)
image_shape: ${rssm_image_shape:${env.from_pixels},${env.image_size}}  # env.from_pixels: [3, 64, 64], read by
                          # convolutions (rssm_mpc/models/conv.py); null: the state vector, read by an MLP
cnn_depth: 32             # the convolutions' depth multiplier (PlaNet: 32; channels depth, 2x, 4x, 8x)
