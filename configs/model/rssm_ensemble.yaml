# An ensemble of RSSMs (rssm_mpc.models.RSSMEnsemble): E members of the same settings, each its own
# initialisation, trained together (each on its own ELBO), imagined as one world model whose steps carry
# the members' disagreement. obs_dim and action_dim come from the env's specs.
_target_: rssm_mpc.models.RSSMEnsemble
obs_dim: ???
action_dim: ???
members: 5                # ensemble size E (PETS: 7 members, 5 elites)
propagation: all          # all (every member imagines every candidate; the reward is their mean)
                          # | ts_inf (each candidate through one member) | ts1 (each step's reward from a random member)
bootstrap: false          # episodes: each member its own bootstrap of the episodes (PETS), fixed for the run
                          # | windows: its own resample of every batch's windows (gradient noise only)
det_size: 128             # every member's RSSM settings, as model=rssm
num_categoricals: 16
num_classes: 16
hidden_size: 128
unimix: 0.01
activation: elu
termination: ${env.terminates}
image_shape: ${rssm_image_shape:${env.from_pixels},${env.image_size}}  # env.from_pixels: [3, 64, 64], read by
                          # convolutions (rssm_mpc/models/conv.py); null: the state vector, read by an MLP
cnn_depth: 32             # the convolutions' depth multiplier (PlaNet: 32; channels depth, 2x, 4x, 8x)
