"""torchrl loggers from a few plain settings."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

BACKENDS = ("wandb", "csv", "none")
WANDB_MODES = ("offline", "online", "disabled")


def check_logger_settings(backend: str, mode: str = "offline") -> None:
    if backend not in BACKENDS:
        raise ValueError(f"logger.backend={backend!r}; allowed: {', '.join(BACKENDS)}")
    if backend == "wandb" and mode not in WANDB_MODES:
        raise ValueError(f"logger.mode={mode!r}; allowed: {', '.join(WANDB_MODES)}")


def make_logger(
    backend: str,
    exp_name: str,
    log_dir: str | Path,
    project: str = "rssm_mpc",
    group: str | None = None,
    mode: str = "offline",
    hparams: dict[str, Any] | None = None,
    run_id: str | None = None,
):
    """A torchrl logger writing under ``log_dir``, or ``None`` for ``backend="none"``.

    Args:
        backend: ``"wandb"`` (offline by default: no network, no account),
            ``"csv"`` or ``"none"``.
        exp_name: run name.
        log_dir: folder for the logger's files.
        project, group: wandb project and group (a sweep groups its runs).
        mode: wandb ``"offline"`` (sync later with ``wandb sync``),
            ``"online"`` or ``"disabled"``.
        hparams: logged with the run.
        run_id: wandb run id (default: a new one); a run started again with the same id continues
            that wandb run (``resume="allow"``). The CSV logger appends to its files under ``exp_name``.
    """
    check_logger_settings(backend, mode)
    log_dir = str(log_dir)
    if backend == "none":
        return None
    if backend == "csv":
        from torchrl.record.loggers import CSVLogger

        logger = CSVLogger(exp_name=exp_name, log_dir=log_dir)
    else:
        from torchrl.record.loggers import WandbLogger

        if mode != "online":
            # wandb reads its mode when the run starts; make offline the default.
            os.environ.setdefault("WANDB_MODE", mode)
            os.environ.setdefault("WANDB_SILENT", "true")
        logger = WandbLogger(
            exp_name=exp_name,
            offline=mode == "offline",
            save_dir=log_dir,
            project=project,
            group=group,
            mode=mode,
            log_env_packages=False,
            **({"id": _wandb_id(run_id), "resume": "allow"} if run_id else {}),
        )
    if hparams:
        logger.log_hparams(hparams)
    return logger


def _wandb_id(name: str) -> str:
    """A wandb run id (at most 64 characters of letters, digits, ``-`` and ``_``) from a run name."""
    clean = "".join(c if c.isalnum() or c in "-_" else "-" for c in name)
    return clean[-64:]


def close_logger(logger) -> None:
    if logger is None:
        return
    experiment = getattr(logger, "experiment", None)
    finish = getattr(experiment, "finish", None)
    if callable(finish):
        finish()


def _wandb_run(logger):
    """The wandb run behind a torchrl ``WandbLogger`` (``None`` for other loggers)."""
    from torchrl.record.loggers import WandbLogger

    return logger.experiment if isinstance(logger, WandbLogger) else None


def log_figure(logger, name: str, path: str | Path | None) -> None:
    """Put a saved figure (PNG) into the run: a wandb image; other backends keep the file in the run directory."""
    run = _wandb_run(logger) if logger is not None else None
    if run is None or path is None or not Path(path).is_file():
        return
    import wandb

    run.log({f"figures/{name}": wandb.Image(str(path))})


def log_summary(logger, values: dict[str, Any]) -> None:
    """Headline results as the run's summary values (wandb), or as scalars at step 0 (other backends)."""
    if logger is None:
        return
    run = _wandb_run(logger)
    for key, value in values.items():
        if value is None:
            continue
        if run is not None:
            run.summary[key] = value
        else:
            logger.log_scalar(f"summary/{key}", float(value), step=0)
