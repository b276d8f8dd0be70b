"""Every tensordict key the package reads or writes, in one place.

Time convention, used everywhere (buffer, training, planning, diagnostics):
``observation[t]`` is seen *before* ``action[t]`` is taken, and
``("next", "reward")[t]`` is the reward of that transition. So a window of
``T`` steps holds ``T`` observations, ``T`` actions and ``T`` rewards.

Latent state names. torchrl's own Dreamer modules call the deterministic GRU
state ``belief`` and the stochastic sample ``state``; those names confuse more
than they help, so this package uses explicit ones:

* :data:`DET_STATE` (``"det_state"``): the deterministic recurrent state ``h_t``,
  shape ``[*batch, det_size]``.
* :data:`STOCH_STATE` (``"stoch_state"``): the stochastic state ``s_t``, a
  flattened stack of one-hot categoricals, shape
  ``[*batch, num_categoricals * num_classes]``.
"""

OBSERVATION = "observation"
ACTION = "action"
REWARD = "reward"
DONE = "done"
TERMINATED = "terminated"
STEP_COUNT = "step_count"
NEXT = "next"
TRAJ_ID = ("collector", "traj_ids")

DET_STATE = "det_state"
STOCH_STATE = "stoch_state"
PRIOR_LOGITS = "prior_logits"
TERMINATION_LOGIT = "termination_logit"
POSTERIOR_LOGITS = "posterior_logits"
RECO_OBSERVATION = "reco_observation"
VALUE = "value"

# Confidence of an imagined step (rssm_mpc.models.ensemble.confidence_signals), each [*batch, 1]:
DISAGREEMENT = "disagreement"  # members' spread of the standardised predicted observation and reward
MUTUAL_INFORMATION = "mutual_information"  # of the members' categorical latents (nats)
PRIOR_ENTROPY = "prior_entropy"  # the prior's entropy (nats), summed over the categoricals
CONFIDENT = "confident"  # bool: every calibrated signal within its threshold
SAFE_MODE = "safe_mode"  # bool: the safe agent replaced the planned action
PLANNED_ACTION = "planned_action"  # the action the planner proposed (before a safe agent's gate)
PREVIOUS_ACTION = "previous_action"  # the action executed before this step's (NaN at an episode start)

# Loss terms (torchrl convention: keys starting with "loss_" are summed).
LOSS_OBS = "loss_obs"
LOSS_REWARD = "loss_reward"
LOSS_KL = "loss_kl"
LOSS_OVERSHOOT = "loss_overshoot"
LOSS_TERMINATION = "loss_termination"
