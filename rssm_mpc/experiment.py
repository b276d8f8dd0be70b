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

from rssm_mpc.builders import (
    build_agent,
    build_env,
    build_model,
    check_planner_for_actions,
    env_kwargs,
    seed_everything,
    set_threads,
    uses_terminal_value,
    validate_config,
)
from rssm_mpc import keys
from rssm_mpc.data import collect_episodes, episode_lengths, load_dataset, make_sequence_buffer, save_dataset, split_episodes
from rssm_mpc.diagnostics import (
    CompoundErrorHook,
    diagnose_compound_error,
    diagnose_termination,
    profile_scalars,
    summarize_profile,
)
from rssm_mpc.loggers import close_logger, make_logger
from rssm_mpc.evaluation import evaluate_policy
from rssm_mpc.models import save_checkpoint
from rssm_mpc.models.value import LatentActorCritic
from rssm_mpc.plotting import plot_compound_error, plot_returns, plot_training_curves
from rssm_mpc.training import ELBOLoss, data_statistics, train_world_model, updates_per_epoch
from rssm_mpc.training.actor_critic import posterior_states, train_actor_critic

#: Held-out episodes use seeds this far from the training seed.
HELDOUT_SEED_OFFSET = 10_000
PLANNER_SEED_OFFSET = 20_000  # planner-collected rounds: seeds apart from the random data's


def run_name(cfg: DictConfig, model_name: str, job_number: int | None = None) -> str:
    """cleanrl-style ``env__model__seed__time``, plus ``__job<n>`` for a sweep's cells (which start in the same second)."""
    return f"{cfg.env.name}__{model_name}__{cfg.seed}__{_dt.datetime.now():%Y%m%d-%H%M%S}" + _job_suffix(job_number)


def _job_suffix(job_number: int | None) -> str:
    """``__job<n>`` for a sweep's cell, nothing for a single run."""
    return "" if job_number is None else f"__job{job_number}"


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


def train_model(cfg: DictConfig, facts: dict, run_dir: Path, resolved: dict, logger, name: str) -> dict:
    """Collect or load data, train the world model, checkpoint and diagnose it."""
    walls: dict[str, float] = {}
    device = facts["device"]
    t0 = time.perf_counter()
    train_data, heldout_data, data_info = collect_or_load(cfg, run_dir, resolved)
    walls["collect_s"] = time.perf_counter() - t0
    print(f"data: {train_data.shape[0]} training frames, {heldout_data.shape[0]} held-out frames")

    # Room for the planner's own episodes, if any: a full buffer would overwrite the oldest frames.
    capacity = train_data.shape[0] + cfg.collect.planner_rounds * cfg.collect.planner_episodes * cfg.env.max_episode_steps
    buffer = make_sequence_buffer(train_data, cfg.train.batch_size, cfg.train.seq_len, capacity=capacity, device=device)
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
        overshooting_distance=cfg.train.overshooting.distance if cfg.train.overshooting.enabled else 0,
        overshooting_weight=cfg.train.overshooting.weight,
    )
    updates = cfg.train.updates_per_epoch or updates_per_epoch(train_data.shape[0], cfg.train.batch_size, cfg.train.seq_len)
    heldout_episodes = split_episodes(heldout_data)
    diagnose_kwargs = dict(
        max_horizon=cfg.diagnose.max_horizon, warmup=cfg.diagnose.warmup, stride=cfg.diagnose.stride, scale=stats["obs_scale"]
    )
    hooks = []
    if cfg.diagnose.interval > 0:
        hooks.append(CompoundErrorHook(model, heldout_episodes, interval=cfg.diagnose.interval, **diagnose_kwargs))
    t0 = time.perf_counter()
    history = train_world_model(
        loss,
        buffer,
        epochs=cfg.train.epochs,
        updates=updates,
        lr=cfg.train.lr,
        grad_clip=cfg.train.grad_clip,
        logger=logger,
        epoch_hooks=hooks,
        progress=cfg.progress,
    )
    walls["train_s"] = time.perf_counter() - t0
    model.eval()
    if cfg.collect.planner_rounds > 0:
        t0 = time.perf_counter()
        history += planner_data_rounds(cfg, facts, model, loss, buffer, train_data, updates, run_dir, resolved, logger)
        walls["planner_rounds_s"] = time.perf_counter() - t0
        model.eval()
    save_checkpoint(
        run_dir / "checkpoint.pt",
        model,
        metadata={"env": OmegaConf.to_container(cfg.env), "run_name": name, "config": resolved},
        overwrite=cfg.overwrite,
    )
    plot_training_curves(history, run_dir / "training_curves.png")

    t0 = time.perf_counter()
    profile = diagnose_compound_error(model, heldout_episodes, **diagnose_kwargs)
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
    termination = None
    if getattr(model, "predicts_termination", False):
        termination = diagnose_termination(model, heldout_episodes)
        print(
            f"termination on held-out episodes: {termination['terminations']} of {termination['transitions']} transitions; "
            f"recall {termination['recall']:.2f}, false alarms {termination['false_alarm_rate']:.3f} (p > 0.5)"
        )
    if logger is not None:
        scalars = profile_scalars(profile, "diagnose")
        if termination is not None:
            scalars.update({f"diagnose/termination_{k}": v for k, v in termination.items()})
        scalars["diagnose/one_step_ratio_to_no_change"] = one_step["ratio"]
        for key, value in scalars.items():
            logger.log_scalar(key, value, step=cfg.train.epochs)
    return {
        "model": model,
        "train_data": train_data,
        "training_history": history,
        "error_profile": profile,
        "one_step_prediction": one_step,
        "termination_prediction": termination,
        "updates_per_epoch": updates,
        "data": data_info,
        "wall_times": walls,
    }


