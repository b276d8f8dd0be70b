"""Every check of a user's settings, in one place, run before any work starts.

Each job calls its check first (and the checked sweeper calls it on every cell of a
multirun before the first cell runs): :func:`check_train_config` for ``train.py``,
:func:`check_evaluation_config` for ``evaluate.py``, :func:`check_lab_cell` for a
lab cell, :func:`check_diagnose_config` for ``diagnose.py``, :func:`check_forecast_config`
for ``forecast.py``. Each starts with :func:`refuse_unknown_settings`: every key of the
composed config must be declared, one added with ``+`` too (Hydra adds those past the
schema's struct flag). The planner's own settings are checked by building it (its constructor
knows its rules, and knows whether it supports the env's action space), so a new
planner brings its checks with it. ``planner.horizon=auto`` is resolved by
:func:`planning_horizon` alone. No check changes what it checks: a model or a config
handed to one is as it was afterwards.
"""

from __future__ import annotations

import difflib
import json
import os
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from omegaconf import DictConfig, OmegaConf, open_dict

from rssm_mpc import keys
from rssm_mpc.data import episode_lengths, split_episodes
from rssm_mpc.data.envs import check_env_id, check_env_spaces, is_dmc
from rssm_mpc.data.pixels import use_headless_gl
from rssm_mpc.diagnostics.forecast import LATENT_DRAWS
from rssm_mpc.jobs.build import (
    PLANNER_DTYPE_SETTINGS,
    PLANNER_JOB_SETTINGS,
    POLICY_PRIOR_SETTINGS,
    build_env,
    build_model,
    build_planner,
    constructor_arguments,
    env_dims,
    env_kwargs,
    planner_class,
    resolve_device,
    uses_policy_prior,
    uses_terminal_value,
)
from rssm_mpc.jobs.rundir import (
    heldout_data_of_run,
    load_trained_run,
    recommended_horizon_of_run,
    resolve_checkpoints,
)
from rssm_mpc.jobs.schema import (
    DiagnoseJobConf,
    EvaluateJobConf,
    ForecastJobConf,
    LabJobConf,
    TrainJobConf,
    declared_settings,
    free_groups,
    setting_docs,
    setting_rules,
    unknown_settings,
)
from rssm_mpc.loggers import check_logger_settings
from rssm_mpc.models import RSSM, RSSMEnsemble, load_checkpoint
from rssm_mpc.planners.objective import Constraint, Uncertainty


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


def _range_check(rule: str):
    """The check of a range a schema field declares (:data:`rssm_mpc.jobs.schema.RULES`)."""
    return {
        "positive": lambda cfg, path: positive_int(cfg, path),
        "non-negative": lambda cfg, path: positive_int(cfg, path, allow_zero=True),
        "positive number": lambda cfg, path: positive_float(cfg, path),
        "non-negative number": lambda cfg, path: positive_float(cfg, path, allow_zero=True),
        "[0, 1]": lambda cfg, path: in_range(cfg, path, 0.0, 1.0),
        "(0, 1]": lambda cfg, path: in_range(cfg, path, 0.0, 1.0, low_open=True),
    }[rule]


def check_declared_ranges(cfg: DictConfig, schema: type) -> None:
    """Every range the job's ``schema`` declares on its fields (``setting(check=...)``), in field order.

    Raises:
        ValueError: ``train.epochs must be a positive integer, got 0``, ``value.lam must be in [0, 1], got 5``.
    """
    for path, rule, nullable in setting_rules(schema):
        if nullable and OmegaConf.select(cfg, path) is None:
            continue
        _range_check(rule)(cfg, path)


def check_seeds(cfg: DictConfig) -> None:
    """``seed`` and ``eval.first_seed`` (jobs that evaluate): integers in [0, 2**32 - episodes] (numpy and
    gymnasium seeds)."""
    limit = 2**32 - 1
    for path in ("seed", "eval.first_seed"):
        value = OmegaConf.select(cfg, path)
        if value is None:
            continue
        if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= limit:
            raise ValueError(f"{path} must be an integer in [0, {limit}], got {value!r}")
    if "eval" not in cfg:
        return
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


