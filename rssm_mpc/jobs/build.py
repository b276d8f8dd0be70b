"""Turn a (Hydra/OmegaConf) config into parts. The library classes never see the config.

Planners are built from their group's ``_target_`` (``configs/planner/<name>.yaml``):
a new planner needs its class and its yaml file, nothing here. Every check of a
user's setting runs in :mod:`rssm_mpc.jobs.checks`, before any work starts.
"""

from __future__ import annotations

import inspect
import random
import re
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from rssm_mpc import keys
from rssm_mpc.agent import MPCAgent, SafeMPCAgent
from rssm_mpc.data.envs import is_dmc, make_env
from rssm_mpc.data.pixels import IMAGE_SIZE
from rssm_mpc.envs import ImaginationEnv
from rssm_mpc.jobs.precision import resolve_planner_dtype
from rssm_mpc.loggers import make_logger
from rssm_mpc.planners import PlannerBase
from rssm_mpc.planners.objective import Constraint


def resolve_device(device: str) -> torch.device:
    """``"auto"`` -> CUDA when available, else CPU; anything else is checked."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"device={device!r}; allowed: auto, cpu, cuda, cuda:N") from err
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={device!r} but CUDA is not available here; use device=auto or device=cpu")
    return resolved


def set_threads(threads: int | None) -> None:
    """``torch.set_num_threads`` unless ``None`` (keep torch's default, one per core)."""
    if threads is not None:
        torch.set_num_threads(threads)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def env_dims(env) -> tuple[int, int]:
    """``(obs_dim, action_dim)`` from a torchrl env's specs (flat observation vector)."""
    obs_spec = env.observation_spec[keys.OBSERVATION]
    if len(obs_spec.shape) != 1:
        raise ValueError(f"only flat observation vectors are supported, got shape {tuple(obs_spec.shape)}")
    action_spec = env.action_spec
    shape = action_spec.shape
    return int(obs_spec.shape[-1]), int(shape[-1]) if len(shape) else int(action_spec.space.n)


def model_kwargs(model_cfg: DictConfig, obs_dim: int, action_dim: int) -> dict[str, Any]:
    """The model node with the env-derived sizes filled in (a value the user set must match)."""
    node = OmegaConf.to_container(model_cfg, resolve=True, throw_on_missing=False)
    for name, value in (("obs_dim", obs_dim), ("action_dim", action_dim)):
        if OmegaConf.is_missing(model_cfg, name) or node.get(name) is None:
            node[name] = value
        elif node[name] != value:
            raise ValueError(f"model.{name}={node[name]} does not match the env's {name}={value}")
    return node


def build_model(model_cfg: DictConfig, obs_dim: int, action_dim: int) -> torch.nn.Module:
    """Build the model node's ``_target_`` with plain keyword arguments (errors name ``model.<setting>``)."""
    from hydra.utils import get_object

    node = model_kwargs(model_cfg, obs_dim, action_dim)
    target = node.pop("_target_")
    if target is None:
        raise ValueError(
            "model: this env has no known-dynamics model (env.oracle is null); "
            "model=oracle exists for pendulum and cartpole"
        )
    cls = get_object(target)
    try:
        return cls(**node)
    except (TypeError, ValueError) as err:
        raise ValueError(f"model: {err}") from err


def env_kwargs(env_cfg) -> dict:
    """Keyword arguments for :func:`~rssm_mpc.data.make_env` from the env group: the time limit, the frames
    (``env.from_pixels``) and a suite task's action repeat."""
    kwargs = {"max_episode_steps": int(env_cfg.max_episode_steps)} if env_cfg.get("max_episode_steps") else {}
    if env_cfg.get("from_pixels"):
        kwargs.update(from_pixels=True, image_size=int(env_cfg.get("image_size") or IMAGE_SIZE))
    if is_dmc(env_cfg.id):
        kwargs["action_repeat"] = int(env_cfg.get("action_repeat") or 1)
    return kwargs


def build_env(env_cfg: DictConfig, seed: int | None = None, device: str = "cpu"):
    return make_env(env_cfg.id, seed=seed, device=device, **env_kwargs(env_cfg))


#: ``planner.dtype``: the precision of a world model's fast path (models that have one).
PLANNER_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}
#: ``planner.dtype`` values: a precision, or ``auto`` (bfloat16 only where the hardware has bfloat16 units).
PLANNER_DTYPE_SETTINGS = ("auto", *PLANNER_DTYPES)
#: Planner-group settings the job layer reads itself; every other setting goes to the planner's constructor.
PLANNER_JOB_SETTINGS = ("_target_", "name", "terminal_value", "dtype", "policy_prior")


