"""Typed schemas of the jobs' configs (Hydra structured configs), registered in Hydra's ConfigStore.

Each primary config in ``configs/`` names its schema first in its defaults list
(``train_schema``, ``evaluate_schema``, ``lab_schema``, ``diagnose_schema``, ``forecast_schema``),
so Hydra rejects a wrong type (``train.epochs=abc``, ``seed=abc``) or an unknown key without
``+`` (``train.epoch=5``) when it composes the config, before any code of ours runs.

A key added with ``+`` (``+train.epoch=5``) passes composition: Hydra adds it with the config's
struct flag lifted (``OmegaConf.update(..., force_add=True)``), so the schema alone cannot refuse it.
:func:`unknown_settings` finds such keys by walking the schema's dataclass fields; every job's check
(:mod:`rssm_mpc.jobs.checks`) calls it first. A field made with :func:`setting` declares its range
(``check="positive"``) and a one-line doc: the checks apply the ranges (``check_declared_ranges``) and
quote the doc when they suggest the setting a typo meant. What a schema cannot express (rules across
settings, a range that holds only with another setting, sizes against the data) the checks test by hand.
The ``model`` and ``planner`` groups stay open here: their settings are their class's constructor
arguments, which the checks read.

The common settings (``seed``, ``device``, ``threads``; a planning job's ``progress``, ``resume``
and ``logger``) are declared once, in :class:`JobConf` and :class:`PlanningJobConf`. The yaml files
keep the documented defaults; the schemas give the types.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, OmegaConf

from rssm_mpc.data.envs import dmc_action_repeat, dmc_id, dmc_time_limit, env_name, time_limit

#: The ranges a field's ``check`` may declare (checked by :func:`rssm_mpc.jobs.checks.check_declared_ranges`).
RULES = ("positive", "non-negative", "positive number", "non-negative number", "[0, 1]", "(0, 1]")


def setting(default: Any = MISSING, *, check: str | None = None, doc: str = "") -> Any:
    """A schema field with its range (``check``, one of :data:`RULES`; ``None``: none) and a one-line ``doc``.

    A field typed ``Optional`` may also be null whatever its range.
    """
    if check is not None and check not in RULES:
        raise ValueError(f"setting: check={check!r}; allowed: {', '.join(RULES)}")
    return field(default=default, metadata={"check": check, "doc": doc})


@dataclass
class EnvConf:
    """The ``env`` group (``configs/env/<name>.yaml``)."""

    name: str = MISSING  # the run directory's and the logger group's name
    id: str = MISSING  # the gymnasium id
    max_episode_steps: int = setting(check="positive", doc="the episodes' time limit (env=gym: gymnasium's)")
    terminates: bool = False  # episodes end on failure (the model learns to predict it)
    oracle: Optional[str] = None  # the known-dynamics model class (model=oracle), if the env has one
    settings_for: Optional[str] = None  # the id a file's measured settings are for (env=pendulum: Pendulum-v1)
    domain: Optional[str] = None  # env=dmc: the suite's domain (cartpole, reacher, cup, ...)
    task: Optional[str] = None  # env=dmc: the domain's task (swingup, easy, catch, ...)
    action_repeat: int = setting(1, check="positive", doc="each action repeated this many env steps (env=dmc)")
    from_pixels: bool = False  # the observation is the rendered frame (image_size square, RGB), not the state
    image_size: int = setting(64, check="positive", doc="frames are resized to this many pixels square")


@dataclass
class CollectConf:
    episodes: int = MISSING
    heldout_episodes: int = MISSING
    frames_per_batch: int = MISSING
    load_from: Optional[str] = None
    planner_rounds: int = 0
    planner_episodes: int = MISSING
    planner_epochs: int = MISSING
    exploration_bonus: float = 0.0
    random_action_scale: float = 1.0


@dataclass
class ScheduleConf:
    """The ``schedule`` group: one pass (random data, then the model, the value, planning) or online."""

    name: str = setting("one_pass", doc="one_pass | online")
    seed_episodes: int = setting(5, check="positive", doc="online: random-policy episodes before the first iteration")
    heldout_episodes: int = setting(3, check="positive", doc="online: random episodes never trained on")
    env_steps: int = setting(100_000, check="positive", doc="online: the budget of env steps (seed episodes included)")
    episodes_per_iteration: int = setting(1, check="positive", doc="online: episodes the agent collects per iteration")
    train_ratio: float = setting(0.5, check="non-negative number", doc="online: model updates per collected step")
    value_ratio: float = setting(0.25, check="non-negative number", doc="online: actor-critic updates per step")
    exploration_noise: float = setting(0.3, check="non-negative number",
                                       doc="online: std of the collecting agent's action noise, x half the range")


@dataclass
class OvershootingConf:
    enabled: bool = False
    distance: int = MISSING
    weight: float = MISSING


@dataclass
class TrainConf:
    epochs: int = setting(check="positive", doc="one epoch samples as many steps as the dataset holds")
    updates_per_epoch: Optional[int] = setting(None, check="positive", doc="null: ceil(frames / (batch x seq_len))")
    batch_size: int = setting(check="positive", doc="windows per update")
    seq_len: int = setting(check="positive", doc="steps per window (at least 2); windows never cross an episode")
    lr: float = setting(check="positive number", doc="Adam's learning rate")
    grad_clip: float = setting(check="positive number", doc="largest global gradient norm")
    checkpoint_every: int = setting(5, check="positive", doc="save the resumable state every this many epochs")
    nonfinite: str = setting("raise", doc="a non-finite loss or gradient: raise | skip (that update)")
    kl_balance: float = setting(check="[0, 1]", doc="share of the KL gradient that trains the prior")
    free_nats: float = setting(check="non-negative number", doc="KL below this (per step) is not penalised")
    obs_weight: float = setting(check="non-negative number", doc="weight of the observation loss")
    reward_weight: float = setting(check="non-negative number", doc="weight of the reward loss")
    kl_weight: float = setting(check="non-negative number", doc="weight of the KL loss")
    overshooting: OvershootingConf = field(default_factory=OvershootingConf)


@dataclass
class ValueConf:
    updates: int = setting(check="positive", doc="gradient updates of the actor-critic")
    horizon: int = setting(check="positive", doc="imagined steps per update")
    batch_size: int = setting(check="positive", doc="imagined trajectories per update")
    gamma: float = setting(check="(0, 1]", doc="discount (the planner's)")
    lam: float = setting(check="[0, 1]", doc="TD(lambda)")
    actor_lr: float = setting(check="positive number", doc="the actor's learning rate")
    critic_lr: float = setting(check="positive number", doc="the critic's learning rate")
    entropy_weight: float = setting(check="non-negative number", doc="weight of the actor's entropy bonus")
    target_tau: float = setting(check="(0, 1]", doc="Polyak rate of the target critic")
    hidden_size: int = setting(check="positive", doc="width of the actor's and the critic's hidden layers")
    per_member: Any = setting("auto", doc="ensembles: one actor-critic per member (auto | true | false)")


@dataclass
class EvalConf:
    enabled: bool = True
    episodes: int = setting(check="positive", doc="seeded evaluation episodes")
    first_seed: int = MISSING
    random_baseline: bool = True
    save_episodes: bool = False
    batch_episodes: Optional[int] = setting(None, check="positive", doc="episodes stepped together; null: all")
    every: Optional[int] = setting(None, check="positive", doc="schedule=online: env steps between evaluations")


@dataclass
class DiagnoseConf:
    max_horizon: int = setting(check="positive", doc="longest open-loop rollout of the compound-error report")
    warmup: int = setting(check="non-negative", doc="real steps filtered before the first start point")
    stride: int = setting(check="positive", doc="steps between start points within an episode")
    interval: int = setting(0, check="non-negative", doc="also diagnose every this many epochs (0: at the end)")
    calibration_quantile: float = setting(0.99, check="(0, 1]", doc="the confidence thresholds' quantile")


@dataclass
class ConstraintConf:
    index: Optional[int] = None
    limit: Optional[float] = None
    mode: str = "feasibility"
    weight: float = 10.0
    action_change: Optional[float] = None
    tighten: Optional[str] = None  # null | calibrated | growth: the limit kept with a margin of the model's error
    confidence: float = 0.9  # the quantile of the model's k-step errors the margin is, in (0, 1)


@dataclass
class AgentConf:
    safe: bool = False
    signal: Optional[str] = None
    steps: int = 4
    surprise: bool = True


@dataclass
class LoggerConf:
    backend: str = MISSING
    mode: str = "offline"
    project: str = "rssm_mpc"
    group: Optional[str] = None


@dataclass
class JobConf:
    """The settings of every job."""

    seed: int = setting(doc="seeds torch, numpy and the env resets")
    device: str = setting("auto", doc="auto (CUDA if present, else CPU) | cpu | cuda | cuda:N")
    threads: Optional[int] = setting(None, check="positive", doc="torch CPU threads; null: torch's default")


@dataclass
class PlanningJobConf(JobConf):
    """The settings of every job that plans (train, evaluate, a lab cell): progress bars, resuming, logging."""

    progress: bool = True
    resume: Optional[str] = None
    logger: LoggerConf = field(default_factory=LoggerConf)


@dataclass
class TrainJobConf(PlanningJobConf):
    """``configs/config.yaml`` (``scripts/train.py``)."""

    env: EnvConf = field(default_factory=EnvConf)
    model: Any = MISSING
    planner: Any = MISSING
    overwrite: bool = False
    schedule: ScheduleConf = field(default_factory=ScheduleConf)
    collect: CollectConf = field(default_factory=CollectConf)
    train: TrainConf = field(default_factory=TrainConf)
    value: ValueConf = field(default_factory=ValueConf)
    eval: EvalConf = field(default_factory=EvalConf)
    diagnose: DiagnoseConf = field(default_factory=DiagnoseConf)
    agent: AgentConf = field(default_factory=AgentConf)
    constraint: ConstraintConf = field(default_factory=ConstraintConf)


@dataclass
class EvaluateJobConf(PlanningJobConf):
    """``configs/evaluate.yaml`` (``scripts/evaluate.py``)."""

    planner: Any = MISSING
    checkpoint: str = MISSING
    value_checkpoint: Optional[str] = "auto"
    eval: EvalConf = field(default_factory=EvalConf)
    agent: AgentConf = field(default_factory=AgentConf)
    constraint: ConstraintConf = field(default_factory=ConstraintConf)


@dataclass
class LabDiagnoseConf:
    profile: str = "auto"
    warmup: int = setting(check="non-negative", doc="real steps filtered before the first start point")
    stride: int = setting(check="positive", doc="steps between start points within an episode")


@dataclass
class LabJobConf(PlanningJobConf):
    """``configs/sweep_planner.yaml`` (``scripts/sweep_planner.py``, one cell)."""

    progress: bool = False
    planner: Any = MISSING
    # The planner settings a grid fixes for every cell (configs/grid/*.yaml), over each cell's planner (the run's,
    # or planner=<name>'s) and under its overrides; its keys are checked as the planner's.
    grid_planner: Any = field(default_factory=dict)
    checkpoint: str = MISSING
    value_checkpoint: Optional[str] = "auto"
    elite_fraction: float = MISSING
    timing_steps: int = setting(check="non-negative", doc="planning steps timed on their own (batch 1)")
    eval: EvalConf = field(default_factory=EvalConf)
    diagnose: LabDiagnoseConf = field(default_factory=LabDiagnoseConf)
    agent: AgentConf = field(default_factory=AgentConf)
    constraint: ConstraintConf = field(default_factory=ConstraintConf)


@dataclass
class DiagnoseJobConf(JobConf):
    """``configs/diagnose.yaml`` (``scripts/diagnose.py``)."""

    checkpoint: str = MISSING
    data: str = "auto"
    max_horizon: int = setting(check="positive", doc="longest open-loop rollout")
    warmup: int = setting(check="non-negative", doc="real steps filtered before the first start point")
    stride: int = setting(check="positive", doc="steps between start points within an episode")
    sample: bool = True


@dataclass
class ForecastJobConf(JobConf):
    """``configs/forecast.yaml`` (``scripts/forecast.py``)."""

    checkpoint: str = MISSING
    data: str = "auto"
    episode: int = 0
    start: int = setting(check="non-negative", doc="forecast from this step")
    horizon: int = setting(check="positive", doc="steps forecast")
    samples: int = setting(check="positive", doc="latent draws per member")
    latent_draws: str = "both"
    coverage: bool = True
    calibrate: bool = True
    calibration: Optional[str] = None
    coverage_horizon: int = setting(check="positive", doc="steps ahead measured")
    warmup: int = setting(check="non-negative", doc="coverage: real steps filtered before the first start point")
    stride: int = setting(check="positive", doc="coverage: steps between start points")
    fit_stride: int = setting(1, check="positive", doc="calibrate: steps between the start points fitted on")


SCHEMAS = {
    "train_schema": TrainJobConf,
    "evaluate_schema": EvaluateJobConf,
    "lab_schema": LabJobConf,
    "diagnose_schema": DiagnoseJobConf,
    "forecast_schema": ForecastJobConf,
}


#: Keys Hydra keeps beside a job's own settings (the ``hydra`` node of a sweep cell's config before it runs).
HYDRA_KEYS = ("hydra",)


def _field_type(hint: Any) -> Any:
    """``hint`` without ``Optional``: the type a field holds when it is set."""
    if typing.get_origin(hint) is typing.Union:
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return args[0] if len(args) == 1 else Any
    return hint


def _fields(schema: type) -> dict[str, Any]:
    """A dataclass's field names and their resolved types (this module's annotations are strings)."""
    hints = typing.get_type_hints(schema)
    return {f.name: _field_type(hints[f.name]) for f in dataclasses.fields(schema)}


def free_groups(schema: type, prefix: str = "") -> list[str]:
    """The dotted paths of ``schema``'s groups that take keys of their own choosing (fields typed ``Dict``)."""
    found = []
    for name, kind in _fields(schema).items():
        if dataclasses.is_dataclass(kind):
            found += free_groups(kind, f"{prefix}{name}.")
        elif typing.get_origin(kind) is dict or kind is dict:
            found.append(f"{prefix}{name}")
    return found