#: Models whose constructor hands the keyword arguments it does not name to each member's constructor
#: (``RSSMEnsemble(**rssm_kwargs)``): the members' class, whose arguments are the group's settings too.
MEMBER_MODELS = {RSSMEnsemble: RSSM}
#: Planner constructor arguments the job gives itself, never a setting of the planner group.
PLANNER_JOB_ARGUMENTS = ("env", "value_module", "policy_module", "constraint")
#: Planner settings that are a mapping of a dataclass's fields.
PLANNER_GROUPS = {"uncertainty": Uncertainty}


def model_settings(model_cfg: DictConfig) -> list[str] | None:
    """The settings the model group takes: its ``_target_``'s constructor arguments (its members' too).

    Returns:
        The setting names, or ``None`` where ``_target_`` names no importable class (building the
        model then says what is wrong with it).
    """
    from hydra.utils import get_object

    try:
        target = model_cfg.get("_target_")
        cls = get_object(target) if isinstance(target, str) else None
    except Exception:  # Hydra raises several error types for a bad path; build_model reports it
        return None
    if not isinstance(cls, type):
        return None
    names = {"_target_"} | constructor_arguments(cls)
    if cls in MEMBER_MODELS:
        names |= constructor_arguments(MEMBER_MODELS[cls])
    return sorted(names)


def planner_settings(planner_cfg: DictConfig) -> list[str]:
    """The settings the planner group takes: the job's own (:data:`~rssm_mpc.jobs.build.PLANNER_JOB_SETTINGS`)
    and its ``_target_``'s constructor arguments under their config names (``iterations`` for ``optim_steps``)."""
    cls = planner_class(planner_cfg)
    config_name = {arg: name for name, arg in cls.config_aliases.items()}
    arguments = constructor_arguments(cls) - set(PLANNER_JOB_ARGUMENTS)
    return sorted({*PLANNER_JOB_SETTINGS, *(config_name.get(arg, arg) for arg in arguments)})


def _group_unknowns(group: str, node, names: Iterable[str], nested: dict[str, type]) -> tuple[list[str], list[str]]:
    """The undeclared keys of a group whose settings are ``names`` (and its declared paths, for suggestions)."""
    declared = [f"{group}.{name}" for name in names]
    unknown = [f"{group}.{key}" for key in node.keys() if key not in names]
    for name, schema in nested.items():
        value = node._get_node(name) if name in node else None
        if isinstance(value, DictConfig):
            unknown += unknown_settings(value, schema, f"{group}.{name}.")
            declared += declared_settings(schema, f"{group}.{name}.")
    return unknown, declared


def nearest_setting(path: str, declared: Iterable[str]) -> str | None:
    """The declared setting ``path`` most likely meant: a close name in its own group (or one that starts
    the same), else a setting of that name in another group (``collect.episodes`` for ``train.episodes``)."""
    group, _, name = path.rpartition(".")
    declared = list(declared)
    siblings = {d.rpartition(".")[2]: d for d in declared if d.rpartition(".")[0] == group}
    match = difflib.get_close_matches(name, list(siblings), n=1)
    match = match or sorted(s for s in siblings if s.startswith(name) or name.startswith(s))[:1]
    if match:
        return siblings[match[0]]
    elsewhere: dict[str, str] = {}
    for d in declared:
        elsewhere.setdefault(d.rpartition(".")[2], d)
    match = difflib.get_close_matches(name, list(elsewhere), n=1, cutoff=0.8)
    return elsewhere[match[0]] if match else None


