"""``scripts/diagnose.py``'s job: the compound-error diagnostic of a saved model on saved episodes."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from omegaconf import DictConfig, OmegaConf

from rssm_mpc.data import load_dataset, split_episodes
from rssm_mpc.diagnostics import diagnose_compound_error, summarize_profile
from rssm_mpc.jobs.build import seed_everything, set_threads
from rssm_mpc.jobs.checks import check_data_fits_model, check_diagnose_config
from rssm_mpc.jobs.rundir import refuse_existing, write_json
from rssm_mpc.models import load_checkpoint
from rssm_mpc.plotting import plot_compound_error


def run_diagnosis(cfg: DictConfig, run_dir: Path, record: Callable[[Path], None] | None = None) -> dict:
    """Load a checkpoint and episodes, run :func:`diagnose_compound_error`, write ``diagnosis.json`` and the plot.

    Args:
        cfg: the job's config (``configs/diagnose.yaml``).
        run_dir: where the results go.
        record: writes the job's record into ``run_dir`` (:meth:`~rssm_mpc.jobs.hydra_job.HydraJob.write_record`),
            called once every check has passed (``run_dir`` holds no earlier diagnosis, the data fits the model).
    """
    facts = check_diagnose_config(cfg)
    device, ckpt_path, data_path = facts["device"], facts["checkpoint"], facts["data"]
    run_dir = Path(run_dir)
    refuse_existing(run_dir, ("diagnosis.json",))
    set_threads(cfg.threads)
    seed_everything(cfg.seed)
    model, meta = load_checkpoint(ckpt_path, device)
    data, provenance = load_dataset(data_path)
    check_data_fits_model(model, meta, data, provenance, data_path)
    if record is not None:
        record(run_dir)
    scale = getattr(model, "obs_scale", None)
    profile = diagnose_compound_error(
        model,
        split_episodes(data),
        max_horizon=cfg.max_horizon,
        warmup=cfg.warmup,
        stride=cfg.stride,
        scale=scale,
        sample=cfg.sample,
    )
    print(summarize_profile(profile))
    run_dir.mkdir(parents=True, exist_ok=True)
    plot_compound_error(profile, run_dir / "compound_error.png", title=meta.get("run_name", ckpt_path.parent.name))
    results = {
        "checkpoint": str(ckpt_path),
        "data": str(data_path),
        "data_provenance": {k: v for k, v in provenance.items() if k != "config"},
        "error_profile": profile,
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    write_json(run_dir / "diagnosis.json", results)
    print(f"run directory: {run_dir}")
    return results