def planner_data_rounds(cfg, facts, model, loss, buffer, train_data, updates, run_dir: Path, resolved: dict, logger) -> list:
    """Collect with the MPC agent, add the episodes to the buffer, train on; ``collect.planner_rounds`` times.

    Random-policy data rarely shows what acting well leads to (CartPole's random
    episodes fall within about 22 steps): episodes of the planner itself cover
    the states it will plan from. Each round's episodes are saved under
    ``data/planner_round_<r>`` with their provenance; the agent plans without a
    terminal value (none is learned yet).
    """
    from rssm_mpc.data import extend_buffer

    history: list = []
    spec = gym.spec(cfg.env.id)
    keep = list(train_data.keys(True, True))
    epoch = cfg.train.epochs
    for round_ in range(1, cfg.collect.planner_rounds + 1):
        seed = cfg.seed + PLANNER_SEED_OFFSET + round_
        env = build_env(cfg.env, seed=seed)
        agent = build_agent(cfg.planner, model, facts["action_spec"], None)
        data = collect_episodes(env, cfg.collect.planner_episodes, policy=agent, frames_per_batch=cfg.collect.frames_per_batch)
        env.close()
        data = data.select(*keep)
        provenance = {
            "env_id": cfg.env.id,
            "env_version": spec.version,
            "split": f"planner_round_{round_}",
            "env_seed": seed,
            "torch_seed": cfg.seed,
            "policy": f"MPC agent ({cfg.planner.name}, H={cfg.planner.horizon}, N={cfg.planner.num_candidates}) on the model after {epoch} epochs",
            "config": resolved,
        }
        save_dataset(data, run_dir / "data" / f"planner_round_{round_}", provenance)
        lengths = episode_lengths(data)
        print(f"planner round {round_}: {len(lengths)} episodes, mean return {float(data[keys.NEXT, keys.REWARD].sum()) / len(lengths):.1f}, "
              f"mean length {float(lengths.float().mean()):.1f} steps; training {cfg.collect.planner_epochs} epochs")
        extend_buffer(buffer, data)
        round_history = train_world_model(
            loss, buffer, epochs=cfg.collect.planner_epochs, updates=updates, lr=cfg.train.lr,
            grad_clip=cfg.train.grad_clip, logger=None, progress=cfg.progress,
        )  # fmt: skip
        for record in round_history:
            record["epoch"] += epoch
            record["planner_round"] = round_
            if logger is not None:
                for k, v in record.items():
                    if k not in ("epoch", "planner_round"):
                        logger.log_scalar(f"train/{k}", v, step=record["epoch"])
        epoch += cfg.collect.planner_epochs
        history += round_history
        model.eval()
    return history