def refuse_unknown_settings(cfg: DictConfig, schema: type, planner: DictConfig | None = None) -> None:
    """Refuse every key of ``cfg`` that nothing declares, before any other check.

    The schema's groups by :func:`~rssm_mpc.jobs.schema.unknown_settings`; ``model.*`` and ``planner.*`` by
    their ``_target_``'s constructor (:func:`model_settings`, :func:`planner_settings`). Hydra lets a key
    added with ``+`` past the schema's struct flag, so this is what refuses ``+train.epoch=5``.

    Args:
        cfg: the job's composed config.
        schema: its schema (:class:`~rssm_mpc.jobs.schema.TrainJobConf`, ...).
        planner: the planner node to check in place of ``cfg.planner`` (a lab cell's, ``top_k`` resolved).

    Raises:
        ValueError: naming each unknown key, the declared setting nearest to it, and the groups that
            take keys of their own choosing (if any).
    """
    unknown = unknown_settings(cfg, schema)
    declared = declared_settings(schema)
    hints: dict[str, str] = {}  # an argument the config names otherwise: its config name
    classes = []
    if "model" in cfg and isinstance(cfg._get_node("model"), DictConfig):
        names = model_settings(cfg.model)
        if names is not None:
            found, paths = _group_unknowns("model", cfg.model, names, {})
            unknown, declared = unknown + found, declared + paths
        classes.append("model.*")
    planner = cfg.get("planner") if planner is None else planner
    if isinstance(planner, DictConfig):
        found, paths = _group_unknowns("planner", planner, planner_settings(planner), PLANNER_GROUPS)
        unknown, declared = unknown + found, declared + paths
        hints = {f"planner.{arg}": f"planner.{name}" for name, arg in planner_class(planner).config_aliases.items()}
        classes.append("planner.*")
    if not unknown:
        return
    docs = setting_docs(schema)
    named = []
    for path in unknown:
        near = hints.get(path) or nearest_setting(path, declared)
        doc = f" {docs[near]}" if near in docs else ""
        named.append(path + (f" (did you mean {near}?{doc})" if near else ""))
    free = free_groups(schema)
    which = f"only {', '.join(f'{g}.*' for g in free)} take free keys" if free else "no group of it takes free keys"
    by_class = f", {' and '.join(classes)} by the constructor of {'their' if len(classes) > 1 else 'its'} _target_"
    raise ValueError(
        f"{' and '.join(named)}: {'no such setting' if len(unknown) == 1 else 'no such settings'}. Every key of "
        f"this job, one added with + too, must be declared: by {schema.__name__} (rssm_mpc/jobs/schema.py)"
        f"{by_class if classes else ''}; {which}"
    )


def check_job_settings(cfg: DictConfig):
    """The settings every job has (``threads`` by its declared range): ``device`` (resolved and returned), ``seed``."""
    device = resolve_device(cfg.device)
    check_seeds(cfg)
    return device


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


def check_planner(
    cfg: DictConfig, model, action_spec, env_id: str, value: bool, calibrated_later: bool = False
) -> None:
    """The planner group's settings: the job's own (``dtype``, ``terminal_value``, ``horizon``), then the planner's
    constructor on an imagination env of ``model`` (every rule of that planner, named as ``planner.<setting>``).

    Neither ``model`` nor ``cfg`` is changed.

    Args:
        calibrated_later: ``model`` is about to be trained, and its confidence thresholds calibrated after
            training: ``planner.uncertainty.halt_threshold=calibrated`` is checked with a stand-in threshold.
            Otherwise the model must hold the calibrated threshold of the signal.
    """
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
    if calibrated_later and uncertainty.get("halt_threshold") == "calibrated" and model.learned:
        # The thresholds come after training: the planner is checked with a number in their place, on a copy
        # of the planner node (any number passes the threshold's own rule; the signal is checked as before).
        planner = OmegaConf.create(OmegaConf.to_container(planner, resolve=True))
        planner.uncertainty.halt_threshold = 1.0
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
    if calibrated_later and constraint is not None and constraint.get("tighten") and model.learned:
        # The k-step errors are calibrated after training: the margin's settings are checked here, the planner
        # without it.
        node = OmegaConf.to_container(constraint, resolve=True)
        Constraint.of(node)
        constraint = {**node, "tighten": None}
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


def check_collect_settings(cfg: DictConfig) -> None:
    """``collect.*`` (the ones that need the env or the model are checked by :func:`check_train_config`)."""
    if cfg.collect.load_from is None:
        positive_int(cfg, "collect.episodes")
        positive_int(cfg, "collect.frames_per_batch")
    positive_int(cfg, "collect.heldout_episodes")
    positive_int(cfg, "collect.planner_rounds", allow_zero=True)
    if cfg.collect.planner_rounds > 0:
        positive_int(cfg, "collect.planner_episodes")
        positive_int(cfg, "collect.planner_epochs")


#: ``schedule.name`` values.
SCHEDULES = ("one_pass", "online")


