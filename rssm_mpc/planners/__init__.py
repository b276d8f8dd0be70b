"""Planners over any batch-unlocked torchrl env, on one shared base."""

from rssm_mpc.planners.base import PLAN_KEY, ActionSequence, PlannerBase, episode_start_mask
from rssm_mpc.planners.cem import CEMPlanner
from rssm_mpc.planners.objective import imagined_return, rankable
from rssm_mpc.planners.random_shooting import RandomShootingPlanner

__all__ = [
    "PLAN_KEY",
    "ActionSequence",
    "CEMPlanner",
    "PlannerBase",
    "RandomShootingPlanner",
    "episode_start_mask",
    "imagined_return",
    "rankable",
]