def train_value(cfg: DictConfig, model, train_data, run_dir: Path, logger, action_spec) -> tuple[LatentActorCritic, list]:
    """The planner's terminal value: an actor-critic trained in the model's imagination."""
    start_h, start_s = posterior_states(model, split_episodes(train_data))
    value_scale = float(model.reward_scale) / (1.0 - cfg.value.gamma) if cfg.value.gamma < 1 else float(model.reward_scale) * cfg.value.horizon
    actor_critic = LatentActorCritic(
        model.det_size,
        model.stoch_size,
        action_spec.space.low,
        action_spec.space.high,
        hidden_size=cfg.value.hidden_size,
        value_scale=value_scale,
    ).to(model.device)
    history = train_actor_critic(
        model,
        actor_critic,
        start_h,
        start_s,
        updates=cfg.value.updates,
        horizon=cfg.value.horizon,
        batch_size=cfg.value.batch_size,
        gamma=cfg.value.gamma,
        lam=cfg.value.lam,
        actor_lr=cfg.value.actor_lr,
        critic_lr=cfg.value.critic_lr,
        entropy_weight=cfg.value.entropy_weight,
        target_tau=cfg.value.target_tau,
        logger=logger,
        progress=cfg.progress,
    )
    save_checkpoint(run_dir / "value.pt", actor_critic, metadata={"gamma": cfg.value.gamma}, overwrite=cfg.overwrite)
    return actor_critic, history


def evaluate_planner(cfg: DictConfig, model, action_spec, value_module, logger, run_dir: Path, horizon: int | None = None) -> dict:
    """MPC agent and (optionally) random policy on the same seeded episodes; bar chart.

    Returns:
        ``planned_returns``, ``random_returns`` (or ``None``), ``evaluation`` (means, stds,
        seeds, time per step of each) and ``terminal_value``.
    """
    agent = build_agent(cfg.planner, model, action_spec, value_module, horizon)
    print(
        f"evaluating {cfg.planner.name} (H={agent.planner.planning_horizon}, N={cfg.planner.num_candidates}, "
        f"K={cfg.planner.top_k}, {cfg.planner.iterations} iterations, terminal value: {value_module is not None}) "
        f"on {cfg.eval.episodes} episodes"
    )
    limit = env_kwargs(cfg.env)
    max_steps = max(1000, limit.get("max_episode_steps", 0))
    planned = evaluate_policy(
        cfg.env.id, agent, cfg.eval.episodes, cfg.eval.first_seed, max_steps, str(model.device), env_kwargs=limit
    )
    out = {"planned": planned}
    named = {f"{cfg.planner.name} H={agent.planner.planning_horizon}": planned["returns"]}
    if cfg.eval.random_baseline:
        # Seeded on its own, so the baseline is the same in every run, whatever ran before it.
        with torch.random.fork_rng():
            torch.manual_seed(cfg.eval.first_seed)
            out["random"] = evaluate_policy(cfg.env.id, None, cfg.eval.episodes, cfg.eval.first_seed, max_steps, env_kwargs=limit)
        named = {"random": out["random"]["returns"], **named}
    for label, res in out.items():
        print(f"  {label:>8}: return {res['mean']:.1f} ± {res['std']:.1f} over {len(res['returns'])} episodes ({res['seconds_per_step'] * 1e3:.0f} ms per batched step)")
        if logger is not None:
            logger.log_scalar(f"eval/{label}_return_mean", res["mean"], step=0)
            logger.log_scalar(f"eval/{label}_return_std", res["std"], step=0)
    plot_returns(named, run_dir / "returns.png", title=f"{cfg.env.id}: {cfg.eval.episodes} seeded episodes")
    return {
        "planned_returns": out["planned"]["returns"],
        "random_returns": out.get("random", {}).get("returns"),
        "evaluation": out,
        "terminal_value": value_module is not None,
    }


