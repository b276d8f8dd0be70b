"""Planners over any batch-unlocked torchrl env, on one shared base."""

from rssm_mpc.planners.base import PLAN_KEY, ActionSequence, PlannerBase, episode_start_mask
from rssm_mpc.planners.cem import CEMPlanner
from rssm_mpc.planners.gradient import CEMGradientPlanner, GradientPlanner, gradient_ascent
from rssm_mpc.planners.icem import ICEMPlanner
from rssm_mpc.planners.mppi import MPPIPlanner, mppi_weights
from rssm_mpc.planners.noise import colored_noise
from rssm_mpc.planners.objective import Constraint, Objective, Uncertainty, imagined_return, rankable
from rssm_mpc.planners.options import WARM_START_KEY, PlannerOptions
from rssm_mpc.planners.policy import PolicyPlanner
from rssm_mpc.planners.random_shooting import RandomShootingPlanner
from rssm_mpc.planners.sampling import SamplingPlanner, Search

__all__ = [
    "PLAN_KEY",
    "WARM_START_KEY",
    "Constraint",
    "Objective",
    "PlannerOptions",
    "SamplingPlanner",
    "Search",
    "Uncertainty",
    "ActionSequence",
    "CEMGradientPlanner",
    "CEMPlanner",
    "GradientPlanner",
    "ICEMPlanner",
    "MPPIPlanner",
    "PlannerBase",
    "PolicyPlanner",
    "RandomShootingPlanner",
    "colored_noise",
    "episode_start_mask",
    "gradient_ascent",
    "imagined_return",
    "mppi_weights",
    "rankable",
]
