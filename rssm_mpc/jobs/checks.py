"""Every check of a user's settings, in one place, run before any work starts.

Each job calls its check first (and the checked sweeper calls it on every cell of a
multirun before the first cell runs): :func:`check_train_config` for ``train.py``,
:func:`check_evaluation_config` for ``evaluate.py``, :func:`check_lab_cell` for a
lab cell. The planner's own settings are checked by building it (its constructor
knows its rules, and knows whether it supports the env's action space), so a new
planner brings its checks with it. ``planner.horizon=auto`` is resolved by
:func:`planning_horizon` alone.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf, open_dict

from rssm_mpc.data import episode_lengths
from rssm_mpc.data.envs import check_env_id
from rssm_mpc.jobs.build import (
    PLANNER_DTYPE_SETTINGS,
    POLICY_PRIOR_SETTINGS,
    build_env,
    build_model,
    build_planner,
    constructor_arguments,
    env_dims,
    planner_class,
    resolve_device,
    uses_policy_prior,
    uses_terminal_value,
)
from rssm_mpc.jobs.rundir import load_trained_run, recommended_horizon_of_run, resolve_checkpoints
from rssm_mpc.loggers import check_logger_settings


def positive_int(cfg: DictConfig, path: str, allow_none: bool = False, allow_zero: bool = False) -> None:
    """Raise a ``ValueError`` naming ``path`` unless the setting is a positive (or non-negative) integer."""
    value = OmegaConf.select(cfg, path)
    if value is None and allow_none:
        return
    if not isinstance(value, int) or isinstance(value, bool) or value < (0 if allow_zero else 1):
        raise ValueError(f"{path} must be a {'non-negative' if allow_zero else 'positive'} integer, got {value!r}")


def positive_float(cfg: DictConfig, path: str, allow_zero: bool = False) -> None:
    value = OmegaConf.select(cfg, path)
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and (value >= 0 if allow_zero else value > 0)
    if not ok:
        raise ValueError(f"{path} must be a {'non-negative' if allow_zero else 'positive'} number, got {value!r}")


NONFINITE = ("raise", "skip")


def in_range(cfg: DictConfig, path: str, low: float, high: float, low_open: bool = False) -> None:
    """Raise a ``ValueError`` naming ``path`` unless ``low <= value <= high`` (``low < value`` with ``low_open``)."""
    value = OmegaConf.select(cfg, path)
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not number or not (low < value if low_open else low <= value) or not value <= high:
        interval = f"{'(' if low_open else '['}{low:g}, {high:g}]"
        raise ValueError(f"{path} must be in {interval}, got {value!r}")


def check_seeds(cfg: DictConfig) -> None:
    """``seed`` and ``eval.first_seed``: integers in [0, 2**32 - episodes] (numpy and gymnasium seeds)."""
    limit = 2**32 - 1
    for path in ("seed", "eval.first_seed"):
        value = OmegaConf.select(cfg, path)
        if value is None:
            continue
        if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= limit:
            raise ValueError(f"{path} must be an integer in [0, {limit}], got {value!r}")
    positive_int(cfg, "eval.episodes")
    if cfg.eval.first_seed + cfg.eval.episodes - 1 > limit:
        raise ValueError(f"eval.first_seed + eval.episodes - 1 must be at most {limit}")


def check_resume_setting(cfg: DictConfig, paths: bool) -> None:
    """``resume``: null, auto, or (for a training run) a run directory."""
    resume = cfg.get("resume")
    if resume in (None, "auto"):
        return
    if not paths:
        raise ValueError(
            f"resume={resume!r}: this job restarts a stopped cell from its beginning; allowed: null, auto "
            "(skip the cells whose results exist)"
        )
    if not Path(str(resume)).expanduser().is_dir():
        raise FileNotFoundError(f"resume={resume!r}: no such run directory; allowed: null, auto or a run directory")


def available_memory_bytes() -> int | None:
    """Memory the system can give a new allocation (``MemAvailable``), or ``None`` where it cannot be read."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def training_batch_bytes(model, batch: int, steps: int, obs_dim: int, action_dim: int) -> int:
    """A lower estimate of the memory one update over ``batch`` windows of ``steps`` steps needs.

    Per step and window: the sampled entries, and what backpropagation keeps of the model's
    networks (deterministic state and GRU gates, stochastic logits and samples, hidden layers),
    in float32. Real use is higher (the allocator, temporaries), so a refusal is certain to be right.
    """
    det = int(getattr(model, "det_size", 0))
    stoch = int(getattr(model, "stoch_size", 0))
    hidden = int(dict(getattr(model, "config", {})).get("hidden_size", det))
    per_step = 4 * obs_dim + 2 * action_dim + 4 + 4 * det + 3 * stoch + 4 * hidden
    return 4 * batch * steps * per_step


