"""torchrl environments built on world models."""

from rssm_mpc.envs.imagination import ImaginationEnv

__all__ = ["ImaginationEnv"]