def check_schedule(cfg: DictConfig, model=None, action_spec=None) -> None:
    """``schedule.*``: a known schedule; the online loop with what it can run on (a learned model, its own data,
    exploration noise on continuous actions only). With ``model`` and ``action_spec``: the checks needing them."""
    schedule = cfg.schedule
    if schedule.name not in SCHEDULES:
        raise ValueError(f"schedule.name={schedule.name!r}; allowed: {', '.join(SCHEDULES)} (schedule=<name>)")
    if schedule.name != "online":
        return
    if cfg.collect.load_from is not None:
        raise ValueError("collect.load_from: schedule=online collects its own data as it learns; "
                         "train on a saved dataset with schedule=one_pass")  # fmt: skip
    if cfg.collect.planner_rounds > 0:
        raise ValueError(f"collect.planner_rounds={cfg.collect.planner_rounds}: planner rounds belong to "
                         "schedule=one_pass; schedule=online collects with the planner in every iteration")  # fmt: skip
    if model is not None and not model.learned:
        raise ValueError("schedule=online learns a world model as it collects; this model has known dynamics "
                         "(model=oracle): use schedule=one_pass")  # fmt: skip
    if action_spec is not None and action_spec.domain != "continuous" and schedule.exploration_noise > 0:
        raise ValueError(f"schedule.exploration_noise={schedule.exploration_noise}: the noise is for continuous "
                         f"actions; {cfg.env.id}'s are discrete. Set schedule.exploration_noise=0")  # fmt: skip


def check_world_model_training(cfg: DictConfig) -> None:
    """``train.*`` beyond the declared ranges: the window against an episode of ``env``, the overshooting."""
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
    if cfg.train.nonfinite not in NONFINITE:
        raise ValueError(f"train.nonfinite={cfg.train.nonfinite!r}; allowed: {', '.join(NONFINITE)}")


def check_diagnostic_settings(cfg: DictConfig) -> None:
    """``diagnose.*`` of a training run beyond the declared ranges: the rollouts must fit in an episode of ``env``."""
    needed = cfg.diagnose.warmup + cfg.diagnose.max_horizon + 1
    if needed > cfg.env.max_episode_steps:
        raise ValueError(
            f"diagnose.warmup + diagnose.max_horizon + 1 = {needed} exceeds an episode "
            f"(env.max_episode_steps={cfg.env.max_episode_steps})"
        )


def check_value_settings(cfg: DictConfig) -> None:
    """``value.*`` beyond the declared ranges (the terminal value's actor-critic)."""
    per_member = cfg.value.get("per_member", "auto")
    if not (per_member == "auto" or isinstance(per_member, bool)):
        raise ValueError(f"value.per_member={cfg.value.per_member!r}; allowed: auto, true, false")


def check_collection_on(cfg: DictConfig, model, action_spec) -> None:
    """``collect.random_action_scale`` and ``collect.exploration_bonus`` against the env's actions and the model."""
    scale = cfg.collect.random_action_scale
    if not 0.0 < scale <= 1.0:
        raise ValueError(f"collect.random_action_scale must be in (0, 1], got {scale}")
    if scale != 1.0 and action_spec.domain != "continuous":
        raise ValueError(
            f"collect.random_action_scale={scale}: {cfg.env.id}'s actions are discrete; it applies to continuous ones"
        )
    bonus = cfg.collect.exploration_bonus
    if bonus < 0:
        raise ValueError(f"collect.exploration_bonus must be >= 0, got {bonus}")
    if bonus > 0 and "disagreement" not in model.confidence_signals:
        raise ValueError(
            f"collect.exploration_bonus={bonus}: the bonus is the ensemble's disagreement, which "
            f"{type(model).__name__} does not give; use model=rssm_ensemble (or exploration_bonus=0)"
        )


