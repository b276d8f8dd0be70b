"""Real environments: gymnasium tasks wrapped for torchrl."""

from __future__ import annotations

import gymnasium as gym
from torchrl.envs import GymEnv, StepCounter, TransformedEnv


def check_env_id(env_id: str) -> None:
    """Raise a clear error if gymnasium does not know ``env_id``."""
    try:
        gym.spec(env_id)
    except Exception as err:  # gymnasium raises several error types here
        known = sorted(k for k in gym.registry if "/" not in k)
        raise ValueError(
            f"env.id={env_id!r} is not a registered gymnasium environment; known ids include {known[:12]}"
        ) from err


def make_env(env_id: str, seed: int | None = None, device: str = "cpu", **kwargs) -> TransformedEnv:
    """``GymEnv(env_id)`` with a ``step_count`` entry (used to check episode windows).

    Args:
        env_id: a gymnasium id such as ``"Pendulum-v1"``.
        seed: seeds the env's first reset (and so every later one).
        device: torch device of the tensordicts it returns.
        **kwargs: passed to ``gymnasium.make``.
    """
    check_env_id(env_id)
    env = TransformedEnv(GymEnv(env_id, device=device, **kwargs), StepCounter())
    if seed is not None:
        env.set_seed(seed)
    return env