def check_memory(cfg: DictConfig, model, obs_dim: int, action_dim: int) -> None:
    """Refuse a world-model or actor-critic batch that cannot fit in the memory available, with its estimate."""
    available = available_memory_bytes()
    if available is None:
        return
    for what, batch, steps in (
        ("train.batch_size", cfg.train.batch_size, cfg.train.seq_len),
        ("value.batch_size", cfg.value.batch_size, cfg.value.horizon),
    ):
        need = training_batch_bytes(model, batch, steps, obs_dim, action_dim)
        if need > available:
            other = "train.seq_len" if what.startswith("train") else "value.horizon"
            raise ValueError(
                f"{what}={batch} with {other}={steps}: one update needs at least about {need / 2**30:.1f} GiB "
                f"(estimated), and {available / 2**30:.1f} GiB of memory is available; lower {what}"
            )


def check_data_fits_settings(cfg: DictConfig, data, split: str) -> None:
    """The settings that depend on the collected episodes, checked as soon as a split exists (before training).

    ``train``: ``train.seq_len`` (and the overshooting distance) must fit in its longest episode;
    ``heldout``: the diagnostic's ``warmup + max_horizon + 1`` steps must fit in one of its episodes.
    """
    longest = int(episode_lengths(data).max())
    if split == "train" and cfg.train.seq_len > longest:
        raise ValueError(
            f"train.seq_len={cfg.train.seq_len} is longer than the longest collected training episode ({longest} "
            f"steps of {cfg.env.id}); allowed: 2..{longest}. The episodes are saved: train on them with "
            "collect.load_from=<run dir>/data and a shorter train.seq_len"
        )
    if split == "heldout":
        needed = cfg.diagnose.warmup + cfg.diagnose.max_horizon + 1
        if needed > longest:
            raise ValueError(
                f"diagnose.warmup + diagnose.max_horizon + 1 = {needed} steps, but the longest held-out episode "
                f"of {cfg.env.id} has {longest}: allowed diagnose.max_horizon: 1..{longest - 1 - cfg.diagnose.warmup}"
                " (with this diagnose.warmup). The episodes are saved: train on them with "
                "collect.load_from=<run dir>/data and a shorter diagnose.max_horizon"
            )


def planning_horizon(planner_cfg: DictConfig, recommended: int | None) -> int:
    """The horizon to plan with: ``planner.horizon``, or with ``auto`` the diagnostic's ``recommended`` one."""
    if planner_cfg.horizon != "auto":
        return int(planner_cfg.horizon)
    if recommended is None:
        raise ValueError(
            "planner.horizon=auto needs a learned model (its diagnostic recommends the horizon); set a number"
        )
    return int(recommended)


