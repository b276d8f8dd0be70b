"""``scripts/diagnose.py``'s job: the compound-error diagnostic of a saved model on saved episodes."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from rssm_mpc import keys
from rssm_mpc.data import load_dataset, split_episodes
from rssm_mpc.diagnostics import diagnose_compound_error, summarize_profile
from rssm_mpc.jobs.build import resolve_device, seed_everything, set_threads
from rssm_mpc.jobs.rundir import heldout_data_of_run, refuse_existing, resolve_checkpoints, write_json
from rssm_mpc.models import load_checkpoint
from rssm_mpc.plotting import plot_compound_error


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


def run_diagnosis(cfg: DictConfig, run_dir: Path) -> dict:
    """Load a checkpoint and episodes, run :func:`diagnose_compound_error`, write ``diagnosis.json`` and the plot."""
    device = resolve_device(cfg.device)
    ckpt_path, _ = resolve_checkpoints(cfg.checkpoint, None)
    data_path = heldout_data_of_run(ckpt_path.parent) if cfg.data == "auto" else Path(cfg.data).expanduser()
    run_dir = Path(run_dir)
    refuse_existing(run_dir, ("diagnosis.json",))
    set_threads(cfg.threads)
    seed_everything(cfg.seed)
    model, meta = load_checkpoint(ckpt_path, device)
    data, provenance = load_dataset(data_path)
    check_data_fits_model(model, meta, data, provenance, data_path)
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