def declared_settings(schema: type, prefix: str = "") -> list[str]:
    """The dotted path of every setting ``schema`` declares, the nested groups' settings among them.

    >>> declared_settings(OvershootingConf, "train.overshooting.")
    ['train.overshooting.enabled', 'train.overshooting.distance', 'train.overshooting.weight']
    """
    paths = []
    for name, kind in _fields(schema).items():
        paths.append(f"{prefix}{name}")
        if dataclasses.is_dataclass(kind):
            paths += declared_settings(kind, f"{prefix}{name}.")
    return paths


def setting_rules(schema: type, prefix: str = "") -> list[tuple[str, str, bool]]:
    """Every range ``schema`` declares (its nested groups' too): ``(path, rule, nullable)``, in field order.

    >>> setting_rules(LabDiagnoseConf, "diagnose.")
    [('diagnose.warmup', 'non-negative', False), ('diagnose.stride', 'positive', False)]
    """
    hints = typing.get_type_hints(schema)
    rules = []
    for f in dataclasses.fields(schema):
        kind = _field_type(hints[f.name])
        if dataclasses.is_dataclass(kind):
            rules += setting_rules(kind, f"{prefix}{f.name}.")
        elif f.metadata.get("check"):
            nullable = typing.get_origin(hints[f.name]) is typing.Union and type(None) in typing.get_args(hints[f.name])
            rules.append((f"{prefix}{f.name}", f.metadata["check"], nullable))
    return rules