def run_training(cfg: DictConfig, run_dir: Path, job_number: int | None = None) -> dict:
    """The main job: (collect, train, diagnose,) learn the terminal value, plan and evaluate; all into ``run_dir``."""
    t_start = time.perf_counter()
    facts = validate_config(cfg)
    run_dir = Path(run_dir)
    for existing in ("checkpoint.pt", "results.json"):
        if (run_dir / existing).exists() and not cfg.overwrite:
            raise FileExistsError(
                f"{run_dir} already holds a {existing}; choose another hydra.run.dir or set overwrite=true"
            )
    run_dir.mkdir(parents=True, exist_ok=True)
    set_threads(cfg.threads)
    seed_everything(cfg.seed)
    resolved = OmegaConf.to_container(cfg, resolve=True)
    model_name = cfg.model._target_.rsplit(".", 1)[-1].lower()
    name = run_name(cfg, model_name, job_number)
    logger = make_logger(
        cfg.logger.backend,
        exp_name=name,
        log_dir=run_dir,
        project=cfg.logger.project,
        group=cfg.logger.group or f"{cfg.env.name}__{model_name}",
        mode=cfg.logger.mode,
        hparams=resolved,
    )
    results: dict[str, Any] = {"run_name": name, "torch_threads": torch.get_num_threads()}
    walls: dict[str, float] = {}
    try:
        if facts["learned"]:
            trained = train_model(cfg, facts, run_dir, resolved, logger, name)
            model = trained.pop("model")
            train_data = trained.pop("train_data")
            walls.update(trained.pop("wall_times"))
            results.update(trained)
        else:
            model = build_model(cfg.model, facts["obs_dim"], facts["action_dim"]).to(facts["device"])
            train_data = None
            print(f"model {model_name}: known dynamics, nothing to collect or train")
            results.update({"training_history": [], "error_profile": None})

        if not cfg.eval.enabled:
            walls["total_s"] = time.perf_counter() - t_start
            results.update({"wall_times": walls, "config": resolved})
            write_json(run_dir / "results.json", results)
            print(f"eval.enabled=false: no value, no planning. Run directory: {run_dir}")
            return results

        horizon = None
        if cfg.planner.horizon == "auto":
            horizon = int(results["error_profile"]["recommended_max_horizon"])
            print(f"planner.horizon=auto: planning with the diagnostic's recommended horizon {horizon}")
            results["planning_horizon"] = horizon

        value_module = None
        terminal_value = uses_terminal_value(cfg.planner, facts["action_spec"])
        if terminal_value and facts["learned"]:
            t0 = time.perf_counter()
            actor_critic, value_history = train_value(cfg, model, train_data, run_dir, logger, facts["action_spec"])
            walls["value_s"] = time.perf_counter() - t0
            value_module = actor_critic.value_module()
            results["value_history"] = value_history
        elif terminal_value:
            print("planner.terminal_value: the known-dynamics model has no learned latent value; planning without one")

        t0 = time.perf_counter()
        evaluation = evaluate_planner(cfg, model, facts["action_spec"], value_module, logger, run_dir, horizon)
        walls["eval_s"] = time.perf_counter() - t0
        walls["total_s"] = time.perf_counter() - t_start
        results.update({**evaluation, "wall_times": walls, "config": resolved})
        write_json(run_dir / "results.json", results)
        print(f"run directory: {run_dir} (total {walls['total_s']:.0f} s)")
        return results
    finally:
        close_logger(logger)


def resolve_checkpoints(checkpoint: str, value_checkpoint: str | None) -> tuple[Path, Path | None]:
    """``checkpoint`` may be the file or its run directory; ``value_checkpoint="auto"`` finds ``value.pt`` beside it."""
    path = Path(checkpoint).expanduser()
    if path.is_dir():
        path = path / "checkpoint.pt"
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint={checkpoint!r}: no checkpoint file at {path}")
    if value_checkpoint == "auto":
        value = path.with_name("value.pt")
        return path, value if value.is_file() else None
    if value_checkpoint is None:
        return path, None
    value = Path(value_checkpoint).expanduser()
    if not value.is_file():
        raise FileNotFoundError(f"value_checkpoint={value_checkpoint!r}: no file at {value}")
    return path, value


def recommended_horizon_of_run(run_dir: Path) -> int:
    """The recommended horizon a training run's diagnostic wrote to its ``results.json``."""
    path = Path(run_dir) / "results.json"
    profile = json.loads(path.read_text()).get("error_profile") if path.is_file() else None
    if not profile:
        raise ValueError(f"planner.horizon=auto needs the run's diagnostic, and {path} has none; set a number")
    return int(profile["recommended_max_horizon"])