def check_env(env: DictConfig) -> None:
    """The env group: an id gymnasium knows, the settings of a file measured on another task refused, a time limit,
    the simulator installed, and spaces the package plans over (:func:`~rssm_mpc.data.envs.check_env_spaces`)."""
    if env.get("from_pixels") and is_dmc(env.id):
        use_headless_gl()  # before anything imports dm_control, which picks its renderer then
    check_env_id(env.id)
    if not is_dmc(env.id) and int(env.get("action_repeat") or 1) != 1:
        raise ValueError(
            f"env.action_repeat={env.action_repeat}: repeating actions is supported on DeepMind Control tasks "
            "(env=dmc); a gymnasium task takes 1"
        )
    if env.get("settings_for") is not None and env.id != env.settings_for:
        raise ValueError(
            f"env.id={env.id}: env={env.name} holds the settings measured on {env.settings_for} (its episode length, "
            f"its planner); for another task use env=gym env.id={env.id}, which reads them from the task"
        )
    if env.max_episode_steps is None:
        raise ValueError(
            f"env.id={env.id} has no time limit registered with gymnasium; set env.max_episode_steps=<steps>"
        )
    check_env_spaces(env.id, **env_kwargs(env))


def check_pixels(cfg: DictConfig) -> None:
    """``env.from_pixels=true``: a model that reads frames, and no setting that reads a state dimension."""
    if not cfg.env.get("from_pixels"):
        return
    if "image_shape" not in cfg.model:
        name = str(cfg.model.get("_target_") or "").rsplit(".", 1)[-1] or "this model"
        raise ValueError(
            f"env.from_pixels=true: {name} reads the state, not frames; plan from pixels with a learned model "
            "that has convolutions (model=rssm or model=rssm_ensemble)"
        )
    if cfg.get("constraint") is not None and cfg.constraint.get("index") is not None:
        raise ValueError(
            f"constraint.index={cfg.constraint.index}: with env.from_pixels=true the observation is a frame, "
            "with no state dimension to limit; constraints need the state (env.from_pixels=false)"
        )


def check_train_config(cfg: DictConfig) -> dict[str, Any]:
    """Check every setting of a training run; returns facts derived on the way (dims, device, action spec).

    Raises:
        ValueError: naming the setting and what is allowed.
    """
    refuse_unknown_settings(cfg, TrainJobConf)
    check_env(cfg.env)
    check_pixels(cfg)
    check_declared_ranges(cfg, TrainJobConf)
    device = resolve_device(cfg.device)
    check_collect_settings(cfg)
    check_schedule(cfg)
    check_world_model_training(cfg)
    check_diagnostic_settings(cfg)
    check_logger_settings(cfg.logger.backend, cfg.logger.mode)
    check_seeds(cfg)
    check_resume_setting(cfg, paths=True)
    check_value_settings(cfg)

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
    value = uses_terminal_value(cfg.planner, action_spec) and model.learned
    check_planner(cfg, model, action_spec, cfg.env.id, value, calibrated_later=True)
    check_collection_on(cfg, model, action_spec)
    check_schedule(cfg, model, action_spec)
    check_agent(cfg, model, action_spec)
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
    """Checks of a planning job on a saved model (``scripts/evaluate.py``).

    Loads the checkpoint (small) to check the planner on the model it will plan with.

    Returns:
        ``checkpoint`` and ``value_checkpoint`` (``None`` without a terminal value) paths, ``horizon``
        (``planner.horizon`` resolved) and ``device``.

    Raises:
        ValueError, FileNotFoundError: naming the setting and what is allowed.
    """
    refuse_unknown_settings(cfg, EvaluateJobConf)
    check_declared_ranges(cfg, EvaluateJobConf)
    return check_planning_on_checkpoint(cfg)


def check_planning_on_checkpoint(cfg: DictConfig) -> dict[str, Any]:
    """The checks of :func:`check_evaluation_config` after the unknown keys and the declared ranges (a lab
    cell's too)."""
    check_logger_settings(cfg.logger.backend, cfg.logger.mode)
    device = check_job_settings(cfg)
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
    used = value or uses_policy_prior(cfg.planner, available=value)
    if value_path is not None and used:
        load_trained_run(ckpt_path, value_path)  # a value of another model is refused now, naming both files
    elif value_path is not None and cfg.value_checkpoint not in (None, "auto"):
        raise ValueError(
            f"value_checkpoint={cfg.value_checkpoint}: given, but this planner would not use it "
            f"(planner.terminal_value={cfg.planner.terminal_value}, and no proposals from its actor); set "
            "planner.terminal_value=true, or leave value_checkpoint out"
        )
    check_planner(cfg, run.model, run.action_spec, run.env_cfg.id, value)
    check_agent(cfg, run.model, run.action_spec)
    recommended = recommended_horizon_of_run(ckpt_path.parent) if cfg.planner.horizon == "auto" else None
    return {
        "checkpoint": ckpt_path,
        "value_checkpoint": value_path if used else None,
        "terminal_value": value,
        "horizon": planning_horizon(cfg.planner, recommended),
        "device": device,
    }


