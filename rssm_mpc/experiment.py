"""The main job: collect, train, report. Used by ``scripts/train.py``."""

from __future__ import annotations

import datetime as _dt
import json
import math
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch
from omegaconf import DictConfig, OmegaConf

from rssm_mpc.builders import build_env, build_model, seed_everything, validate_config
from rssm_mpc.data import collect_episodes, load_dataset, make_sequence_buffer, save_dataset, split_episodes
from rssm_mpc.diagnostics import diagnose_compound_error, summarize_profile
from rssm_mpc.loggers import close_logger, make_logger
from rssm_mpc.models import save_checkpoint
from rssm_mpc.plotting import plot_compound_error, plot_training_curves
from rssm_mpc.training import ELBOLoss, data_statistics, train_world_model, updates_per_epoch

#: Held-out episodes use seeds this far from the training seed.
HELDOUT_SEED_OFFSET = 10_000


def run_name(cfg: DictConfig, model_name: str) -> str:
    """cleanrl-style ``env__model__seed__time``."""
    return f"{cfg.env.name}__{model_name}__{cfg.seed}__{_dt.datetime.now():%Y%m%d-%H%M%S}"


def _json_ready(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, torch.Tensor):
        return _json_ready(value.tolist())
    return value


def write_json(path: Path, payload: dict) -> Path:
    if path.exists():
        raise FileExistsError(f"{path} exists; refusing to overwrite it")
    path.write_text(json.dumps(_json_ready(payload), indent=2))
    return path


def collect_or_load(cfg: DictConfig, run_dir: Path, resolved: dict) -> tuple[Any, Any, dict]:
    """Training and held-out episodes, collected (and saved under ``run_dir/data``) or loaded."""
    if cfg.collect.load_from is not None:
        source = Path(cfg.collect.load_from).expanduser()
        train, train_info = load_dataset(source / "train")
        heldout, _ = load_dataset(source / "heldout")
        if train_info.get("env_id") not in (None, cfg.env.id):
            raise ValueError(f"collect.load_from holds {train_info['env_id']} data but env.id={cfg.env.id}")
        return train, heldout, {"loaded_from": str(source), **train_info}
    spec = gym.spec(cfg.env.id)
    info = {}
    parts = {}
    for split, seed, episodes in (
        ("train", cfg.seed, cfg.collect.episodes),
        ("heldout", cfg.seed + HELDOUT_SEED_OFFSET, cfg.collect.heldout_episodes),
    ):
        env = build_env(cfg.env, seed=seed)
        data = collect_episodes(env, episodes, policy=None, frames_per_batch=cfg.collect.frames_per_batch)
        env.close()
        provenance = {
            "env_id": cfg.env.id,
            "env_version": spec.version,
            "split": split,
            "env_seed": seed,
            "torch_seed": cfg.seed,
            "policy": "uniform random over the action spec",
            "config": resolved,
        }
        save_dataset(data, run_dir / "data" / split, provenance)
        parts[split] = data
        info[split] = {k: v for k, v in provenance.items() if k != "config"}
    return parts["train"], parts["heldout"], info