def setting_docs(schema: type, prefix: str = "") -> dict[str, str]:
    """The one-line doc of every setting of ``schema`` that has one (its nested groups' too), by path."""
    docs = {}
    for name, kind in _fields(schema).items():
        if dataclasses.is_dataclass(kind):
            docs.update(setting_docs(kind, f"{prefix}{name}."))
    for f in dataclasses.fields(schema):
        if f.metadata.get("doc"):
            docs[f"{prefix}{f.name}"] = f.metadata["doc"]
    return docs


def unknown_settings(cfg: Any, schema: type, prefix: str = "") -> list[str]:
    """The dotted paths of ``cfg``'s keys that the dataclass ``schema`` does not declare.

    Walks the nested dataclass fields. A field typed ``Any`` or ``Dict`` holds keys the schema does not
    name (the ``model`` and ``planner`` groups, whose keys the checks read from their class), so its
    keys are not walked. The top-level ``hydra`` node of a sweep cell's config is Hydra's own.

    Args:
        cfg: a composed config (``DictConfig``) or a mapping.
        schema: the dataclass that declares ``cfg``'s keys.
        prefix: the path of ``cfg`` within the job's config (``"train."``).

    Returns:
        The undeclared keys' paths (``["train.epoch"]``), in ``cfg``'s order; empty when every key is declared.

    >>> from omegaconf import OmegaConf
    >>> unknown_settings(OmegaConf.create({"enabled": True, "distanse": 3}), OvershootingConf, "train.overshooting.")
    ['train.overshooting.distanse']
    """
    from omegaconf import DictConfig

    fields = _fields(schema)
    unknown = []
    for key in cfg.keys():
        if not prefix and key in HYDRA_KEYS:
            continue
        if key not in fields:
            unknown.append(f"{prefix}{key}")
            continue
        # The node itself, unresolved: an interpolation or a missing value is no group to walk.
        node = cfg._get_node(key) if isinstance(cfg, DictConfig) else cfg[key]
        if dataclasses.is_dataclass(fields[key]) and (isinstance(node, (DictConfig, dict))):
            unknown += unknown_settings(node, fields[key], f"{prefix}{key}.")
    return unknown