def lab_planner(cfg: DictConfig) -> DictConfig:
    """The cell's planner node with ``top_k`` filled in from ``elite_fraction`` where it is null
    (and dropped for a planner that keeps no elites)."""
    planner = OmegaConf.create(OmegaConf.to_container(cfg.planner, resolve=True))
    if "top_k" in planner and planner.top_k is None:
        if not _keeps_elites(planner):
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


def _keeps_elites(planner_cfg: DictConfig) -> bool:
    """Whether the planner's constructor takes ``top_k`` (the lab's ``planner.top_k: null`` is for those)."""
    return "top_k" in constructor_arguments(planner_class(planner_cfg))


def cell_origin(overrides: Sequence[str], sweeper: DictConfig | None) -> Callable[[str], str]:
    """Where each of a lab cell's overrides comes from, by its text: ``the grid`` (the grid's extra cell that this
    cell is), ``the sweep`` (a setting the grid sweeps, ``hydra.sweeper.params``: the grid's values, or the
    command line's where it sweeps that setting too) or ``the command line``."""
    swept = set((sweeper.get("params") or {}) if sweeper is not None else ())
    extra: set[str] = set()
    for cell in (sweeper.get("extra_cells") or []) if sweeper is not None else []:
        cell = list(cell)
        if len(cell) > len(extra) and list(overrides[-len(cell) :]) == cell:
            extra = set(cell)  # the sweeper puts an extra cell's own overrides last

    def origin(override: str) -> str:
        if override in extra:
            return "the grid"
        return "the sweep" if override.lstrip("+~").partition("=")[0] in swept else "the command line"

    return origin


def lab_cell_planner(
    cfg: DictConfig, overrides: Sequence[str], sweeper: DictConfig | None
) -> tuple[DictConfig, str]:
    """The config a lab cell plans with and the line saying which planner settings, from where: the run's own
    planner settings (its checkpoint's), or with ``planner=<name>`` that group's defaults; the grid's
    ``grid_planner`` settings on top; the cell's ``planner.<setting>=`` overrides on top of those
    (:func:`~rssm_mpc.jobs.evaluate.with_run_planner`).

    A checkpoint that is not there leaves the composed planner group in place: the other settings are checked
    as usual, and the checkpoint's own check names what is missing.
    """
    from rssm_mpc.jobs.evaluate import planner_choice, with_run_planner  # evaluate.py imports this module

    metadata: dict = {}
    if not OmegaConf.is_missing(cfg, "checkpoint"):
        try:
            checkpoint, _ = resolve_checkpoints(cfg.checkpoint, None)
        except FileNotFoundError:
            pass
        else:
            metadata = load_checkpoint(checkpoint)[1]
    grid = OmegaConf.to_container(cfg.grid_planner, resolve=True) if cfg.get("grid_planner") else {}
    trained = (metadata.get("config") or {}).get("planner")
    base = cfg.planner if planner_choice(overrides) is not None or not trained else OmegaConf.create(trained)
    if grid.get("top_k", "") is None and not _keeps_elites(base):
        del grid["top_k"]  # a grid's top_k: null (elites from elite_fraction) is for the planners that keep elites
    defaults = f"the planner group's defaults ({cfg.planner.name}; the checkpoint records no planner of its run)"
    return with_run_planner(cfg, metadata, overrides, on_top=("the grid", grid),
                            origin=cell_origin(overrides, sweeper), defaults=defaults)  # fmt: skip


