"""Turn a (Hydra/OmegaConf) config into parts. The library classes never see the config.

Every check that can fail on a user's setting runs in :func:`validate_config`,
before any data is collected or any model is trained.
"""

from __future__ import annotations

import random
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from rssm_mpc import keys
from rssm_mpc.agent import MPCAgent
from rssm_mpc.data.envs import check_env_id, make_env
from rssm_mpc.envs import ImaginationEnv
from rssm_mpc.loggers import check_logger_settings
from rssm_mpc.planners import CEMPlanner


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


def _positive_int(cfg: DictConfig, path: str, allow_none: bool = False) -> None:
    value = OmegaConf.select(cfg, path)
    if value is None and allow_none:
        return
    if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
        raise ValueError(f"{path} must be a positive integer, got {value!r}")


def _positive_float(cfg: DictConfig, path: str, allow_zero: bool = False) -> None:
    value = OmegaConf.select(cfg, path)
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and (value >= 0 if allow_zero else value > 0)
    if not ok:
        raise ValueError(f"{path} must be a {'non-negative' if allow_zero else 'positive'} number, got {value!r}")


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
        raise ValueError("model: this env has no known-dynamics model (env.oracle is null); model=oracle exists for pendulum and cartpole")
    cls = get_object(target)
    try:
        return cls(**node)
    except (TypeError, ValueError) as err:
        raise ValueError(f"model: {err}") from err


def env_kwargs(env_cfg) -> dict:
    """Keyword arguments for ``gymnasium.make`` from the env group (the time limit)."""
    return {"max_episode_steps": int(env_cfg.max_episode_steps)} if env_cfg.get("max_episode_steps") else {}


def build_env(env_cfg: DictConfig, seed: int | None = None, device: str = "cpu"):
    return make_env(env_cfg.id, seed=seed, device=device, **env_kwargs(env_cfg))


PLANNER_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def _auto(value):
    """A planner setting left to the action space (``auto``): ``None`` for the planner's own default."""
    return None if value == "auto" else value


def uses_terminal_value(planner_cfg: DictConfig, action_spec) -> bool:
    """``planner.terminal_value``: ``auto`` is on for continuous actions (the latent actor-critic's), off for discrete."""
    value = planner_cfg.terminal_value
    return action_spec.domain == "continuous" if value == "auto" else bool(value)


def check_planner_for_actions(planner_cfg: DictConfig, action_spec, env_id: str) -> None:
    """Settings that apply to one kind of action space only must not meet the other kind."""
    discrete = action_spec.domain == "discrete"
    kind = f"{env_id}'s actions are discrete ({int(action_spec.space.n)} choices)" if discrete else f"{env_id}'s actions are continuous"
    wrong = ("init_std", "min_std") if discrete else ("min_prob",)
    for name in wrong:
        if planner_cfg.get(name, "auto") != "auto":
            other = "planner.min_prob" if discrete else "planner.init_std / planner.min_std"
            raise ValueError(
                f"planner.{name}={planner_cfg[name]!r} applies to {'continuous' if discrete else 'discrete'} actions only; "
                f"{kind}. Leave it auto, or set {other}"
            )
    if discrete and planner_cfg.terminal_value not in ("auto", False):
        raise ValueError(
            f"planner.terminal_value={planner_cfg.terminal_value!r}: the learned terminal value's actor samples continuous "
            f"actions; {kind}. Use planner.terminal_value=auto or false"
        )
    if discrete and planner_cfg.get("min_prob", "auto") != "auto":
        value = planner_cfg.min_prob
        if not isinstance(value, (int, float)) or not 0.0 <= value < 1.0 / int(action_spec.space.n):
            raise ValueError(f"planner.min_prob must be in [0, 1/{int(action_spec.space.n)}) for {kind}, got {value!r}")


def build_planner(planner_cfg: DictConfig, model, action_spec, value_module=None, horizon: int | None = None) -> CEMPlanner:
    """A :class:`CEMPlanner` over an :class:`ImaginationEnv` of ``model``."""
    if hasattr(model, "fast_path"):
        model.fast_path.matmul_dtype = PLANNER_DTYPES[planner_cfg.dtype]
    return CEMPlanner(
        ImaginationEnv(model, action_spec),
        planning_horizon=int(planner_cfg.horizon if horizon is None else horizon),
        optim_steps=planner_cfg.iterations,
        num_candidates=planner_cfg.num_candidates,
        top_k=planner_cfg.top_k,
        gamma=planner_cfg.gamma,
        momentum=planner_cfg.momentum,
        init_std=_auto(planner_cfg.init_std),
        min_std=_auto(planner_cfg.min_std),
        min_prob=_auto(planner_cfg.get("min_prob", "auto")),
        warm_start=planner_cfg.warm_start,
        return_best=planner_cfg.return_best,
        value_module=value_module,
    )


def build_agent(planner_cfg: DictConfig, model, action_spec, value_module=None, horizon: int | None = None) -> MPCAgent:
    return MPCAgent(model, build_planner(planner_cfg, model, action_spec, value_module, horizon))