def run_evaluation(cfg: DictConfig, run_dir: Path, job_number: int | None = None) -> dict:
    """Load a trained model (and its terminal value), plan with ``cfg.planner``, evaluate; write ``eval_results.json``."""
    from rssm_mpc.builders import resolve_device, validate_planner_config
    from rssm_mpc.data import make_env
    from rssm_mpc.loggers import check_logger_settings
    from rssm_mpc.models import load_checkpoint

    validate_planner_config(cfg)
    check_logger_settings(cfg.logger.backend, cfg.logger.mode)
    device = resolve_device(cfg.device)
    ckpt_path, value_path = resolve_checkpoints(cfg.checkpoint, cfg.value_checkpoint)
    run_dir = Path(run_dir)
    if (run_dir / "eval_results.json").exists():
        raise FileExistsError(f"{run_dir} already holds eval_results.json; choose another hydra.run.dir")
    if cfg.planner.terminal_value is True and value_path is None:
        raise ValueError(
            f"planner.terminal_value=true but there is no value checkpoint beside {ckpt_path}; "
            "set planner.terminal_value=false or value_checkpoint=<path>"
        )
    set_threads(cfg.threads)
    seed_everything(cfg.seed)
    model, meta = load_checkpoint(ckpt_path, device)
    env_cfg = OmegaConf.create(meta["env"])
    env = make_env(env_cfg.id, **env_kwargs(env_cfg))
    action_spec = env.action_spec.clone()
    env.close()
    check_planner_for_actions(cfg.planner, action_spec, env_cfg.id)
    value_module = None
    if uses_terminal_value(cfg.planner, action_spec) and value_path is not None:
        actor_critic, _ = load_checkpoint(value_path, device)
        value_module = actor_critic.value_module()
    run_dir.mkdir(parents=True, exist_ok=True)
    full = OmegaConf.merge(OmegaConf.to_container(cfg, resolve=True), {"env": env_cfg})
    resolved = OmegaConf.to_container(full, resolve=True)
    logger = make_logger(
        cfg.logger.backend,
        exp_name=f"evaluate__{meta.get('run_name', ckpt_path.parent.name)}{_job_suffix(job_number)}",
        log_dir=run_dir,
        project=cfg.logger.project,
        group=cfg.logger.group,
        mode=cfg.logger.mode,
        hparams=resolved,
    )
    horizon = None
    if cfg.planner.horizon == "auto":
        horizon = recommended_horizon_of_run(ckpt_path.parent)
        print(f"planner.horizon=auto: planning with the diagnostic's recommended horizon {horizon}")
    try:
        t0 = time.perf_counter()
        evaluation = evaluate_planner(full, model, action_spec, value_module, logger, run_dir, horizon)
        results = {
            "checkpoint": str(ckpt_path),
            "value_checkpoint": str(value_path) if value_module is not None else None,
            **evaluation,
            "wall_times": {"eval_s": time.perf_counter() - t0},
            "config": resolved,
        }
        write_json(run_dir / "eval_results.json", results)
        print(f"run directory: {run_dir}")
        return results
    finally:
        close_logger(logger)


def heldout_data_of_run(run_dir: Path) -> Path:
    """A training run's held-out episodes: saved in the run, or in the dataset it was trained from."""
    own = Path(run_dir) / "data" / "heldout"
    if own.is_dir():
        return own
    results = Path(run_dir) / "results.json"
    source = json.loads(results.read_text()).get("data", {}).get("loaded_from") if results.is_file() else None
    if source is None:
        raise FileNotFoundError(f"data=auto: {run_dir} has no data/heldout and names no dataset it loaded; give data=<folder>")
    return Path(source) / "heldout"


def run_diagnosis(cfg: DictConfig, run_dir: Path) -> dict:
    """Load a checkpoint and episodes, run :func:`diagnose_compound_error`, write ``diagnosis.json`` and the plot."""
    from rssm_mpc.builders import resolve_device
    from rssm_mpc.models import load_checkpoint

    device = resolve_device(cfg.device)
    ckpt_path, _ = resolve_checkpoints(cfg.checkpoint, None)
    data_path = heldout_data_of_run(ckpt_path.parent) if cfg.data == "auto" else Path(cfg.data).expanduser()
    run_dir = Path(run_dir)
    if (run_dir / "diagnosis.json").exists():
        raise FileExistsError(f"{run_dir} already holds diagnosis.json; choose another hydra.run.dir")
    set_threads(cfg.threads)
    seed_everything(cfg.seed)
    model, meta = load_checkpoint(ckpt_path, device)
    data, provenance = load_dataset(data_path)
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


