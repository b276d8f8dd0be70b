"""Real environments: gymnasium tasks and DeepMind Control Suite tasks, wrapped for torchrl.

Any gymnasium task whose observation is a flat ``Box`` and whose actions are a ``Box`` vector or
``Discrete`` runs: its sizes, bounds and time limit are read from the env itself. An id may name the
module that registers it, as ``gymnasium.make`` allows (``my_package.envs:MyTask-v0``).

A DeepMind Control task is named ``dmc/<domain>-<task>`` (``dmc/cartpole-swingup``): torchrl's
``DMControlEnv`` with its observation entries concatenated into one ``observation`` vector (float32)
and each action repeated ``action_repeat`` times (the rewards summed), as PlaNet runs the suite.

Either kind runs from its rendered frames with ``from_pixels=True`` (:mod:`rssm_mpc.data.pixels`): the
``observation`` is then the 64 x 64 RGB frame, a flat uint8 vector.
"""

from __future__ import annotations

import importlib
import logging
import math
import os
import re
from contextlib import contextmanager

import gymnasium as gym
import torch
from torchrl.envs import CatTensors, Compose, DoubleToFloat, GymEnv, StepCounter, TransformedEnv

from rssm_mpc.data.pixels import DMC_RENDER_HELP, IMAGE_SIZE, PixelsToObservation, use_headless_gl

#: What the package plans over: observation and action spaces (docs/envs.md).
SUPPORTED_SPACES = "observations: a flat Box (a vector); actions: a Box vector (continuous) or Discrete"
#: The extra that installs the simulator of a gymnasium entry point's family.
EXTRAS = {"box2d": 'pip install swig && pip install "gymnasium[box2d]"', "mujoco": 'pip install "gymnasium[mujoco]"'}

#: The id prefix of DeepMind Control Suite tasks: ``dmc/<domain>-<task>``.
DMC_PREFIX = "dmc/"
#: The command that installs the suite (the package's ``dmc`` extra).
DMC_INSTALL = 'pip install "rssm_mpc[dmc]" (in a checkout: pip install -e ".[dmc]")'
#: PlaNet's action repeat per domain (Hafner et al., 2019); other domains: :data:`DMC_DEFAULT_ACTION_REPEAT`.
DMC_ACTION_REPEAT = {"cartpole": 8, "reacher": 4, "ball_in_cup": 4, "finger": 2, "cheetah": 4, "walker": 2}
DMC_DEFAULT_ACTION_REPEAT = 2
#: Short names of domains, as the papers write them.
DMC_ALIASES = {"cup": "ball_in_cup"}
#: A suite episode: 1,000 env steps (10 s of simulated time at the suite's control step).
DMC_EPISODE_STEPS = 1000


def is_dmc(env_id: str) -> bool:
    """Whether ``env_id`` names a DeepMind Control task (``dmc/<domain>-<task>``)."""
    return str(env_id).startswith(DMC_PREFIX)


def dmc_id(domain: str, task: str) -> str:
    """The id of a suite task: ``dmc_id("cup", "catch")`` -> ``"dmc/ball_in_cup-catch"``."""
    return f"{DMC_PREFIX}{DMC_ALIASES.get(domain, domain)}-{task}"


def dmc_task(env_id: str) -> tuple[str, str]:
    """``(domain, task)`` of a ``dmc/<domain>-<task>`` id."""
    domain, _, task = str(env_id)[len(DMC_PREFIX):].partition("-")
    return DMC_ALIASES.get(domain, domain), task


def dmc_action_repeat(domain: str) -> int:
    """PlaNet's action repeat of a domain (:data:`DMC_ACTION_REPEAT`)."""
    return DMC_ACTION_REPEAT.get(DMC_ALIASES.get(domain, domain), DMC_DEFAULT_ACTION_REPEAT)


def dmc_time_limit(action_repeat: int) -> int:
    """Agent steps of a suite episode at ``action_repeat``: ``ceil(1000 / action_repeat)``."""
    return math.ceil(DMC_EPISODE_STEPS / int(action_repeat))


@contextmanager
def _keep_root_logging():
    """Undo what a library adds to the root logger: absl (under dm_control) calls ``logging.basicConfig()`` on its
    first message when the root logger has no handler, binding a handler to the ``sys.stderr`` of that moment (a
    test's captured stream, closed later). The caller's logging setup stays as it was."""
    root = logging.getLogger()
    before = list(root.handlers)
    try:
        yield
    finally:
        for handler in [h for h in root.handlers if h not in before]:
            root.removeHandler(handler)


