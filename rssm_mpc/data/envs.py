"""Real environments: gymnasium tasks wrapped for torchrl.

Any gymnasium task whose observation is a flat ``Box`` and whose actions are a ``Box`` vector or
``Discrete`` runs: its sizes, bounds and time limit are read from the env itself. An id may name the
module that registers it, as ``gymnasium.make`` allows (``my_package.envs:MyTask-v0``).
"""

from __future__ import annotations

import importlib
import re

import gymnasium as gym
from torchrl.envs import GymEnv, StepCounter, TransformedEnv

#: What the package plans over: observation and action spaces (docs/envs.md).
SUPPORTED_SPACES = "observations: a flat Box (a vector); actions: a Box vector (continuous) or Discrete"
#: The extra that installs the simulator of a gymnasium entry point's family.
EXTRAS = {"box2d": 'pip install swig && pip install "gymnasium[box2d]"', "mujoco": 'pip install "gymnasium[mujoco]"'}


def split_env_id(env_id: str) -> tuple[str | None, str]:
    """``(module, id)`` of ``"module:id"`` (``(None, id)`` without a module)."""
    module, _, name = env_id.rpartition(":")
    return module or None, name


def env_spec(env_id: str) -> gym.envs.registration.EnvSpec:
    """gymnasium's spec of ``env_id`` (importing the module a ``module:id`` names, which registers it)."""
    module, name = split_env_id(env_id)
    if module is not None:
        try:
            importlib.import_module(module)
        except ImportError as err:
            raise ValueError(f"env.id={env_id!r}: cannot import {module!r} to register {name!r} ({err})") from None
    return gym.spec(name)


def check_env_id(env_id: str) -> None:
    """Raise a clear error if gymnasium does not know ``env_id``."""
    try:
        env_spec(env_id)
    except ValueError:
        raise
    except Exception as err:  # gymnasium raises several error types here
        known = sorted(k for k in gym.registry if "/" not in k)
        raise ValueError(
            f"env.id={env_id!r} is not a registered gymnasium environment; known ids include {known[:12]} "
            "(docs/envs.md lists what runs; an id of your own package: env.id=<module>:<id>)"
        ) from err


def env_name(env_id: str) -> str:
    """A run-directory name for an env id: ``MountainCarContinuous-v0`` -> ``mountaincarcontinuous_v0``.

    >>> env_name("my_envs:Toy-v0")
    'toy_v0'
    """
    return re.sub(r"[^a-z0-9]+", "_", split_env_id(str(env_id))[1].lower()).strip("_")


def time_limit(env_id: str) -> int | None:
    """gymnasium's registered time limit of ``env_id`` (``None``: none, or an unknown id)."""
    try:
        return env_spec(env_id).max_episode_steps
    except Exception:  # an unknown id is reported by check_env_id, with the known ones
        return None


def _install_hint(env_id: str, err: Exception) -> str:
    entry = str(getattr(env_spec(env_id), "entry_point", ""))
    family = next((name for name in EXTRAS if f".{name}." in entry or entry.startswith(f"{name}.")), None)
    if family is not None:
        return EXTRAS[family]
    missing = getattr(err, "name", None) or "the missing package"
    return f"pip install {missing}"


def _space_problem(space, what: str) -> str | None:
    """Why ``space`` (the observation or action space) is not supported, or ``None``."""
    kind = type(space).__name__
    if what == "observation":
        if isinstance(space, gym.spaces.Box) and len(space.shape) == 1:
            return None
        if isinstance(space, gym.spaces.Box) and len(space.shape) == 3:
            return f"image observations (Box of shape {space.shape})"
        if isinstance(space, gym.spaces.Dict):
            return f"Dict observations (keys {', '.join(space.spaces)})"
        return f"{kind} observations{f' of shape {space.shape}' if getattr(space, 'shape', None) else ''}"
    if isinstance(space, gym.spaces.Discrete) or (isinstance(space, gym.spaces.Box) and len(space.shape) == 1):
        return None
    return f"{kind} actions{f' of shape {space.shape}' if getattr(space, 'shape', None) else ''}"


def check_env_spaces(env_id: str, **kwargs) -> None:
    """Make the env once and refuse, before any work, what the package cannot plan over.

    Raises:
        ValueError: a simulator package is missing (naming the command that installs it), or the observation
            or action space is not supported (naming it and what is).
    """
    check_env_id(env_id)
    try:
        env = gym.make(env_id, **kwargs)
    except (gym.error.DependencyNotInstalled, ImportError) as err:
        raise ValueError(
            f"env.id={env_id}: its simulator is not installed ({str(err).rstrip('.')}); install it with: "
            f"{_install_hint(env_id, err)}"
        ) from None
    try:
        problems = [p for p in (_space_problem(env.observation_space, "observation"),
                                _space_problem(env.action_space, "action")) if p]  # fmt: skip
    finally:
        env.close()
    if problems:
        raise ValueError(
            f"env.id={env_id}: {' and '.join(problems)} are not supported; supported: {SUPPORTED_SPACES} "
            "(docs/envs.md)"
        )


def make_env(env_id: str, seed: int | None = None, device: str = "cpu", **kwargs) -> TransformedEnv:
    """``GymEnv(env_id)`` with a ``step_count`` entry (used to check episode windows).

    Args:
        env_id: a gymnasium id such as ``"Pendulum-v1"`` (or ``"module:id"``).
        seed: seeds the env's first reset (and so every later one).
        device: torch device of the tensordicts it returns.
        **kwargs: passed to ``gymnasium.make``.
    """
    check_env_id(env_id)
    env = TransformedEnv(GymEnv(env_id, device=device, **kwargs), StepCounter())
    if seed is not None:
        env.set_seed(seed)
    return env