def _profile_and_floor(source: str) -> tuple[dict, float | None]:
    """A compound-error profile (and the random policy's mean return, if known) from a run directory or a diagnosis.json."""
    path = Path(source)
    if path.is_file():
        payload = json.loads(path.read_text())
    elif (path / "results.json").is_file():
        payload = json.loads((path / "results.json").read_text())
    else:
        raise FileNotFoundError(f"{source}: neither a diagnosis.json nor a run directory with results.json")
    profile = payload.get("error_profile")
    if not profile:
        raise ValueError(f"{source} holds no compound-error profile (a known-dynamics run has none)")
    randoms = payload.get("random_returns")
    if randoms is None and payload.get("checkpoint"):
        # A diagnosis of a saved run: the random baseline is in that run's results.
        beside = Path(payload["checkpoint"]).parent / "results.json"
        randoms = json.loads(beside.read_text()).get("random_returns") if beside.is_file() else None
    return profile, (sum(randoms) / len(randoms) if randoms else None)


def run_stability_comparison(cfg: DictConfig, run_dir: Path) -> dict:
    """Compare the profiles of ``cfg.runs`` and the returns of ``cfg.sweeps``; write stability.png and stability.json."""
    from rssm_mpc.diagnostics import compare_stability, horizon_returns
    from rssm_mpc.lab import load_cells
    from rssm_mpc.plotting import plot_stability

    if len(cfg.runs) < 2:
        raise ValueError("runs: give at least two labelled runs, e.g. +runs.pendulum=<run> +runs.cartpole=<run>")
    unknown = set(cfg.sweeps) - set(cfg.runs)
    if unknown:
        raise ValueError(f"sweeps: {sorted(unknown)} have no entry in runs ({sorted(cfg.runs)})")
    if not 0.0 <= float(cfg.tolerance) < 1.0:
        raise ValueError(f"tolerance must be in [0, 1), got {cfg.tolerance!r}")
    run_dir = Path(run_dir)
    for name in ("stability.json", "stability.png"):
        if (run_dir / name).exists():
            raise FileExistsError(f"{run_dir} already holds {name}; choose another hydra.run.dir")
    profiles, floors = {}, {}
    for label, source in cfg.runs.items():
        profiles[label], floor = _profile_and_floor(str(source))
        if floor is not None:
            floors[label] = floor
    returns = {}
    for label, paths in cfg.sweeps.items():
        # One sweep directory, or a list of them (a grid extended by a later sweep): their cells are pooled.
        paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
        cells = [cell for path in paths for cell in load_cells(str(path))]
        if not cells:
            raise ValueError(f"sweeps.{label}: no sweep cells (cell.json) under {[str(p) for p in paths]}")
        returns[label] = horizon_returns(cells, cfg.num_candidates)
        if not returns[label]:
            raise ValueError(f"sweeps.{label}: no cell planned with num_candidates={cfg.num_candidates}")
    returns = returns or None
    result = compare_stability(profiles, returns, floors, float(cfg.tolerance))
    run_dir.mkdir(parents=True, exist_ok=True)
    plot_stability(profiles, returns, run_dir / "stability.png", floors)
    for label, row in result["rows"].items():
        line = (f"{label:>10}: growth {row['growth_rate']:.3f}x/step, recommended horizon {row['recommended_max_horizon']}, "
                f"1-step error {row['single_step_rmse']:.4f}")
        if "tolerated_horizon" in row:
            line += f"; best planning horizon {row['best_horizon']}, tolerated up to {row['tolerated_horizon']}"
        print(line)
    verdict = (
        "no planning returns given: prediction only" if result["observed"] is None and returns is None
        else "the tolerated horizons tie" if result["observed"] is None
        else f"observed: {result['observed']} tolerates the longer horizon; the growth rate "
        f"{'predicts' if result['agrees'] else 'does not predict'} it"
    )
    print(f"predicted (slower error growth): {result['predicted']}; {verdict}")
    write_json(run_dir / "stability.json", {**result, "floors": floors, "config": OmegaConf.to_container(cfg, resolve=True)})
    return result
