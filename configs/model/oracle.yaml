# The true Pendulum-v1 dynamics with the world-model interface (rssm_mpc.models.PendulumOracle).
# Nothing is collected or trained: the run plans with perfect dynamics.
_target_: rssm_mpc.models.PendulumOracle
obs_dim: ???
action_dim: ???
