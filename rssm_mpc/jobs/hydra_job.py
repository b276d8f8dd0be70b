"""Hydra glue shared by the scripts: where a job runs, its record, and how the runs of one sweep are grouped.

The primary configs set ``hydra.output_subdir: null``, so Hydra writes nothing into
a run directory before the job has looked at it: a command the job refuses (a resume
with other settings, a directory another run holds) leaves the directory as it was.
:func:`hydra_job` keeps what Hydra would have written there (the composed config, Hydra's
own config, the overrides), and the job writes it with :meth:`HydraJob.write_record`
once the directory is its own: ``<run dir>/.hydra/config.yaml``, ``hydra.yaml`` and
``overrides.yaml``, the files and format Hydra itself writes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import DictConfig, OmegaConf, open_dict, read_write

from rssm_mpc.files import atomic_write

#: Where a job's record goes in its run directory: Hydra's own ``hydra.output_subdir`` default.
RECORD_DIR = ".hydra"
#: The record's files, as Hydra names them.
RECORD_FILES = ("config.yaml", "hydra.yaml", "overrides.yaml")


@dataclass
class HydraJob:
    """What a script needs to know about the Hydra job it runs in.

    Attributes:
        run_dir: the job's output directory.
        sweep_dir: the multirun's directory, or ``None`` for a single run.
        overrides: the job's command-line overrides (a sweep cell's settings among them).
        number: the job's number within its sweep, or ``None`` for a single run.
        record: the text of each file of the job's record (:data:`RECORD_FILES`), as composed when the
            job started; empty for a job made by hand.
    """

    run_dir: Path
    sweep_dir: Path | None = None
    overrides: list[str] = field(default_factory=list)
    number: int | None = None
    record: dict[str, str] = field(default_factory=dict, repr=False)

    def write_record(self, run_dir: str | Path) -> None:
        """Write the job's record into ``<run_dir>/.hydra``: ``config.yaml`` (the composed config the job was
        given), ``hydra.yaml`` (Hydra's config of the job) and ``overrides.yaml`` (its command-line overrides).

        Call it once the job has made sure ``run_dir`` is its own (after its refusals). It refuses nothing:
        those three files are replaced, each atomically; nothing else in the directory is touched. A resumed
        run's record is the resuming command's. A job made by hand (no Hydra) has no record: nothing is written.
        """
        folder = Path(run_dir) / RECORD_DIR
        for name in RECORD_FILES:
            if name in self.record:
                text = self.record[name]
                atomic_write(folder / name, lambda tmp, text=text: tmp.write_text(text, encoding="utf-8"))


def hydra_job(cfg: DictConfig | None = None) -> HydraJob:
    """The current Hydra job (call it inside a ``@hydra.main`` function, before changing ``cfg``).

    Args:
        cfg: the config Hydra passed to the job, recorded as the job's ``config.yaml``; by default
            the composed config Hydra holds for the job (the same, less any change made to ``cfg`` since).
    """
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    hc = HydraConfig.get()
    multirun = hc.mode == RunMode.MULTIRUN
    return HydraJob(
        run_dir=Path(hc.runtime.output_dir),
        sweep_dir=Path(hc.sweep.dir) if multirun else None,
        overrides=list(hc.overrides.task),
        number=int(hc.job.num) if multirun else None,
        record=_record(HydraConfig.instance().cfg, cfg),
    )


def _record(hydra_cfg: DictConfig, cfg: DictConfig | None) -> dict[str, str]:
    """What Hydra's ``run_job`` writes into ``hydra.output_subdir``, as text, composed now: the job may
    change ``cfg`` before it writes the record, and in a sweep Hydra swaps its config for the next cell's."""
    if cfg is None:
        # HydraConfig keeps the job's whole composed config as the parent of its hydra node.
        full = hydra_cfg.hydra._get_parent()
        cfg = OmegaConf.create()
        if full is not None:
            cfg = OmegaConf.masked_copy(full, [k for k in full if k != "hydra"])
    if "hydra" in cfg:
        cfg = cfg.copy()
        with read_write(cfg), open_dict(cfg):
            del cfg["hydra"]
    return {
        "config.yaml": OmegaConf.to_yaml(cfg),
        "hydra.yaml": OmegaConf.to_yaml(hydra_cfg),
        "overrides.yaml": OmegaConf.to_yaml(hydra_cfg.hydra.overrides.task),
    }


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
