"""Hydra glue shared by the scripts: where a job runs, and how the runs of one sweep are grouped."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import DictConfig


@dataclass
class HydraJob:
    """What a script needs to know about the Hydra job it runs in.

    Attributes:
        run_dir: the job's output directory.
        sweep_dir: the multirun's directory, or ``None`` for a single run.
        overrides: the job's command-line overrides (a sweep cell's settings among them).
        number: the job's number within its sweep, or ``None`` for a single run.
    """

    run_dir: Path
    sweep_dir: Path | None = None
    overrides: list[str] = field(default_factory=list)
    number: int | None = None


def hydra_job() -> HydraJob:
    """The current Hydra job (call it inside a ``@hydra.main`` function)."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    hc = HydraConfig.get()
    multirun = hc.mode == RunMode.MULTIRUN
    return HydraJob(
        run_dir=Path(hc.runtime.output_dir),
        sweep_dir=Path(hc.sweep.dir) if multirun else None,
        overrides=list(hc.overrides.task),
        number=int(hc.job.num) if multirun else None,
    )


def sweep_group(sweep_dir: str | Path) -> str:
    """A wandb group name for the runs of one sweep: its directory's last two parts.

    >>> sweep_group("multirun/2025-01-31/12-00-00")
    'sweep__2025-01-31_12-00-00'
    """
    parts = Path(sweep_dir).parts[-2:]
    return "sweep__" + "_".join(parts)


def group_runs_by_sweep(cfg: DictConfig, job: HydraJob) -> DictConfig:
    """In a multirun, group every run of the sweep under :func:`sweep_group` unless
    ``logger.group`` was given on the command line; a single run keeps its configured group."""
    if job.sweep_dir is None or "logger" not in cfg:
        return cfg
    if any(o.lstrip("+~").startswith("logger.group=") for o in job.overrides):
        return cfg
    cfg.logger.group = sweep_group(job.sweep_dir)
    return cfg