def check_lab_cell(
    cfg: DictConfig, overrides: Sequence[str] | None = None, sweeper: DictConfig | None = None
) -> dict[str, Any]:
    """Every check of one lab cell, on the planner settings it will plan with (:func:`lab_cell_planner`); the
    sweeper runs it on every cell before the first one starts.

    Args:
        cfg: the cell's composed config.
        overrides: the cell's overrides; by default those its ``hydra`` node records (``hydra.overrides.task``,
            as in a sweeper's check), none without one.
        sweeper: the sweep's ``hydra.sweeper`` node (the grid), to say which settings are the grid's; by default
            the ``hydra`` node's.

    Returns:
        the facts of :func:`check_evaluation_config`, the cell's ``planner`` node (``top_k`` filled in) and
        ``planner_source``, the line saying which planner settings the cell plans with and where they come from.
    """
    hydra = cfg.hydra if "hydra" in cfg else None
    if overrides is None:
        overrides = list(hydra.overrides.task) if hydra is not None else []
    if sweeper is None and hydra is not None:
        sweeper = hydra.sweeper
    cfg, source = lab_cell_planner(cfg, overrides, sweeper)
    keyed = cfg.planner
    if keyed.get("top_k", "") is None and not _keeps_elites(keyed):
        # top_k: null (elites from elite_fraction) is dropped for a planner that keeps no elites.
        keyed = OmegaConf.masked_copy(keyed, [key for key in keyed if key != "top_k"])
    refuse_unknown_settings(cfg, LabJobConf, planner=keyed)
    check_declared_ranges(cfg, LabJobConf)
    planner = lab_planner(cfg)
    checked = cfg.copy()
    with open_dict(checked):
        checked.planner = planner
    facts = check_planning_on_checkpoint(checked)
    if cfg.diagnose.profile != "auto" and not Path(cfg.diagnose.profile).expanduser().is_file():
        raise FileNotFoundError(
            f"diagnose.profile={cfg.diagnose.profile!r}: no such file; give auto or a diagnosis.json / results.json"
        )
    return {**facts, "planner": planner, "planner_source": source}


def check_data_fits_model(model, meta: dict, data, provenance: dict, data_path: Path) -> None:
    """Raise a ``ValueError`` naming both envs when the episodes' observations or actions do not fit the model."""
    obs_dim, action_dim = (
        data.get(keys.OBSERVATION).shape[-1],
        data.get(keys.ACTION).reshape(data.shape[0], -1).shape[-1],
    )
    expected = (getattr(model, "obs_dim", obs_dim), getattr(model, "action_dim", action_dim))
    if (obs_dim, action_dim) != expected:
        raise ValueError(
            f"data={data_path}: its episodes ({provenance.get('env_id', 'unknown env')}) have {obs_dim}-dim "
            f"observations and {action_dim}-dim actions; the checkpoint's model "
            f"({meta.get('env', {}).get('id', 'unknown env')}) takes {expected[0]} and {expected[1]}: "
            "give data= of the env the model was trained on"
        )


def _saved_model_and_data(cfg: DictConfig) -> tuple[Path, Path]:
    """A diagnose or forecast job's checkpoint and episodes (``data=auto``: the held-out ones of its run)."""
    ckpt_path, _ = resolve_checkpoints(cfg.checkpoint, None)
    data_path = heldout_data_of_run(ckpt_path.parent) if cfg.data == "auto" else Path(cfg.data).expanduser()
    return ckpt_path, data_path


def check_diagnose_config(cfg: DictConfig) -> dict[str, Any]:
    """Every setting of ``scripts/diagnose.py`` (the episodes against the model: :func:`check_data_fits_model`,
    once both are loaded).

    Returns:
        ``device``, and the ``checkpoint`` and ``data`` paths.

    Raises:
        ValueError, FileNotFoundError: naming the setting and what is allowed.
    """
    refuse_unknown_settings(cfg, DiagnoseJobConf)
    check_declared_ranges(cfg, DiagnoseJobConf)
    device = check_job_settings(cfg)
    ckpt_path, data_path = _saved_model_and_data(cfg)
    return {"device": device, "checkpoint": ckpt_path, "data": data_path}


