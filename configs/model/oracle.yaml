# The env's true dynamics with the world-model interface (env.oracle: PendulumOracle, CartPoleOracle).
# Nothing is collected or trained: the run plans with perfect dynamics.
_target_: ${env.oracle}
obs_dim: ???
action_dim: ???