def check_planner(cfg: DictConfig, model, action_spec, env_id: str, value: bool) -> None:
    """The planner group's settings: the job's own (``dtype``, ``terminal_value``, ``horizon``), then the planner's
    constructor on an imagination env of ``model`` (every rule of that planner, named as ``planner.<setting>``)."""
    planner = cfg.planner
    if planner.horizon != "auto":
        positive_int(cfg, "planner.horizon")
    if planner.dtype not in PLANNER_DTYPE_SETTINGS:
        raise ValueError(f"planner.dtype={planner.dtype!r}; allowed: {', '.join(PLANNER_DTYPE_SETTINGS)}")
    if planner.terminal_value not in ("auto", True, False):
        raise ValueError(f"planner.terminal_value={planner.terminal_value!r}; allowed: auto, true, false")
    if action_spec.domain == "discrete" and planner.terminal_value not in ("auto", False):
        raise ValueError(
            f"planner.terminal_value={planner.terminal_value!r}: the learned terminal value's actor samples continuous "
            f"actions; {env_id}'s actions are discrete ({int(action_spec.space.n)} choices). "
            "Use planner.terminal_value=auto or false"
        )
    if "policy_prior" in planner and planner.policy_prior not in POLICY_PRIOR_SETTINGS:
        raise ValueError(f"planner.policy_prior={planner.policy_prior!r}; allowed: auto, true, false")
    prior = uses_policy_prior(planner, available=value)
    if planner.get("policy_prior") is True and (action_spec.domain != "continuous" or not model.learned):
        raise ValueError(
            "planner.policy_prior=true: the policy prior is the terminal value's actor, learned for continuous actions "
            f"on a learned model; {env_id} with this model has none. Set planner.policy_prior=false"
        )
    horizon = 1 if planner.horizon == "auto" else None  # any horizon checks the other settings
    stand_in = (lambda td: td) if value or prior else None  # checks the settings, never called
    uncertainty = planner.get("uncertainty") or {}
    if uncertainty.get("halt_threshold") == "calibrated" and model.learned and not model.calibration:
        # A model about to be trained: its thresholds are calibrated after training; stand-ins pass the check.
        model.calibration = {name: 1.0 for name in model.confidence_signals}
    constraint = cfg.get("constraint")
    if constraint is not None and (constraint.index is not None or constraint.limit is not None):
        obs_dim = getattr(model, "obs_dim", None)
        if constraint.index is None or constraint.limit is None:
            raise ValueError("constraint: set both constraint.index and constraint.limit (or neither)")
        if obs_dim is not None and not 0 <= constraint.index < obs_dim:
            raise ValueError(
                f"constraint.index={constraint.index}: {env_id}'s observations have {obs_dim} dimensions "
                f"(allowed: 0..{obs_dim - 1})"
            )
    build_planner(planner, model, action_spec, stand_in if value else None, horizon, stand_in if prior else None,
                  constraint)  # fmt: skip


def check_agent(cfg: DictConfig, model, action_spec) -> None:
    """``agent.*``: the safe agent needs a learned model with the gated signal and continuous actions (its
    thresholds come from training, or from the checkpoint)."""
    agent = cfg.get("agent")
    if agent is None or not agent.safe:
        return
    if not model.learned:
        raise ValueError("agent.safe=true: a known-dynamics model has no confidence signal to gate on")
    if action_spec.domain != "continuous":
        raise ValueError("agent.safe=true: the gate's smaller steps need continuous actions")
    signal = agent.signal
    offered = model.confidence_signals
    if signal is not None and signal not in offered:
        raise ValueError(
            f"agent.signal={signal!r}: {type(model).__name__} gives {', '.join(sorted(offered))}; "
            "disagreement and mutual_information need model=rssm_ensemble"
        )
    positive_int(cfg, "agent.steps")


