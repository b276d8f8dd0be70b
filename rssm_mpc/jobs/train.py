"""``scripts/train.py``'s job: collect, train, diagnose, learn the terminal value, plan and evaluate."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch
from omegaconf import DictConfig, OmegaConf

from rssm_mpc import keys
from rssm_mpc.data import (
    collect_episodes,
    episode_lengths,
    extend_buffer,
    load_dataset,
    make_sequence_buffer,
    save_dataset,
    split_episodes,
)
from rssm_mpc.diagnostics import (
    CompoundErrorHook,
    diagnose_compound_error,
    diagnose_termination,
    profile_scalars,
    summarize_profile,
)
from rssm_mpc.jobs.build import (
    build_agent,
    build_env,
    build_model,
    job_logger,
    planning_precision,
    seed_everything,
    set_threads,
    uses_policy_prior,
    uses_terminal_value,
)
from rssm_mpc.jobs.checks import check_train_config, planning_horizon
from rssm_mpc.jobs.evaluate import evaluate_planner
from rssm_mpc.jobs.rundir import CHECKPOINT, RESULTS, VALUE, refuse_existing, run_name, write_json
from rssm_mpc.loggers import close_logger, log_figure, log_summary
from rssm_mpc.models import LatentActorCritic, save_checkpoint
from rssm_mpc.plotting import plot_compound_error, plot_training_curves
from rssm_mpc.training import (
    ELBOLoss,
    data_statistics,
    posterior_states,
    train_actor_critic,
    train_world_model,
    updates_per_epoch,
)

#: Held-out episodes use seeds this far from the training seed.
HELDOUT_SEED_OFFSET = 10_000
PLANNER_SEED_OFFSET = 20_000  # planner-collected rounds: seeds apart from the random data's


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
        data = collect_episodes(
            env, episodes, policy=None, frames_per_batch=cfg.collect.frames_per_batch, progress=cfg.progress
        )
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
    capacity = (
        train_data.shape[0] + cfg.collect.planner_rounds * cfg.collect.planner_episodes * cfg.env.max_episode_steps
    )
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
    updates = cfg.train.updates_per_epoch or updates_per_epoch(
        train_data.shape[0], cfg.train.batch_size, cfg.train.seq_len
    )
    heldout_episodes = split_episodes(heldout_data)
    diagnose_kwargs = dict(
        max_horizon=cfg.diagnose.max_horizon,
        warmup=cfg.diagnose.warmup,
        stride=cfg.diagnose.stride,
        scale=stats["obs_scale"],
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
        history += planner_data_rounds(
            cfg,
            facts,
            model,
            loss,
            buffer,
            train_data,
            updates,
            run_dir,
            resolved,
            logger,
            heldout_episodes,
            diagnose_kwargs,
        )
        walls["planner_rounds_s"] = time.perf_counter() - t0
        model.eval()
    save_checkpoint(
        run_dir / CHECKPOINT,
        model,
        metadata={"env": OmegaConf.to_container(cfg.env), "run_name": name, "config": resolved},
        overwrite=cfg.overwrite,
    )
    log_figure(logger, "training_curves", plot_training_curves(history, run_dir / "training_curves.png"))

    t0 = time.perf_counter()
    profile = diagnose_compound_error(model, heldout_episodes, **diagnose_kwargs)
    walls["diagnose_s"] = time.perf_counter() - t0
    log_figure(logger, "compound_error", plot_compound_error(profile, run_dir / "compound_error.png", title=name))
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
    if model.predicts_termination:
        termination = diagnose_termination(model, heldout_episodes)
        print(
            f"termination on held-out episodes: "
            f"{termination['terminations']} of {termination['transitions']} transitions; "
            f"recall {termination['recall']:.2f}, false alarms {termination['false_alarm_rate']:.3f} (p > 0.5)"
        )
    if logger is not None:
        scalars = profile_scalars(profile, "diagnose")
        if termination is not None:
            scalars.update({f"diagnose/termination_{k}": v for k, v in termination.items()})
        scalars["diagnose/one_step_ratio_to_no_change"] = one_step["ratio"]
        for key, value in scalars.items():
            logger.log_scalar(key, value, step=cfg.train.epochs)
        log_summary(
            logger,
            {
                "recommended_horizon": profile["recommended_max_horizon"],
                "one_step_error": profile["single_step_rmse"],
                "growth_rate": profile["growth_rate"],
            },
        )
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


def planner_data_rounds(
    cfg,
    facts,
    model,
    loss,
    buffer,
    train_data,
    updates,
    run_dir: Path,
    resolved: dict,
    logger,
    heldout,
    diagnose_kwargs,
) -> list:
    """Collect with the MPC agent, add the episodes to the buffer, train on; ``collect.planner_rounds`` times.

    Random-policy data rarely shows what acting well leads to (CartPole's random
    episodes fall within about 22 steps): episodes of the planner itself cover
    the states it will plan from. Each round's episodes are saved under
    ``data/planner_round_<r>`` with their provenance; the agent plans without a
    terminal value (none is learned yet), and with ``planner.horizon=auto`` at
    the horizon the diagnostic recommends for the model of that round.
    """
    history: list = []
    spec = gym.spec(cfg.env.id)
    keep = list(train_data.keys(True, True))
    epoch = cfg.train.epochs
    for round_ in range(1, cfg.collect.planner_rounds + 1):
        seed = cfg.seed + PLANNER_SEED_OFFSET + round_
        env = build_env(cfg.env, seed=seed)
        recommended = None
        if cfg.planner.horizon == "auto":
            recommended = diagnose_compound_error(model, heldout, **diagnose_kwargs)["recommended_max_horizon"]
        horizon = planning_horizon(cfg.planner, recommended)
        agent = build_agent(cfg.planner, model, facts["action_spec"], None, horizon)
        with planning_precision(model, cfg.planner.dtype):
            data = collect_episodes(
                env, cfg.collect.planner_episodes, policy=agent, frames_per_batch=cfg.collect.frames_per_batch,
                progress=cfg.progress,
            )  # fmt: skip
        env.close()
        data = data.select(*keep)
        provenance = {
            "env_id": cfg.env.id,
            "env_version": spec.version,
            "split": f"planner_round_{round_}",
            "env_seed": seed,
            "torch_seed": cfg.seed,
            "policy": f"MPC agent ({cfg.planner.name}, H={horizon}, {agent.planner.imagined_steps} imagined steps per "
            f"control step) on the model after {epoch} epochs",
            "config": resolved,
        }
        save_dataset(data, run_dir / "data" / f"planner_round_{round_}", provenance)
        lengths = episode_lengths(data)
        print(
            f"planner round {round_}: {len(lengths)} episodes, "
            f"mean return {float(data[keys.NEXT, keys.REWARD].sum()) / len(lengths):.1f}, "
            f"mean length {float(lengths.float().mean()):.1f} steps; training {cfg.collect.planner_epochs} epochs"
        )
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


def train_value(
    cfg: DictConfig, model, train_data, run_dir: Path, logger, action_spec
) -> tuple[LatentActorCritic, list]:
    """The planner's terminal value: an actor-critic trained in the model's imagination."""
    start_h, start_s = posterior_states(model, split_episodes(train_data))
    value_scale = (
        float(model.reward_scale) / (1.0 - cfg.value.gamma)
        if cfg.value.gamma < 1
        else float(model.reward_scale) * cfg.value.horizon
    )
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
    save_checkpoint(run_dir / VALUE, actor_critic, metadata={"gamma": cfg.value.gamma}, overwrite=cfg.overwrite)
    return actor_critic, history


def run_training(cfg: DictConfig, run_dir: Path, job_number: int | None = None) -> dict:
    """The main job: (collect, train, diagnose,) learn the terminal value, plan and evaluate; all into ``run_dir``."""
    t_start = time.perf_counter()
    facts = check_train_config(cfg)
    run_dir = Path(run_dir)
    if not cfg.overwrite:
        refuse_existing(run_dir, (CHECKPOINT, RESULTS), "choose another hydra.run.dir or set overwrite=true")
    run_dir.mkdir(parents=True, exist_ok=True)
    set_threads(cfg.threads)
    seed_everything(cfg.seed)
    resolved = OmegaConf.to_container(cfg, resolve=True)
    model_name = cfg.model._target_.rsplit(".", 1)[-1].lower()
    name = run_name(cfg, model_name, job_number)
    logger = job_logger(cfg, name, run_dir, resolved, group=f"{cfg.env.name}__{model_name}")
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
            write_json(run_dir / RESULTS, results)
            print(f"eval.enabled=false: no value, no planning. Run directory: {run_dir}")
            return results

        profile = results["error_profile"]
        horizon = planning_horizon(cfg.planner, profile["recommended_max_horizon"] if profile else None)
        if cfg.planner.horizon == "auto":
            print(f"planner.horizon=auto: planning with the diagnostic's recommended horizon {horizon}")

        value_module = policy_module = None
        terminal_value = uses_terminal_value(cfg.planner, facts["action_spec"])
        policy_prior = uses_policy_prior(cfg.planner)
        if (terminal_value or policy_prior) and facts["learned"]:
            t0 = time.perf_counter()
            actor_critic, value_history = train_value(cfg, model, train_data, run_dir, logger, facts["action_spec"])
            walls["value_s"] = time.perf_counter() - t0
            value_module = actor_critic.value_module() if terminal_value else None
            policy_module = actor_critic.policy_module(deterministic=False) if policy_prior else None
            results["value_history"] = value_history
        elif terminal_value:
            print("planner.terminal_value: the known-dynamics model has no learned latent value; planning without one")

        t0 = time.perf_counter()
        evaluation = evaluate_planner(
            cfg, model, facts["action_spec"], value_module, logger, run_dir, horizon, policy_module
        )
        walls["eval_s"] = time.perf_counter() - t0
        walls["total_s"] = time.perf_counter() - t_start
        results.update({**evaluation, "wall_times": walls, "config": resolved})
        write_json(run_dir / RESULTS, results)
        print(f"run directory: {run_dir} (total {walls['total_s']:.0f} s)")
        return results
    finally:
        close_logger(logger)