def read_forecast_calibration(path: Path, cfg: DictConfig, checkpoint: Path) -> dict:
    """The fitted calibration of an earlier forecast run (its ``forecast.json``, or the folder holding it),
    checked against this run's checkpoint and rollouts (the factors scale the spread of that model's
    ``members x samples`` rollouts)."""
    if path.is_dir():
        path = path / "forecast.json"
    if not path.is_file():
        raise ValueError(f"calibration={path}: no such file (give a forecast run's forecast.json)")
    fitted = json.loads(path.read_text()).get("calibration")
    if not fitted:
        raise ValueError(f"calibration={path}: it holds no fitted calibration (run the forecast with calibrate=true)")
    fitted["levels"] = [float(c) for c in fitted["levels"]]
    if fitted.get("samples") != cfg.samples:
        raise ValueError(
            f"calibration={path} was fitted with samples={fitted.get('samples')}; this run has "
            f"samples={cfg.samples}: use the same (the factors scale that many rollouts' spread)"
        )
    if fitted.get("latent_draws", "both") != cfg.latent_draws:
        raise ValueError(
            f"calibration={path} was fitted with latent_draws={fitted.get('latent_draws', 'both')}; this run has "
            f"latent_draws={cfg.latent_draws}: use the same (the factors scale those draws' spread)"
        )
    if fitted.get("checkpoint") not in (None, str(checkpoint.resolve())):
        raise ValueError(f"calibration={path} was fitted for {fitted['checkpoint']}, not checkpoint={checkpoint}: "
                         "a calibration holds for the model it was fitted on")  # fmt: skip
    # A fit made by the job covers both of its horizons; one read from a file may be shorter.
    if max(cfg.horizon, cfg.coverage_horizon if cfg.coverage else 0) > fitted["horizon"]:
        raise ValueError(
            f"horizon={cfg.horizon}, coverage_horizon={cfg.coverage_horizon}: the calibration {cfg.calibration} "
            f"was fitted for {fitted['horizon']} steps; forecast at most that many"
        )
    return fitted


def check_forecast_config(cfg: DictConfig) -> dict[str, Any]:
    """Every setting of ``scripts/forecast.py`` that needs no episodes (those: :func:`check_forecast_fits`).

    Returns:
        ``device``; the ``checkpoint`` and ``data`` paths; ``calibration``, the fit read from
        ``calibration=<forecast.json>`` (or ``None``); ``fit``, whether the job fits its own.

    Raises:
        ValueError, FileNotFoundError: naming the setting and what is allowed.
    """
    refuse_unknown_settings(cfg, ForecastJobConf)
    check_declared_ranges(cfg, ForecastJobConf)
    if cfg.latent_draws not in LATENT_DRAWS:
        raise ValueError(f"latent_draws={cfg.latent_draws!r}: allowed {', '.join(LATENT_DRAWS)}")
    device = check_job_settings(cfg)
    ckpt_path, data_path = _saved_model_and_data(cfg)
    fitted = None
    if cfg.calibration is not None:
        fitted = read_forecast_calibration(Path(cfg.calibration).expanduser(), cfg, ckpt_path)
    return {
        "device": device,
        "checkpoint": ckpt_path,
        "data": data_path,
        "calibration": fitted,
        "fit": bool(cfg.calibrate and cfg.coverage and fitted is None),
    }


def check_forecast_fits(cfg: DictConfig, facts: dict, model, meta: dict, data, provenance: dict) -> list:
    """The forecast's settings against the loaded model and episodes (``facts``: :func:`check_forecast_config`'s).

    Returns:
        The episodes (``split_episodes(data)``).
    """
    ckpt_path, data_path = facts["checkpoint"], facts["data"]
    if not getattr(model, "learned", False):
        raise ValueError(f"checkpoint={ckpt_path}: a known-dynamics model has nothing to forecast with uncertainty")
    check_data_fits_model(model, meta, data, provenance, data_path)
    episodes = split_episodes(data)
    if not 0 <= cfg.episode < len(episodes):
        raise ValueError(f"episode={cfg.episode}: the data holds episodes 0..{len(episodes) - 1}")
    steps = episodes[cfg.episode].shape[0]
    if cfg.start + cfg.horizon >= steps:
        raise ValueError(
            f"start={cfg.start} + horizon={cfg.horizon} must stay inside episode {cfg.episode} ({steps} steps): "
            f"start + horizon <= {steps - 1}"
        )
    if facts["fit"] and len(episodes) < 2:
        raise ValueError(
            f"calibrate=true fits on half of the episodes and checks on the other half; {data_path} holds "
            f"{len(episodes)} (calibrate=false, or more held-out episodes)"
        )
    return episodes