#: Resolvers the env group's files use: ``${rssm_env_name:${env.id}}`` (a run-directory name from the id),
#: ``${rssm_time_limit:${env.id}}`` (gymnasium's registered time limit of the id), and for DeepMind Control
#: ``${rssm_dmc_id:${env.domain},${env.task}}``, ``${rssm_action_repeat:${env.domain}}`` (PlaNet's) and
#: ``${rssm_dmc_time_limit:${env.action_repeat}}`` (agent steps of a 1,000-step episode); the model group's
#: ``${rssm_image_shape:${env.from_pixels},${env.image_size}}`` (``[3, size, size]`` from pixels, else null).
RESOLVERS = {"rssm_env_name": env_name, "rssm_time_limit": time_limit, "rssm_dmc_id": dmc_id,
             "rssm_action_repeat": dmc_action_repeat, "rssm_dmc_time_limit": dmc_time_limit,
             "rssm_image_shape": lambda from_pixels, size: [3, int(size), int(size)] if from_pixels else None}


def register() -> None:
    """Store the schemas in Hydra's ConfigStore and the env resolvers in OmegaConf (idempotent; done when
    :mod:`rssm_mpc.jobs` is imported)."""
    store = ConfigStore.instance()
    for name, node in SCHEMAS.items():
        store.store(name=name, node=node)
    for name, resolver in RESOLVERS.items():
        OmegaConf.register_new_resolver(name, resolver, replace=True)


register()