def uses_terminal_value(planner_cfg: DictConfig, action_spec) -> bool:
    """``planner.terminal_value``: ``auto`` is on for continuous actions (the latent actor-critic's),
    off for discrete."""
    value = planner_cfg.terminal_value
    return action_spec.domain == "continuous" if value == "auto" else bool(value)


def planner_class(planner_cfg: DictConfig) -> type[PlannerBase]:
    """The class the planner group's ``_target_`` names (a :class:`~rssm_mpc.planners.PlannerBase`)."""
    from hydra.utils import get_class

    target = planner_cfg.get("_target_")
    try:
        cls = get_class(target)
    except Exception as err:  # Hydra raises several error types for a bad path
        raise ValueError(f"planner._target_={target!r} is not an importable class: {err}") from err
    if not (isinstance(cls, type) and issubclass(cls, PlannerBase)):
        raise ValueError(f"planner._target_={target!r} is not a rssm_mpc.planners.PlannerBase subclass")
    return cls


def constructor_arguments(cls: type) -> set[str]:
    """The keyword arguments ``cls`` accepts, following ``**kwargs`` to its bases' constructors (a planner's:
    :meth:`~rssm_mpc.planners.PlannerBase.arguments`, its shared options included)."""
    if isinstance(cls, type) and issubclass(cls, PlannerBase):
        return cls.arguments()
    names: set[str] = set()
    for klass in cls.__mro__:
        if klass is object or "__init__" not in vars(klass):
            continue
        params = inspect.signature(klass.__init__).parameters
        names |= {n for n, p in params.items() if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)} - {"self"}
        if not any(p.kind == p.VAR_KEYWORD for p in params.values()):
            break
    return names


def planner_kwargs(planner_cfg: DictConfig, horizon: int) -> tuple[type[PlannerBase], dict[str, Any]]:
    """The planner's class and its constructor arguments: the group's settings (``auto``: the planner's default),
    renamed by the class's ``config_aliases``, with the resolved horizon."""
    cls = planner_class(planner_cfg)
    node = OmegaConf.to_container(planner_cfg, resolve=True)
    kwargs = {}
    for name, value in node.items():
        if name in PLANNER_JOB_SETTINGS or name == "horizon":
            continue
        kwargs[cls.config_aliases.get(name, name)] = None if value == "auto" else value
    kwargs[cls.config_aliases.get("horizon", "horizon")] = horizon
    accepted = constructor_arguments(cls)
    unknown = sorted(name for name, arg in ((n, cls.config_aliases.get(n, n)) for n in node) if arg not in accepted
                     and name not in PLANNER_JOB_SETTINGS)  # fmt: skip
    if unknown:
        raise ValueError(
            f"planner ({node.get('name', cls.__name__)}): {', '.join(f'planner.{n}' for n in unknown)} "
            f"is not a setting of {cls.__name__}"
        )
    return cls, kwargs


def _config_names(message: str, cls: type[PlannerBase], settings) -> str:
    """A planner's error message with its argument names replaced by the config settings (``planner.<name>``)."""
    inverse = {arg: name for name, arg in cls.config_aliases.items()}
    names = set(settings) | set(inverse)
    message = re.sub(rf"^{cls.__name__}: ", "", message)
    pattern = r"\b(" + "|".join(sorted(map(re.escape, names), key=len, reverse=True)) + r")\b"
    return re.sub(pattern, lambda m: f"planner.{inverse.get(m.group(1), m.group(1))}", message)


#: ``planner.policy_prior`` values.
POLICY_PRIOR_SETTINGS = ("auto", True, False)


def uses_policy_prior(planner_cfg: DictConfig, available: bool = True) -> bool:
    """``planner.policy_prior``: candidates from the terminal value's actor (planners that have the setting).

    ``auto`` is on where the actor is ``available`` (the run plans with its learned terminal value, which is
    learned with the actor: continuous actions on a learned model) and off elsewhere; ``true`` asks for it.
    """
    setting = planner_cfg.get("policy_prior", False)
    return bool(available) if setting == "auto" else bool(setting)


