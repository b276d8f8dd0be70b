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