def _dm_control_suite():
    try:
        with _keep_root_logging():
            from dm_control import suite
    except ImportError as err:
        raise ValueError(f"DeepMind Control tasks need dm_control ({err}); install it with: {DMC_INSTALL}") from None
    return suite


def check_dmc_id(env_id: str) -> None:
    """Raise a clear error for a suite task that does not exist (or a suite that is not installed)."""
    domain, task = dmc_task(env_id)
    suite = _dm_control_suite()
    if (domain, task) not in suite.ALL_TASKS:
        tasks = sorted(t for d, t in suite.ALL_TASKS if d == domain)
        known = f"{domain}'s tasks: {', '.join(tasks)}" if tasks else (
            f"domains: {', '.join(sorted({d for d, _ in suite.ALL_TASKS}))}")  # fmt: skip
        raise ValueError(f"env.id={env_id}: DeepMind Control has no task {domain}-{task}; {known}")


def env_version(env_id: str) -> str | int | None:
    """What the saved data records as the env's version: gymnasium's ``-vN``, or dm_control's release."""
    if is_dmc(env_id):
        from importlib.metadata import version

        return f"dm_control {version('dm_control')}"
    return env_spec(env_id).version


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
    """Raise a clear error if neither gymnasium nor (``dmc/...``) DeepMind Control knows ``env_id``."""
    if is_dmc(env_id):
        check_dmc_id(env_id)
        return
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
    """gymnasium's registered time limit of ``env_id`` (``None``: none, or an unknown id; a suite task's
    depends on its action repeat: :func:`dmc_time_limit`)."""
    if is_dmc(env_id):
        return None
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


def check_env_spaces(env_id: str, from_pixels: bool = False, image_size: int = IMAGE_SIZE, **kwargs) -> None:
    """Make the env once and refuse, before any work, what the package cannot plan over.

    With ``from_pixels`` the observation space does not matter (the frames are the observation), but a
    gymnasium task must render ``rgb_array`` frames and a suite task needs the headless renderer.

    Raises:
        ValueError: a simulator package is missing (naming the command that installs it), the observation
            or action space is not supported (naming it and what is), or frames cannot be rendered.
    """
    if from_pixels and is_dmc(env_id):
        use_headless_gl()
    check_env_id(env_id)
    if is_dmc(env_id):  # every suite task: flat vector entries (concatenated) and a bounded action vector
        if from_pixels:
            check_dmc_rendering(env_id)
        return
    if from_pixels:
        kwargs["render_mode"] = "rgb_array"
    try:
        env = gym.make(env_id, **kwargs)
    except (gym.error.DependencyNotInstalled, ImportError) as err:
        raise ValueError(
            f"env.id={env_id}: its simulator is not installed ({str(err).rstrip('.')}); install it with: "
            f"{_install_hint(env_id, err)}"
        ) from None
    try:
        problems = [p for p in (None if from_pixels else _space_problem(env.observation_space, "observation"),
                                _space_problem(env.action_space, "action")) if p]  # fmt: skip
        if from_pixels and "rgb_array" not in (env.metadata.get("render_modes") or []):
            problems.append(f"rendering frames (its render modes: {env.metadata.get('render_modes') or 'none'}; "
                            "env.from_pixels needs rgb_array)")  # fmt: skip
    finally:
        env.close()
    if problems:
        raise ValueError(
            f"env.id={env_id}: {' and '.join(problems)} are not supported; supported: {SUPPORTED_SPACES} "
            "(docs/envs.md)"
        )


class _RepeatAction:
    """A dm_env task that repeats each action ``repeat`` times (the rewards summed, stopping at the episode's
    end), so that a renderer wrapped around it draws one frame per agent step, not one per env step."""

    def __init__(self, env, repeat: int):
        self._env, self._repeat = env, int(repeat)

    def step(self, action):
        reward, time_step = 0.0, None
        for _ in range(self._repeat):
            time_step = self._env.step(action)
            reward += time_step.reward or 0.0
            if time_step.last():
                break
        return time_step._replace(reward=reward)

    def __getattr__(self, name):
        return getattr(self._env, name)


def check_dmc_rendering(env_id: str) -> None:
    """Render one frame of a suite task, or raise what a machine needs to (:data:`DMC_RENDER_HELP`)."""
    make_dmc_env(env_id, from_pixels=True).close()


