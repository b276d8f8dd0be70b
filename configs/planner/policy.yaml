# The terminal value's actor alone (rssm_mpc.planners.PolicyPlanner): no imagined candidates, 0 imagined steps per
# control step. What every planner that uses the actor must beat: the return planning adds over its own policy.
_target_: rssm_mpc.planners.PolicyPlanner
name: policy
horizon: 1                # no planning; kept for the planner interface
deterministic: true       # execute the actor's mean; false: a sample of it
policy_prior: true        # the actor is the policy (learned with the terminal value: continuous actions, a learned model)
policy_samples: 1
terminal_value: true      # learn the actor-critic (its value is not used in acting)
gamma: 0.99               # the discount the terminal value (and its actor) is learned with
dtype: float32