def build_planner(
    planner_cfg: DictConfig, model, action_spec, value_module=None, horizon: int | None = None, policy_module=None,
    constraint=None,
) -> PlannerBase:
    """The planner group's ``_target_`` over an :class:`ImaginationEnv` of ``model``.

    ``policy_module``: the policy prior, used when ``planner.policy_prior`` is true or ``auto`` (otherwise,
    or without a module, the planner draws no candidates from a prior: its ``policy_samples`` is set to 0).

    Raises:
        ValueError: a setting the planner rejects, named as the config's ``planner.<setting>``.
    """
    horizon = planner_cfg.horizon if horizon is None else horizon
    cls, kwargs = planner_kwargs(planner_cfg, horizon)
    if "policy_samples" in kwargs:
        if uses_policy_prior(planner_cfg) and policy_module is not None:
            kwargs["policy_module"] = policy_module
        else:
            kwargs["policy_samples"] = 0
    if constraint is not None:
        node = OmegaConf.to_container(constraint, resolve=True) if isinstance(constraint, DictConfig) else constraint
        if Constraint.of(node) is not None:
            kwargs["constraint"] = node
    try:
        return cls(ImaginationEnv(model, action_spec), value_module=value_module, **kwargs)
    except ValueError as err:
        raise ValueError(_config_names(str(err), cls, planner_cfg.keys())) from err


@contextmanager
def planning_precision(model, dtype: str, action_spec=None, report: bool = True):
    """``planner.dtype`` on the model's fast path (models that have one) while planning, restored afterwards:
    the diagnostics and the actor-critic keep the model's own precision. ``auto`` (with the ``action_spec``)
    is resolved by :func:`~rssm_mpc.jobs.precision.resolve_planner_dtype`, and the choice printed."""
    fast_path = getattr(model, "fast_path", None)
    if fast_path is None:
        yield
        return
    if dtype == "auto":
        if action_spec is None:
            raise ValueError("planner.dtype=auto needs the action spec to check the ranking")
        dtype, reason = resolve_planner_dtype(dtype, model, action_spec)
        if report:
            print(reason)
    kept = fast_path.matmul_dtype
    fast_path.matmul_dtype = PLANNER_DTYPES[dtype]
    try:
        yield
    finally:
        fast_path.matmul_dtype = kept


def build_agent(
    planner_cfg: DictConfig, model, action_spec, value_module=None, horizon: int | None = None, policy_module=None,
    agent_cfg: DictConfig | None = None, constraint=None, exploration_noise: float = 0.0,
) -> MPCAgent:
    """The MPC agent over the planner group's planner; with ``agent.safe=true`` the confidence-gated one;
    ``exploration_noise``: for collecting (:class:`~rssm_mpc.agent.MPCAgent`)."""
    planner = build_planner(planner_cfg, model, action_spec, value_module, horizon, policy_module, constraint)
    if agent_cfg is not None and agent_cfg.get("safe", False):
        return SafeMPCAgent(model, planner, signal=agent_cfg.signal, steps=agent_cfg.steps,
                            surprise=agent_cfg.get("surprise", True), exploration_noise=exploration_noise)  # fmt: skip
    return MPCAgent(model, planner, exploration_noise=exploration_noise)


def job_logger(cfg: DictConfig, name: str, run_dir, hparams: dict, group: str | None = None, run_id=None):
    """The torchrl logger of a job, from its ``logger`` group (``group``: the default when ``logger.group`` is null;
    ``run_id``: a wandb run id, so a resumed run continues its own wandb run)."""
    settings = cfg.logger
    return make_logger(
        settings.backend,
        exp_name=name,
        log_dir=run_dir,
        project=settings.project,
        group=settings.group or group,
        mode=settings.mode,
        hparams=hparams,
        run_id=run_id,
    )


def job_constraint(cfg: DictConfig) -> Constraint | None:
    """The job's ``constraint`` node as a :class:`Constraint` (``None`` when it sets no limit)."""
    node = cfg.get("constraint")
    return None if node is None else Constraint.of(OmegaConf.to_container(node, resolve=True))
