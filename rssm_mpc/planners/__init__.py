"""Planners over any batch-unlocked torchrl env."""

from rssm_mpc.planners.cem import PLAN_KEY, ActionSequence, CEMPlanner, episode_start_mask

__all__ = ["PLAN_KEY", "ActionSequence", "CEMPlanner", "episode_start_mask"]
