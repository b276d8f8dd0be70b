"""Typed schemas of the jobs' configs (Hydra structured configs), registered in Hydra's ConfigStore.

Each primary config in ``configs/`` names its schema first in its defaults list
(``train_schema``, ``evaluate_schema``, ``lab_schema``, ``diagnose_schema``), so
Hydra rejects a wrong type (``train.epochs=abc``, ``seed=abc``) or an unknown key
(``train.epoch=5``) when it composes the config, before any code of ours runs.
What a schema cannot express (ranges, rules across settings, sizes against the
data) is checked by :mod:`rssm_mpc.jobs.checks`. The ``env``, ``model`` and
``planner`` groups stay open here: their settings differ per env, model and
planner, and the model's and planner's constructors check them.

The yaml files keep the documented defaults; the schemas give the types.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING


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
class OvershootingConf:
    enabled: bool = False
    distance: int = MISSING
    weight: float = MISSING


@dataclass
class TrainConf:
    epochs: int = MISSING
    updates_per_epoch: Optional[int] = None
    batch_size: int = MISSING
    seq_len: int = MISSING
    lr: float = MISSING
    grad_clip: float = MISSING
    checkpoint_every: int = 5
    nonfinite: str = "raise"
    kl_balance: float = MISSING
    free_nats: float = MISSING
    obs_weight: float = MISSING
    reward_weight: float = MISSING
    kl_weight: float = MISSING
    overshooting: OvershootingConf = field(default_factory=OvershootingConf)


@dataclass
class ValueConf:
    updates: int = MISSING
    horizon: int = MISSING
    batch_size: int = MISSING
    gamma: float = MISSING
    lam: float = MISSING
    actor_lr: float = MISSING
    critic_lr: float = MISSING
    entropy_weight: float = MISSING
    target_tau: float = MISSING
    hidden_size: int = MISSING
    per_member: Any = "auto"


@dataclass
class EvalConf:
    enabled: bool = True
    episodes: int = MISSING
    first_seed: int = MISSING
    random_baseline: bool = True
    save_episodes: bool = False


@dataclass
class DiagnoseConf:
    max_horizon: int = MISSING
    warmup: int = MISSING
    stride: int = MISSING
    interval: int = 0
    calibration_quantile: float = 0.99


@dataclass
class ConstraintConf:
    index: Optional[int] = None
    limit: Optional[float] = None
    mode: str = "feasibility"
    weight: float = 10.0
    action_change: Optional[float] = None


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
class TrainJobConf:
    """``configs/config.yaml`` (``scripts/train.py``)."""

    env: Any = MISSING
    model: Any = MISSING
    planner: Any = MISSING
    seed: int = MISSING
    device: str = "auto"
    threads: Optional[int] = None
    progress: bool = True
    overwrite: bool = False
    resume: Optional[str] = None
    collect: CollectConf = field(default_factory=CollectConf)
    train: TrainConf = field(default_factory=TrainConf)
    value: ValueConf = field(default_factory=ValueConf)
    eval: EvalConf = field(default_factory=EvalConf)
    diagnose: DiagnoseConf = field(default_factory=DiagnoseConf)
    agent: AgentConf = field(default_factory=AgentConf)
    constraint: ConstraintConf = field(default_factory=ConstraintConf)
    logger: LoggerConf = field(default_factory=LoggerConf)


@dataclass
class EvaluateJobConf:
    """``configs/evaluate.yaml`` (``scripts/evaluate.py``)."""

    planner: Any = MISSING
    checkpoint: str = MISSING
    value_checkpoint: Optional[str] = "auto"
    seed: int = MISSING
    device: str = "auto"
    threads: Optional[int] = None
    progress: bool = True
    resume: Optional[str] = None
    eval: EvalConf = field(default_factory=EvalConf)
    agent: AgentConf = field(default_factory=AgentConf)
    constraint: ConstraintConf = field(default_factory=ConstraintConf)
    logger: LoggerConf = field(default_factory=LoggerConf)


@dataclass
class LabDiagnoseConf:
    profile: str = "auto"
    warmup: int = MISSING
    stride: int = MISSING


@dataclass
class LabJobConf:
    """``configs/sweep_planner.yaml`` (``scripts/sweep_planner.py``, one cell)."""

    planner: Any = MISSING
    checkpoint: str = MISSING
    value_checkpoint: Optional[str] = "auto"
    seed: int = MISSING
    device: str = "auto"
    threads: Optional[int] = None
    progress: bool = False
    resume: Optional[str] = None
    elite_fraction: float = MISSING
    timing_steps: int = MISSING
    eval: EvalConf = field(default_factory=EvalConf)
    diagnose: LabDiagnoseConf = field(default_factory=LabDiagnoseConf)
    logger: LoggerConf = field(default_factory=LoggerConf)


@dataclass
class DiagnoseJobConf:
    """``configs/diagnose.yaml`` (``scripts/diagnose.py``)."""

    checkpoint: str = MISSING
    data: str = "auto"
    max_horizon: int = MISSING
    warmup: int = MISSING
    stride: int = MISSING
    sample: bool = True
    seed: int = MISSING
    device: str = "auto"
    threads: Optional[int] = None


@dataclass
class ForecastJobConf:
    """``configs/forecast.yaml`` (``scripts/forecast.py``)."""

    checkpoint: str = MISSING
    data: str = "auto"
    episode: int = 0
    start: int = MISSING
    horizon: int = MISSING
    samples: int = MISSING
    latent_draws: str = "both"
    coverage: bool = True
    calibrate: bool = True
    calibration: Optional[str] = None
    coverage_horizon: int = MISSING
    warmup: int = MISSING
    stride: int = MISSING
    fit_stride: int = 1
    seed: int = MISSING
    device: str = "auto"
    threads: Optional[int] = None


SCHEMAS = {
    "train_schema": TrainJobConf,
    "evaluate_schema": EvaluateJobConf,
    "lab_schema": LabJobConf,
    "diagnose_schema": DiagnoseJobConf,
    "forecast_schema": ForecastJobConf,
}


def register() -> None:
    """Store the schemas in Hydra's ConfigStore (idempotent; done when :mod:`rssm_mpc.jobs` is imported)."""
    store = ConfigStore.instance()
    for name, node in SCHEMAS.items():
        store.store(name=name, node=node)


register()