def check_train_config(cfg: DictConfig) -> dict[str, Any]:
    """Check every setting of a training run; returns facts derived on the way (dims, device, action spec).

    Raises:
        ValueError: naming the setting and what is allowed.
    """
    check_env_id(cfg.env.id)
    device = resolve_device(cfg.device)
    positive_int(cfg, "threads", allow_none=True)
    positive_int(cfg, "env.max_episode_steps")
    if cfg.collect.load_from is None:
        positive_int(cfg, "collect.episodes")
        positive_int(cfg, "collect.frames_per_batch")
    positive_int(cfg, "collect.heldout_episodes")
    positive_int(cfg, "collect.planner_rounds", allow_zero=True)
    if cfg.collect.planner_rounds > 0:
        positive_int(cfg, "collect.planner_episodes")
        positive_int(cfg, "collect.planner_epochs")
    for name in ("epochs", "batch_size", "seq_len"):
        positive_int(cfg, f"train.{name}")
    positive_int(cfg, "train.updates_per_epoch", allow_none=True)
    if cfg.train.seq_len < 2:
        raise ValueError(f"train.seq_len must be >= 2 (one transition), got {cfg.train.seq_len}")
    if cfg.train.seq_len > cfg.env.max_episode_steps:
        raise ValueError(
            f"train.seq_len={cfg.train.seq_len} is longer than an episode of {cfg.env.id} "
            f"(env.max_episode_steps={cfg.env.max_episode_steps})"
        )
    if cfg.train.overshooting.enabled:
        positive_int(cfg, "train.overshooting.distance")
        if cfg.train.overshooting.distance >= cfg.train.seq_len:
            raise ValueError(
                f"train.overshooting.distance={cfg.train.overshooting.distance} must be smaller than "
                f"train.seq_len={cfg.train.seq_len}"
            )
        positive_float(cfg, "train.overshooting.weight", allow_zero=True)
    positive_float(cfg, "train.lr")
    positive_float(cfg, "train.grad_clip")
    positive_float(cfg, "train.free_nats", allow_zero=True)
    if not 0.0 <= float(cfg.train.kl_balance) <= 1.0:
        raise ValueError(f"train.kl_balance must be in [0, 1], got {cfg.train.kl_balance!r}")
    for name in ("obs_weight", "reward_weight", "kl_weight"):
        positive_float(cfg, f"train.{name}", allow_zero=True)
    for name in ("max_horizon", "stride"):
        positive_int(cfg, f"diagnose.{name}")
    positive_int(cfg, "diagnose.interval", allow_zero=True)
    positive_int(cfg, "diagnose.warmup", allow_zero=True)
    needed = cfg.diagnose.warmup + cfg.diagnose.max_horizon + 1
    if needed > cfg.env.max_episode_steps:
        raise ValueError(
            f"diagnose.warmup + diagnose.max_horizon + 1 = {needed} exceeds an episode "
            f"(env.max_episode_steps={cfg.env.max_episode_steps})"
        )
    check_logger_settings(cfg.logger.backend, cfg.logger.mode)
    check_seeds(cfg)
    positive_int(cfg, "train.checkpoint_every")
    if cfg.train.nonfinite not in NONFINITE:
        raise ValueError(f"train.nonfinite={cfg.train.nonfinite!r}; allowed: {', '.join(NONFINITE)}")
    check_resume_setting(cfg, paths=True)
    for name in ("updates", "horizon", "batch_size", "hidden_size"):
        positive_int(cfg, f"value.{name}")
    for name in ("actor_lr", "critic_lr"):
        positive_float(cfg, f"value.{name}")
    positive_float(cfg, "value.entropy_weight", allow_zero=True)
    in_range(cfg, "value.lam", 0.0, 1.0)
    in_range(cfg, "value.target_tau", 0.0, 1.0, low_open=True)
    in_range(cfg, "value.gamma", 0.0, 1.0, low_open=True)
    per_member = cfg.value.get("per_member", "auto")
    if not (per_member == "auto" or isinstance(per_member, bool)):
        raise ValueError(f"value.per_member={cfg.value.per_member!r}; allowed: auto, true, false")

    env = build_env(cfg.env)
    obs_dim, action_dim = env_dims(env)
    action_spec = env.action_spec.clone()
    env.close()
    # Building the model checks its sizes, and the planner is checked on it (both cheap next to collection).
    model = build_model(cfg.model, obs_dim, action_dim)
    if cfg.planner.horizon == "auto" and not model.learned:
        raise ValueError(
            "planner.horizon=auto needs a learned model (its diagnostic recommends the horizon); set a number"
        )
    check_planner(cfg, model, action_spec, cfg.env.id, uses_terminal_value(cfg.planner, action_spec) and model.learned)
    scale = cfg.collect.random_action_scale
    if not 0.0 < scale <= 1.0:
        raise ValueError(f"collect.random_action_scale must be in (0, 1], got {scale}")
    if scale != 1.0 and action_spec.domain != "continuous":
        raise ValueError(
            f"collect.random_action_scale={scale}: {cfg.env.id}'s actions are discrete; it applies to continuous ones"
        )
    check_agent(cfg, model, action_spec)
    bonus = cfg.collect.exploration_bonus
    if bonus < 0:
        raise ValueError(f"collect.exploration_bonus must be >= 0, got {bonus}")
    if bonus > 0 and "disagreement" not in model.confidence_signals:
        raise ValueError(
            f"collect.exploration_bonus={bonus}: the bonus is the ensemble's disagreement, which "
            f"{type(model).__name__} does not give; use model=rssm_ensemble (or exploration_bonus=0)"
        )
    if model.learned:
        check_memory(cfg, model, obs_dim, action_dim)
    return {
        "device": device,
        "obs_dim": obs_dim,
        "action_dim": action_dim,
        "learned": bool(model.learned),
        "action_spec": action_spec,
    }