def run_training(cfg: DictConfig, run_dir: Path) -> dict:
    """Collect (or load) data, train the world model, diagnose it; write everything to ``run_dir``."""
    t_start = time.perf_counter()
    facts = validate_config(cfg)
    run_dir = Path(run_dir)
    if (run_dir / "checkpoint.pt").exists() and not cfg.overwrite:
        raise FileExistsError(
            f"{run_dir} already holds a checkpoint; choose another hydra.run.dir or set overwrite=true"
        )
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed)
    device = facts["device"]
    resolved = OmegaConf.to_container(cfg, resolve=True)
    model_name = cfg.model._target_.rsplit(".", 1)[-1].lower()
    name = run_name(cfg, model_name)
    logger = make_logger(
        cfg.logger.backend,
        exp_name=name,
        log_dir=run_dir,
        project=cfg.logger.project,
        group=cfg.logger.group or f"{cfg.env.name}__{model_name}",
        mode=cfg.logger.mode,
        hparams=resolved,
    )
    walls: dict[str, float] = {}
    try:
        t0 = time.perf_counter()
        train_data, heldout_data, data_info = collect_or_load(cfg, run_dir, resolved)
        walls["collect_s"] = time.perf_counter() - t0
        print(f"data: {train_data.shape[0]} training frames, {heldout_data.shape[0]} held-out frames")

        buffer = make_sequence_buffer(train_data, cfg.train.batch_size, cfg.train.seq_len, device=device)
        model = build_model(cfg.model, facts["obs_dim"], facts["action_dim"]).to(device)
        stats = data_statistics(train_data)
        model.set_normalization(**stats)
        loss = ELBOLoss(
            model,
            kl_balance=cfg.train.kl_balance,
            free_nats=cfg.train.free_nats,
            obs_weight=cfg.train.obs_weight,
            reward_weight=cfg.train.reward_weight,
            kl_weight=cfg.train.kl_weight,
        )
        updates = cfg.train.updates_per_epoch or updates_per_epoch(
            train_data.shape[0], cfg.train.batch_size, cfg.train.seq_len
        )
        t0 = time.perf_counter()
        history = train_world_model(
            loss,
            buffer,
            epochs=cfg.train.epochs,
            updates=updates,
            lr=cfg.train.lr,
            grad_clip=cfg.train.grad_clip,
            logger=logger,
            progress=cfg.progress,
        )
        walls["train_s"] = time.perf_counter() - t0
        model.eval()
        save_checkpoint(
            run_dir / "checkpoint.pt",
            model,
            metadata={"env": OmegaConf.to_container(cfg.env), "run_name": name, "config": resolved},
            overwrite=cfg.overwrite,
        )
        plot_training_curves(history, run_dir / "training_curves.png")

        t0 = time.perf_counter()
        profile = diagnose_compound_error(
            model,
            split_episodes(heldout_data),
            max_horizon=cfg.diagnose.max_horizon,
            warmup=cfg.diagnose.warmup,
            stride=cfg.diagnose.stride,
            scale=stats["obs_scale"],
        )
        walls["diagnose_s"] = time.perf_counter() - t0
        plot_compound_error(profile, run_dir / "compound_error.png", title=name)
        print(summarize_profile(profile))
        one_step = {
            "model_rmse": profile["mean_errors"][1],
            "no_change_rmse": profile["baseline_mean_errors"][1],
            "ratio": profile["mean_errors"][1] / profile["baseline_mean_errors"][1],
        }
        print(
            f"one-step prediction on held-out episodes (normalised RMSE): model {one_step['model_rmse']:.4f}, "
            f"repeat-last-observation {one_step['no_change_rmse']:.4f} (ratio {one_step['ratio']:.3f})"
        )
        if logger is not None:
            for k in profile["mean_errors"]:
                logger.log_scalar(f"diagnose/rmse_h{k}", profile["mean_errors"][k], step=cfg.train.epochs)
            logger.log_scalar("diagnose/growth_rate", profile["growth_rate"], step=cfg.train.epochs)
            logger.log_scalar("diagnose/recommended_max_horizon", profile["recommended_max_horizon"], step=cfg.train.epochs)
            logger.log_scalar("diagnose/one_step_ratio_to_no_change", one_step["ratio"], step=cfg.train.epochs)
        walls["total_s"] = time.perf_counter() - t_start
        results = {
            "run_name": name,
            "training_history": history,
            "error_profile": profile,
            "one_step_prediction": one_step,
            "updates_per_epoch": updates,
            "wall_times": walls,
            "data": data_info,
            "config": resolved,
        }
        write_json(run_dir / "results.json", results)
        print(f"run directory: {run_dir} (total {walls['total_s']:.0f} s)")
        return results
    finally:
        close_logger(logger)
