# Uncertainty-aware planning (rssm_mpc.planners.objective.Uncertainty), shared by every planner that scores imagined
# returns: planner.uncertainty.<setting>=... on the command line.
penalty: 0.0            # lambda of the penalised reward r - lambda*u (MOPO); 0: the plain return
signal: disagreement    # u: disagreement | mutual_information (ensembles) | prior_entropy (any learned model)
halt_threshold: null    # MOReL halt once u exceeds it: null (none) | calibrated (the checkpoint's threshold) | a number
halt_reward: null       # reward per halted step; null: the lowest reward imagined in the same call
propagation: null       # ensembles: all | ts_inf | ts1 (see rssm_mpc.models.ensemble); null: the model's setting