def _dmc_pixels_base(domain: str, task: str, repeat: int, size: int, device: str):
    from torchrl.envs import DMControlWrapper

    use_headless_gl()
    suite = _dm_control_suite()
    try:  # the renderer is loaded on the first frame
        from dm_control.suite.wrappers import pixels

        with _keep_root_logging():
            env = pixels.Wrapper(_RepeatAction(suite.load(domain, task), repeat), pixels_only=True,
                                 render_kwargs={"height": size, "width": size, "camera_id": 0})  # fmt: skip
    except Exception as err:  # the renderer's errors come as several types (ImportError, FatalError, ...)
        raise ValueError(f"{DMC_RENDER_HELP} ({type(err).__name__}: {str(err).splitlines()[0][:200]})") from None
    return DMControlWrapper(env, device=device)


def make_dmc_env(env_id: str, device: str = "cpu", action_repeat: int | None = None,
                 max_episode_steps: int | None = None, from_pixels: bool = False,
                 image_size: int = IMAGE_SIZE) -> TransformedEnv:  # fmt: skip
    """A suite task as the package reads an env: ``observation`` (its entries concatenated, float32; or with
    ``from_pixels`` the frame of camera 0, :mod:`rssm_mpc.data.pixels`), each action repeated ``action_repeat``
    times (default: PlaNet's for the domain), a ``step_count`` entry; episodes end at the suite's 1,000 env
    steps, or after ``max_episode_steps`` agent steps if that is sooner."""
    from torchrl.envs import DMControlEnv

    domain, task = dmc_task(env_id)
    repeat = dmc_action_repeat(domain) if action_repeat is None else int(action_repeat)
    limit = None if max_episode_steps is None or max_episode_steps >= dmc_time_limit(repeat) else max_episode_steps
    if from_pixels:
        base = _dmc_pixels_base(domain, task, repeat, int(image_size), device)
        transforms = [DoubleToFloat(), PixelsToObservation(image_size), StepCounter(max_steps=limit)]
        return TransformedEnv(base, Compose(*transforms))
    with _keep_root_logging():
        base = DMControlEnv(domain, task, device=device, frame_skip=repeat)
    entries = list(base.observation_spec.keys())
    transforms = [DoubleToFloat(), CatTensors(in_keys=entries, out_key="observation"), StepCounter(max_steps=limit)]
    return TransformedEnv(base, Compose(*transforms))


def make_env(env_id: str, seed: int | None = None, device: str = "cpu", from_pixels: bool = False,
             image_size: int = IMAGE_SIZE, **kwargs) -> TransformedEnv:  # fmt: skip
    """``GymEnv(env_id)`` (or, for ``dmc/<domain>-<task>``, :func:`make_dmc_env`) with a ``step_count`` entry
    (used to check episode windows).

    Args:
        env_id: a gymnasium id such as ``"Pendulum-v1"`` (or ``"module:id"``), or ``"dmc/cartpole-swingup"``.
        seed: seeds the env's first reset (and so every later one).
        device: torch device of the tensordicts it returns.
        from_pixels: the ``observation`` is the rendered frame, ``image_size`` square, RGB, a flat uint8
            vector (:mod:`rssm_mpc.data.pixels`), in place of the state.
        **kwargs: passed to ``gymnasium.make`` (a suite task: ``action_repeat``, ``max_episode_steps``).
    """
    if from_pixels and is_dmc(env_id):
        use_headless_gl()
    check_env_id(env_id)
    if is_dmc(env_id):
        env = make_dmc_env(env_id, device=device, from_pixels=from_pixels, image_size=image_size, **kwargs)
    elif from_pixels:
        # gymnasium's classic-control tasks draw with pygame: off-screen, without a display.
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        base = GymEnv(env_id, device=device, from_pixels=True, pixels_only=True, **kwargs)
        env = TransformedEnv(base, Compose(PixelsToObservation(image_size), StepCounter()))
    else:
        base = GymEnv(env_id, device=device, **kwargs)
        specs = [*base.observation_spec.values(True, True), base.action_spec, base.reward_spec]
        # A simulator in double precision (MuJoCo's tasks): float32 entries, as the models compute.
        doubles = any(getattr(spec, "dtype", None) == torch.float64 for spec in specs)
        env = TransformedEnv(base, Compose(DoubleToFloat(), StepCounter()) if doubles else StepCounter())
    if seed is not None:
        env.set_seed(seed)
    return env