def validate_planner_config(cfg: DictConfig) -> None:
    """The planner group's settings (also used by scripts/evaluate.py)."""
    if cfg.planner.horizon != "auto":
        _positive_int(cfg, "planner.horizon")
    for name in ("num_candidates", "top_k", "iterations"):
        _positive_int(cfg, f"planner.{name}")
    if cfg.planner.top_k > cfg.planner.num_candidates:
        raise ValueError(
            f"planner.top_k={cfg.planner.top_k} elites cannot exceed planner.num_candidates={cfg.planner.num_candidates}"
        )
    if not 0.0 <= float(cfg.planner.momentum) < 1.0:
        raise ValueError(f"planner.momentum must be in [0, 1), got {cfg.planner.momentum!r}")
    if not 0.0 < float(cfg.planner.gamma) <= 1.0:
        raise ValueError(f"planner.gamma must be in (0, 1], got {cfg.planner.gamma!r}")
    if cfg.planner.init_std != "auto":
        _positive_float(cfg, "planner.init_std")
    if cfg.planner.min_std != "auto":
        _positive_float(cfg, "planner.min_std", allow_zero=True)
    if cfg.planner.terminal_value not in ("auto", True, False):
        raise ValueError(f"planner.terminal_value={cfg.planner.terminal_value!r}; allowed: auto, true, false")
    _positive_int(cfg, "eval.episodes")
    if cfg.planner.dtype not in PLANNER_DTYPES:
        raise ValueError(f"planner.dtype={cfg.planner.dtype!r}; allowed: {', '.join(PLANNER_DTYPES)}")


def validate_config(cfg: DictConfig) -> dict[str, Any]:
    """Check every user setting; returns facts derived on the way (dims, device).

    Raises:
        ValueError: naming the setting and what is allowed.
    """
    check_env_id(cfg.env.id)
    device = resolve_device(cfg.device)
    _positive_int(cfg, "threads", allow_none=True)
    _positive_int(cfg, "env.max_episode_steps")
    if cfg.collect.load_from is None:
        _positive_int(cfg, "collect.episodes")
        _positive_int(cfg, "collect.frames_per_batch")
    _positive_int(cfg, "collect.heldout_episodes")
    rounds = cfg.collect.get("planner_rounds", 0)
    if not isinstance(rounds, int) or isinstance(rounds, bool) or rounds < 0:
        raise ValueError(f"collect.planner_rounds must be a non-negative integer, got {rounds!r}")
    if rounds > 0:
        _positive_int(cfg, "collect.planner_episodes")
        _positive_int(cfg, "collect.planner_epochs")
    for name in ("epochs", "batch_size", "seq_len"):
        _positive_int(cfg, f"train.{name}")
    _positive_int(cfg, "train.updates_per_epoch", allow_none=True)
    if cfg.train.seq_len < 2:
        raise ValueError(f"train.seq_len must be >= 2 (one transition), got {cfg.train.seq_len}")
    if cfg.train.seq_len > cfg.env.max_episode_steps:
        raise ValueError(
            f"train.seq_len={cfg.train.seq_len} is longer than an episode of {cfg.env.id} "
            f"(env.max_episode_steps={cfg.env.max_episode_steps})"
        )
    if cfg.train.overshooting.enabled:
        _positive_int(cfg, "train.overshooting.distance")
        if cfg.train.overshooting.distance >= cfg.train.seq_len:
            raise ValueError(
                f"train.overshooting.distance={cfg.train.overshooting.distance} must be smaller than "
                f"train.seq_len={cfg.train.seq_len}"
            )
        _positive_float(cfg, "train.overshooting.weight", allow_zero=True)
    _positive_float(cfg, "train.lr")
    _positive_float(cfg, "train.grad_clip")
    _positive_float(cfg, "train.free_nats", allow_zero=True)
    if not 0.0 <= float(cfg.train.kl_balance) <= 1.0:
        raise ValueError(f"train.kl_balance must be in [0, 1], got {cfg.train.kl_balance!r}")
    for name in ("obs_weight", "reward_weight", "kl_weight"):
        _positive_float(cfg, f"train.{name}", allow_zero=True)
    for name in ("max_horizon", "stride"):
        _positive_int(cfg, f"diagnose.{name}")
    if not isinstance(cfg.diagnose.interval, int) or cfg.diagnose.interval < 0:
        raise ValueError(f"diagnose.interval must be a non-negative integer, got {cfg.diagnose.interval!r}")
    if not isinstance(cfg.diagnose.warmup, int) or cfg.diagnose.warmup < 0:
        raise ValueError(f"diagnose.warmup must be a non-negative integer, got {cfg.diagnose.warmup!r}")
    needed = cfg.diagnose.warmup + cfg.diagnose.max_horizon + 1
    if needed > cfg.env.max_episode_steps:
        raise ValueError(
            f"diagnose.warmup + diagnose.max_horizon + 1 = {needed} exceeds an episode "
            f"(env.max_episode_steps={cfg.env.max_episode_steps})"
        )
    check_logger_settings(cfg.logger.backend, cfg.logger.mode)
    validate_planner_config(cfg)
    for name in ("updates", "horizon", "batch_size", "hidden_size"):
        _positive_int(cfg, f"value.{name}")

    env = build_env(cfg.env)
    obs_dim, action_dim = env_dims(env)
    action_spec = env.action_spec.clone()
    env.close()
    check_planner_for_actions(cfg.planner, action_spec, cfg.env.id)
    # Building the model checks its sizes (it is cheap next to collection).
    model = build_model(cfg.model, obs_dim, action_dim)
    if cfg.planner.horizon == "auto" and not getattr(model, "learned", True):
        raise ValueError("planner.horizon=auto needs a learned model (its diagnostic recommends the horizon); set a number")
    return {
        "device": device,
        "obs_dim": obs_dim,
        "action_dim": action_dim,
        "learned": bool(getattr(model, "learned", True)),
        "action_spec": action_spec,
    }