def check_evaluation_config(cfg: DictConfig) -> dict[str, Any]:
    """Checks of a planning job on a saved model (``scripts/evaluate.py``, a lab cell).

    Loads the checkpoint (small) to check the planner on the model it will plan with.

    Returns:
        ``checkpoint`` and ``value_checkpoint`` (``None`` without a terminal value) paths, ``horizon``
        (``planner.horizon`` resolved) and ``device``.

    Raises:
        ValueError, FileNotFoundError: naming the setting and what is allowed.
    """
    check_logger_settings(cfg.logger.backend, cfg.logger.mode)
    device = resolve_device(cfg.device)
    positive_int(cfg, "threads", allow_none=True)
    check_seeds(cfg)
    check_resume_setting(cfg, paths=False)
    ckpt_path, value_path = resolve_checkpoints(cfg.checkpoint, cfg.value_checkpoint)
    run = load_trained_run(ckpt_path, None)
    value = uses_terminal_value(cfg.planner, run.action_spec)
    if cfg.planner.terminal_value is True and value_path is None:
        raise ValueError(
            f"planner.terminal_value=true but there is no value checkpoint beside {ckpt_path}; "
            "set planner.terminal_value=false or value_checkpoint=<path>"
        )
    if cfg.planner.get("policy_prior") is True and value_path is None:
        raise ValueError(
            f"planner.policy_prior=true but there is no value checkpoint (its actor is the prior) beside {ckpt_path}; "
            "set planner.policy_prior=false or value_checkpoint=<path>"
        )
    value = value and value_path is not None
    check_planner(cfg, run.model, run.action_spec, run.env_cfg.id, value)
    check_agent(cfg, run.model, run.action_spec)
    recommended = recommended_horizon_of_run(ckpt_path.parent) if cfg.planner.horizon == "auto" else None
    return {
        "checkpoint": ckpt_path,
        "value_checkpoint": value_path if value or uses_policy_prior(cfg.planner, available=value) else None,
        "terminal_value": value,
        "horizon": planning_horizon(cfg.planner, recommended),
        "device": device,
    }


def lab_planner(cfg: DictConfig) -> DictConfig:
    """The cell's planner node with ``top_k`` filled in from ``elite_fraction`` where it is null
    (and dropped for a planner that keeps no elites)."""
    planner = OmegaConf.create(OmegaConf.to_container(cfg.planner, resolve=True))
    if "top_k" in planner and planner.top_k is None:
        if "top_k" not in constructor_arguments(planner_class(planner)):
            del planner["top_k"]
            return planner
        fraction = cfg.elite_fraction
        ok = isinstance(fraction, (int, float)) and not isinstance(fraction, bool) and 0 < fraction <= 1
        if not ok:
            raise ValueError(f"elite_fraction must be in (0, 1] when planner.top_k is null, got {fraction!r}")
        planner.top_k = (
            max(1, round(fraction * planner.num_candidates)) if isinstance(planner.num_candidates, int) else None
        )
    return planner


def check_lab_cell(cfg: DictConfig) -> dict[str, Any]:
    """Every check of one lab cell; the sweeper runs it on every cell before the first one starts.

    Returns:
        the facts of :func:`check_evaluation_config` and the cell's ``planner`` node
        (``top_k`` filled in).
    """
    planner = lab_planner(cfg)
    checked = cfg.copy()
    with open_dict(checked):
        checked.planner = planner
    facts = check_evaluation_config(checked)
    positive_int(cfg, "timing_steps", allow_zero=True)
    positive_int(cfg, "diagnose.warmup", allow_zero=True)
    positive_int(cfg, "diagnose.stride")
    if cfg.diagnose.profile != "auto" and not Path(cfg.diagnose.profile).expanduser().is_file():
        raise FileNotFoundError(
            f"diagnose.profile={cfg.diagnose.profile!r}: no such file; give auto or a diagnosis.json / results.json"
        )
    return {**facts, "planner": planner}
