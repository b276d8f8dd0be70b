"""``scripts/train.py``'s job: collect, train, diagnose, learn the terminal value, plan and evaluate."""

from __future__ import annotations

import datetime as _dt
import json
import time
import traceback
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch
from omegaconf import DictConfig, OmegaConf

from rssm_mpc import keys
from rssm_mpc.data import (
    ScaledRandomPolicy,
    collect_episodes,
    episode_lengths,
    extend_buffer,
    load_dataset,
    make_sequence_buffer,
    read_provenance,
    save_dataset,
    split_episodes,
)
from rssm_mpc.diagnostics import (
    CompoundErrorHook,
    calibrate_confidence,
    diagnose_compound_error,
    diagnose_termination,
    profile_scalars,
    summarize_profile,
)
from rssm_mpc.evaluation import step_violations
from rssm_mpc.jobs.build import (
    build_agent,
    build_env,
    build_model,
    job_constraint,
    job_logger,
    planning_precision,
    seed_everything,
    set_threads,
    uses_policy_prior,
    uses_terminal_value,
)
from rssm_mpc.jobs.checks import check_data_fits_settings, check_train_config, planning_horizon
from rssm_mpc.jobs.evaluate import evaluate_planner
from rssm_mpc.jobs.resume import (
    PHASES,
    STATE,
    ResumeError,
    config_differences,
    describe,
    load_state,
    rng_state,
    save_state,
    set_rng_state,
)
from rssm_mpc.jobs.rundir import (
    CHECKPOINT,
    FAILURE,
    RESULTS,
    RUN_FILES,
    VALUE,
    reproducibility,
    run_name,
    write_json,
)
from rssm_mpc.loggers import close_logger, log_figure, log_summary
from rssm_mpc.models import LatentActorCritic, MemberActorCritics, load_checkpoint, save_checkpoint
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


def collect_or_load(cfg: DictConfig, run_dir: Path, resolved: dict, run: RunProgress) -> tuple[Any, Any, dict]:
    """Training and held-out episodes, collected (and saved under ``run_dir/data``) or loaded.

    Each split is checked against the settings that depend on the data as soon as it exists
    (before the next split is collected, and before any training). A resumed run loads the
    splits it saved and collects the rest, drawing what the interrupted run would have drawn.
    """
    if cfg.collect.load_from is not None:
        source = Path(cfg.collect.load_from).expanduser()
        train, train_info = load_dataset(source / "train")
        heldout, heldout_info = load_dataset(source / "heldout")
        for info, split in ((train_info, "train"), (heldout_info, "heldout")):
            if info.get("env_id") != cfg.env.id:
                raise ValueError(
                    f"collect.load_from={cfg.collect.load_from}: its {split} data is of {info.get('env_id')} "
                    f"but env.id={cfg.env.id}"
                )
        check_data_fits_settings(cfg, train, "train")
        check_data_fits_settings(cfg, heldout, "heldout")
        return train, heldout, {"loaded_from": str(source), **{k: v for k, v in train_info.items() if k != "files"}}
    spec = gym.spec(cfg.env.id)
    info = {}
    parts = {}
    for split, seed, episodes in (
        ("train", cfg.seed, cfg.collect.episodes),
        ("heldout", cfg.seed + HELDOUT_SEED_OFFSET, cfg.collect.heldout_episodes),
    ):
        folder = run_dir / "data" / split
        if split in run.state.get("splits", ()):
            data, provenance = load_dataset(folder)
        else:
            run.restore_rng_at("data", splits=["train"])
            env = build_env(cfg.env, seed=seed)
            scale = cfg.collect.random_action_scale
            policy = None if scale == 1.0 else ScaledRandomPolicy(env.action_spec, scale)
            data = collect_episodes(
                env, episodes, policy=policy, frames_per_batch=cfg.collect.frames_per_batch, progress=cfg.progress
            )
            env.close()
            provenance = {
                "env_id": cfg.env.id,
                "env_version": spec.version,
                "split": split,
                "env_seed": seed,
                "torch_seed": cfg.seed,
                "policy": "uniform random over the action spec" if policy is None else
                f"uniform random over the central {scale:g} of the action spec's bounds",
                "config": resolved,
            }
            save_or_match(data, folder, provenance)
            provenance = read_provenance(folder)  # as saved, as a resumed run reads it
            run.save("data", splits=[*run.state.get("splits", ()), split])
        check_data_fits_settings(cfg, data, split)
        parts[split] = data
        info[split] = {k: v for k, v in provenance.items() if k not in ("config", "files")}
    run.restore_rng_at("data")
    return parts["train"], parts["heldout"], info


def save_or_match(data, folder: Path, provenance: dict) -> None:
    """Save a dataset, or (a resumed run that was stopped between saving it and recording it) check that the
    saved one is what was collected again."""
    if not folder.exists():
        save_dataset(data, folder, provenance)
        return
    saved, _ = load_dataset(folder)
    same = set(saved.keys(True, True)) == set(data.keys(True, True)) and saved.shape == data.shape
    if not same or not all(torch.equal(saved[k], data[k]) for k in data.keys(True, True)):
        raise ResumeError(
            f"{folder} holds other episodes than the resumed run collects again; it was not written by this run. "
            "Start a new run (another hydra.run.dir)"
        )


def train_model(cfg: DictConfig, facts: dict, run_dir: Path, resolved: dict, logger, run: RunProgress) -> dict:
    """Collect or load data, train the world model, checkpoint and diagnose it (continuing a resumed run)."""
    walls: dict[str, float] = run.state.get("walls", {})
    device = facts["device"]
    t0 = time.perf_counter()
    train_data, heldout_data, data_info = collect_or_load(cfg, run_dir, resolved, run)
    walls["collect_s"] = walls.get("collect_s", 0.0) + time.perf_counter() - t0
    print(f"data: {train_data.shape[0]} training frames, {heldout_data.shape[0]} held-out frames")

    # Room for the planner's own episodes, if any: a full buffer would overwrite the oldest frames.
    capacity = (
        train_data.shape[0] + cfg.collect.planner_rounds * cfg.collect.planner_episodes * cfg.env.max_episode_steps
    )
    buffer = make_sequence_buffer(train_data, cfg.train.batch_size, cfg.train.seq_len, capacity=capacity, device=device)
    model = build_model(cfg.model, facts["obs_dim"], facts["action_dim"]).to(device)
    stats = data_statistics(train_data)
    model.set_normalization(**stats)
    if run.reached("world_model"):
        model.load_state_dict(run.state["model"])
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
    history: list = list(run.state.get("history", []))
    epochs_done = run.state.get("epoch", 0)
    hooks = []
    if cfg.diagnose.interval > 0:
        hook = CompoundErrorHook(model, heldout_episodes, interval=cfg.diagnose.interval, **diagnose_kwargs)
        hook.load_state_dict({"calls": min(epochs_done, cfg.train.epochs)})  # it counts its calls
        hooks.append(hook)
    if epochs_done < cfg.train.epochs:
        optimizer = torch.optim.Adam([p for p in loss.parameters() if p.requires_grad], lr=cfg.train.lr)
        if run.state.get("optimizer") is not None:
            optimizer.load_state_dict(run.state["optimizer"])
        run.restore_rng_at("world_model", round=0)
        t0 = time.perf_counter()
        history += train_world_model(
            loss,
            buffer,
            epochs=cfg.train.epochs,
            updates=updates,
            lr=cfg.train.lr,
            grad_clip=cfg.train.grad_clip,
            logger=logger,
            epoch_hooks=hooks,
            progress=cfg.progress,
            optimizer=optimizer,
            start_epoch=epochs_done,
            on_epoch_end=run.epoch_saver(model, history, walls, final_epoch=cfg.train.epochs),
            skip_nonfinite=cfg.train.nonfinite == "skip",
        )
        walls["train_s"] = walls.get("train_s", 0.0) + time.perf_counter() - t0
    model.eval()
    if cfg.collect.planner_rounds > 0:
        t0 = time.perf_counter()
        history = planner_data_rounds(
            cfg, facts, model, loss, buffer, train_data, updates, run_dir, resolved, logger, heldout_episodes,
            diagnose_kwargs, run, history, walls,
        )  # fmt: skip
        walls["planner_rounds_s"] = walls.get("planner_rounds_s", 0.0) + time.perf_counter() - t0
        model.eval()
    calibration = calibrate(cfg, model, heldout_episodes)
    if not run.reached("trained"):
        run.restore_rng_at("world_model")  # stopped after its last epoch, before the checkpoint
        save_checkpoint(
            run_dir / CHECKPOINT,
            model,
            metadata={"env": OmegaConf.to_container(cfg.env), "run_name": run.name, "config": resolved},
            overwrite=cfg.overwrite or run.resumed,  # a resumed run may have written it just before it stopped
        )
        run.save("trained", model=model.state_dict(), optimizer=None, history=history, walls=walls)
        run.state["rng_trained"] = run.state["rng"]
    log_figure(logger, "training_curves", plot_training_curves(history, run_dir / "training_curves.png"))

    # The diagnostic draws samples: a run resumed after this point draws them again from where they were drawn.
    run.restore_rng_at("trained")
    if run.resumed and run.reached("value"):
        set_rng_state(run.state["rng_trained"])
    t0 = time.perf_counter()
    profile = diagnose_compound_error(model, heldout_episodes, **diagnose_kwargs)
    walls["diagnose_s"] = time.perf_counter() - t0
    log_figure(logger, "compound_error", plot_compound_error(profile, run_dir / "compound_error.png", title=run.name))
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
        "confidence_calibration": calibration,
        "updates_per_epoch": updates,
        "data": data_info,
        "wall_times": walls,
    }


def calibrate(cfg: DictConfig, model, heldout_episodes, report: bool = True) -> dict | None:
    """The model's confidence thresholds on the held-out episodes (saved with its checkpoint), drawn from a
    generator of their own so that the run's random stream, and every result after it, is unchanged."""
    if not model.learned or not model.confidence_signals:
        return None
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        thresholds = calibrate_confidence(
            model, heldout_episodes, quantile=cfg.diagnose.calibration_quantile, warmup=cfg.diagnose.warmup
        )
    if report:
        print(
            f"confidence thresholds ({cfg.diagnose.calibration_quantile:.0%} of the held-out one-step values): "
            + ", ".join(f"{k} {v:.4g}" for k, v in sorted(thresholds.items()))
        )
    return {"quantile": cfg.diagnose.calibration_quantile, "thresholds": thresholds}


def collection_planner(cfg: DictConfig) -> DictConfig:
    """The planner settings of the planner-collected rounds: with ``collect.exploration_bonus`` > 0 the
    ensemble's disagreement is a bonus (``planner.uncertainty.penalty = -bonus``): targeted collection."""
    bonus = float(cfg.collect.exploration_bonus)
    if bonus == 0:
        return cfg.planner
    planner = OmegaConf.create(OmegaConf.to_container(cfg.planner, resolve=True))
    planner.uncertainty.penalty = -bonus
    planner.uncertainty.signal = "disagreement"
    return planner


def round_summary(cfg: DictConfig, model, data, round_: int) -> dict:
    """What a planner round's episodes say before the model trains on them: their mean return and the model's
    one-step error on them (normalised RMSE; where the agent went, how wrong the model was there). Drawn from
    a generator of its own, so the run's random stream is unchanged."""
    episodes = split_episodes(data)
    lengths = episode_lengths(data)
    returns = float(data[keys.NEXT, keys.REWARD].sum()) / len(lengths)
    usable = [e for e in episodes if e.shape[0] >= cfg.diagnose.warmup + 2]
    error = float("nan")
    if usable:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed + round_)
            profile = diagnose_compound_error(model, usable, max_horizon=1, warmup=cfg.diagnose.warmup, stride=1,
                                              scale=getattr(model, "obs_scale", None))  # fmt: skip
        error = profile["mean_errors"][1]
    summary = {"round_return": returns, "round_one_step_error": error}
    constraint = job_constraint(cfg)
    if constraint is not None:
        violated = sum(float(step_violations(ep[keys.NEXT, keys.OBSERVATION], ep[keys.ACTION], constraint).sum())
                       for ep in episodes)  # fmt: skip
        summary["round_violations"] = violated / len(lengths)  # per episode
    if keys.SAFE_MODE in data.keys():
        summary["round_interventions"] = float(data[keys.SAFE_MODE].float().sum()) / len(lengths)
    return summary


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
    run: RunProgress,
    history: list,
    walls: dict,
) -> list:
    """Collect with the MPC agent, add the episodes to the buffer, train on; ``collect.planner_rounds`` times.

    Random-policy data rarely shows what acting well leads to (CartPole's random
    episodes fall within about 22 steps): episodes of the planner itself cover
    the states it will plan from. Each round's episodes are saved under
    ``data/planner_round_<r>`` with their provenance; the agent plans without a
    terminal value (none is learned yet), and with ``planner.horizon=auto`` at
    the horizon the diagnostic recommends for the model of that round. Each
    round trains with a fresh optimiser, on all the data so far; a resumed run
    reloads the rounds it saved. Returns the whole history (the rounds' epochs appended).
    """
    spec = gym.spec(cfg.env.id)
    keep = list(train_data.keys(True, True))
    first_epochs, per_round = cfg.train.epochs, cfg.collect.planner_epochs
    for round_ in range(1, cfg.collect.planner_rounds + 1):
        folder = run_dir / "data" / f"planner_round_{round_}"
        offset = first_epochs + (round_ - 1) * per_round
        epochs_done = min(max(run.state.get("epoch", 0) - offset, 0), per_round)
        if round_ <= run.state.get("round", 0):
            data, _ = load_dataset(folder)  # collected before the run was stopped
            summary = run.state.get("round_summary") or round_summary(cfg, model, data, round_)
        else:
            run.restore_rng_at("world_model", epoch=offset)
            seed = cfg.seed + PLANNER_SEED_OFFSET + round_
            env = build_env(cfg.env, seed=seed)
            recommended = None
            if cfg.planner.horizon == "auto":
                recommended = diagnose_compound_error(model, heldout, **diagnose_kwargs)["recommended_max_horizon"]
            horizon = planning_horizon(cfg.planner, recommended)
            # This round's model (fine-tuned on the rounds before): its planner and safe agent read the thresholds.
            calibration = calibrate(cfg, model, heldout, report=False)
            agent = build_agent(collection_planner(cfg), model, facts["action_spec"], None, horizon,
                                agent_cfg=cfg.agent, constraint=cfg.constraint)  # fmt: skip
            with planning_precision(model, cfg.planner.dtype, facts["action_spec"]):
                data = collect_episodes(
                    env, cfg.collect.planner_episodes, policy=agent, frames_per_batch=cfg.collect.frames_per_batch,
                    progress=cfg.progress,
                )  # fmt: skip
            env.close()
            # The safe agent's record of each step (whether it replaced the plan, the gated signal, the plan) is
            # saved with the episodes; training reads the data's own entries.
            recorded = [k for k in (keys.SAFE_MODE, keys.PLANNED_ACTION, getattr(agent, "signal", None))
                        if k is not None and k in data.keys()]  # fmt: skip
            data = data.select(*keep, *recorded)
            provenance = {
                "env_id": cfg.env.id,
                "env_version": spec.version,
                "split": f"planner_round_{round_}",
                "env_seed": seed,
                "torch_seed": cfg.seed,
                "policy": f"MPC agent ({cfg.planner.name}, H={horizon}, {agent.planner.imagined_steps} imagined steps "
                f"per control step) on the model after {offset} epochs",
                "config": resolved,
            }
            save_or_match(data, folder, provenance)
            summary = round_summary(cfg, model, data, round_)
            for name, value in sorted(((calibration or {}).get("thresholds") or {}).items()):
                summary[f"round_threshold_{name}"] = value  # what this round's agent gated and planned against
            run.save("round_data", round=round_, model=model.state_dict(), optimizer=None, history=history, walls=walls,
                     round_summary=summary)  # fmt: skip
        data = data.select(*keep)
        extend_buffer(buffer, data)
        if epochs_done == per_round:
            continue
        lengths = episode_lengths(data)
        print(
            f"planner round {round_}: {len(lengths)} episodes, "
            f"mean return {summary['round_return']:.1f}, mean length {float(lengths.float().mean()):.1f} steps, "
            f"one-step error of the model on them {summary['round_one_step_error']:.4f}; "
            f"training {per_round} epochs"
        )
        optimizer = torch.optim.Adam([p for p in loss.parameters() if p.requires_grad], lr=cfg.train.lr)
        if epochs_done > 0 and run.state.get("optimizer") is not None:
            optimizer.load_state_dict(run.state["optimizer"])
        run.restore_rng_at("round_data", round=round_)
        run.restore_rng_at("world_model", round=round_)

        def tag(epoch, record, opt, round_=round_, summary=summary):
            record["planner_round"] = round_
            record.update(summary)
            if logger is not None:
                for k, v in record.items():
                    if k not in ("epoch", "planner_round"):
                        logger.log_scalar(f"train/{k}", v, step=epoch)

        saver = run.epoch_saver(model, history, walls, final_epoch=offset + per_round, round_=round_)
        history += train_world_model(
            loss, buffer, epochs=per_round, updates=updates, lr=cfg.train.lr, grad_clip=cfg.train.grad_clip,
            logger=None, progress=cfg.progress, optimizer=optimizer, start_epoch=epochs_done, epoch_offset=offset,
            on_epoch_end=lambda epoch, record, opt: (tag(epoch, record, opt), saver(epoch, record, opt)),
            skip_nonfinite=cfg.train.nonfinite == "skip",
        )  # fmt: skip
        model.eval()
    return history


def value_per_member(value_cfg, model) -> bool:
    """``value.per_member``: one actor-critic per ensemble member, each in its member's latent space and
    imagination (:class:`~rssm_mpc.models.MemberActorCritics`); ``auto``: for every model of more than one
    member. ``false``: one actor-critic on the ensemble's joint state, in the ensemble's imagination. A model
    of one member (one RSSM, or an ensemble of one) always gets the one actor-critic, whatever the setting."""
    setting = value_cfg.get("per_member", "auto")
    several = len(model.members()) > 1
    return several if setting == "auto" else bool(setting) and several


def train_value(
    cfg: DictConfig, model, train_data, run_dir: Path, logger, action_spec, overwrite: bool = False
) -> tuple[LatentActorCritic | MemberActorCritics, list]:
    """The planner's terminal value: an actor-critic trained in the model's imagination (with
    ``value.per_member``, one per ensemble member in that member's imagination, one member after the other;
    each history record then names its ``member``)."""
    start_h, start_s = posterior_states(model, split_episodes(train_data))
    value_scale = (
        float(model.reward_scale) / (1.0 - cfg.value.gamma)
        if cfg.value.gamma < 1
        else float(model.reward_scale) * cfg.value.horizon
    )
    low, high = action_spec.space.low, action_spec.space.high
    settings = dict(
        updates=cfg.value.updates,
        horizon=cfg.value.horizon,
        batch_size=cfg.value.batch_size,
        gamma=cfg.value.gamma,
        lam=cfg.value.lam,
        actor_lr=cfg.value.actor_lr,
        critic_lr=cfg.value.critic_lr,
        entropy_weight=cfg.value.entropy_weight,
        target_tau=cfg.value.target_tau,
        progress=cfg.progress,
    )
    if value_per_member(cfg.value, model):
        members = model.members()
        det, stoch = members[0].det_size, members[0].stoch_size
        actor_critic = MemberActorCritics(
            len(members), det, stoch, low, high, hidden_size=cfg.value.hidden_size,
            value_scale=value_scale,
        ).to(model.device)  # fmt: skip
        history = []
        starts = zip(start_h.split(det, -1), start_s.split(stoch, -1))
        for e, (member, ac, (h, s)) in enumerate(zip(members, actor_critic.members_list, starts)):
            records = train_actor_critic(member, ac, h, s, logger=logger, log_prefix=f"value/member{e}", **settings)
            history.extend(dict(record, member=e) for record in records)
        actor_critic.eval()
    else:
        actor_critic = LatentActorCritic(
            model.det_size, model.stoch_size, low, high, hidden_size=cfg.value.hidden_size, value_scale=value_scale
        ).to(model.device)
        history = train_actor_critic(model, actor_critic, start_h, start_s, logger=logger, **settings)
    save_checkpoint(run_dir / VALUE, actor_critic, metadata={"gamma": cfg.value.gamma}, overwrite=overwrite)
    return actor_critic, history


class RunProgress:
    """The resumable state of one training run (:mod:`rssm_mpc.jobs.resume`), saved as the run goes.

    ``state`` is what the interrupted run saved (empty for a new run); :meth:`restore_rng` puts
    the random number generators back where that run saved them, once, at the point where the
    saved run stopped (each point names itself), so the resumed run draws what the uninterrupted one drew.
    """

    def __init__(self, run_dir: Path, config: dict, name: str, every: int, state: dict | None = None):
        self.run_dir, self.config, self.name, self.every = run_dir, config, name, every
        self.resumed = state is not None
        self.state: dict = dict(state or {})
        # A run saved at its start draws from the seed alone, which the job sets anyway.
        self._rng_pending = self.resumed and self.state.get("phase") != "start"
        self.last_saved = self.state.get("phase")

    def reached(self, phase: str) -> bool:
        """Whether the saved run got to (or past) ``phase``."""
        saved = self.state.get("phase")
        return saved is not None and PHASES.index(saved) >= PHASES.index(phase)

    def restore_rng_at(self, phase: str, **match) -> None:
        """Restore the generators if the saved run stopped exactly here: in ``phase``, with the ``match``ing
        fields (so a point the run had passed, or not reached, leaves them alone). Once per run."""
        if not self._rng_pending or self.state.get("phase") != phase:
            return
        if any(self.state.get(k, 0 if k in ("epoch", "round") else None) != v for k, v in match.items()):
            return
        self._rng_pending = False
        set_rng_state(self.state["rng"])

    def save(self, phase: str, **fields) -> None:
        self._rng_pending = False  # from here on the generators are this process's own
        self.state = {**self.state, **fields, "phase": phase, "config": self.config, "run_name": self.name,
                      "rng": rng_state()}  # fmt: skip
        save_state(self.run_dir, self.state)
        self.last_saved = f"{phase}" + (f" (epoch {self.state['epoch']})" if "epoch" in self.state else "")

    def epoch_saver(self, model, history: list, walls: dict, final_epoch: int, round_: int = 0):
        """``on_epoch_end`` of :func:`train_world_model`: saves every ``every`` epochs and after ``final_epoch``."""
        done = list(history)

        def save(epoch: int, record: dict, optimizer) -> None:
            done.append(record)
            if epoch % self.every == 0 or epoch == final_epoch:
                self.save("world_model", epoch=epoch, round=round_ or self.state.get("round", 0),
                          model=model.state_dict(), optimizer=optimizer.state_dict(), history=list(done),
                          walls=dict(walls))  # fmt: skip

        return save

    def finish(self) -> None:
        """The run is complete (its results are written): the state, and the record of an earlier failure
        the resumed run got past, are no longer needed."""
        (self.run_dir / STATE).unlink(missing_ok=True)
        (self.run_dir / FAILURE).unlink(missing_ok=True)


def prepare_run_dir(cfg: DictConfig, run_dir: Path, resolved: dict) -> tuple[Path, dict | None, bool]:
    """Where the run writes, and the state it continues from: ``(run_dir, state or None, complete)``.

    A new run refuses a directory that holds a run (partial or complete) unless ``overwrite=true``,
    which first moves the earlier run's files into ``replaced_<time>/``. ``resume=<dir>`` continues the
    run in ``dir``; ``resume=auto`` continues the run in ``run_dir`` if there is one and starts one
    otherwise. ``complete`` is true when the directory already holds a finished run.
    """
    resume = cfg.resume
    if resume not in (None, "auto"):
        if cfg.overwrite:
            raise ValueError("resume=<run dir> continues a run and overwrite=true starts one afresh: set one of them")
        run_dir = Path(resume).expanduser()
        if not run_dir.is_dir():
            raise FileNotFoundError(f"resume={resume!r}: no such run directory")
        if (run_dir / RESULTS).is_file():
            return run_dir, None, True
        state = load_state(run_dir)
        if state is None:
            raise ResumeError(
                f"resume={resume!r}: {run_dir} holds no {STATE}, so there is nothing to continue (a run stopped "
                "before it started, or one written by an older version); start a new run"
            )
        return run_dir, _checked(state, resolved, run_dir, cfg), False
    if resume == "auto" and not cfg.overwrite:
        if (run_dir / RESULTS).is_file():
            return run_dir, None, True
        state = load_state(run_dir)
        if state is not None:
            return run_dir, _checked(state, resolved, run_dir, cfg), False
    present = [name for name in RUN_FILES if (run_dir / name).exists()]
    if present and cfg.overwrite:
        aside = run_dir / f"replaced_{_dt.datetime.now():%Y%m%d-%H%M%S-%f}"
        aside.mkdir()
        for name in present:
            (run_dir / name).rename(aside / name)
        print(f"overwrite=true: the earlier run's files ({', '.join(present)}) moved to {aside}")
    elif present:
        state = load_state(run_dir)
        if state is not None:
            raise FileExistsError(
                f"{run_dir} already holds a partial run (stopped {describe(state, cfg.train.epochs)}); "
                f"continue it with resume={run_dir}, or start over with overwrite=true"
            )
        raise FileExistsError(
            f"{run_dir} already holds {present[0]}; choose another hydra.run.dir, continue a stopped run with "
            "resume=<dir>, or set overwrite=true (the earlier files are moved aside)"
        )
    return run_dir, None, False


def _checked(state: dict, resolved: dict, run_dir: Path, cfg: DictConfig) -> dict:
    differences = config_differences(state.get("config", {}), resolved)
    if differences:
        raise ResumeError(
            f"cannot resume {run_dir}: these settings differ from the stopped run's: {'; '.join(differences[:6])}"
            f"{' ...' if len(differences) > 6 else ''}. Resume with the same settings, or start a new run"
        )
    print(f"resuming {run_dir}: stopped {describe(state, cfg.train.epochs)}")
    return state


def write_failure(run_dir: Path, err: BaseException, run: RunProgress | None) -> None:
    """``failure.json``: what stopped the run, where, and how to go on (a sweep lists its failed cells by it)."""
    interrupted = isinstance(err, KeyboardInterrupt)
    record = {
        "error": type(err).__name__,
        "message": str(err) or ("interrupted" if interrupted else ""),
        "last_saved_state": None if run is None else run.last_saved,
        "traceback": traceback.format_exception(err)[-6:],
        "hint": f"continue with resume={run_dir}" if run is not None and run.last_saved else "start again",
    }
    try:
        write_json(run_dir / FAILURE, record, overwrite=True)
    except OSError:
        pass


def run_training(cfg: DictConfig, run_dir: Path, job_number: int | None = None) -> dict:
    """The main job: (collect, train, diagnose,) learn the terminal value, plan and evaluate; all into ``run_dir``.

    Resumable: with ``resume=<run dir>`` (or ``resume=auto``) a stopped run continues from its last
    saved state and reaches what the uninterrupted run would have (:mod:`rssm_mpc.jobs.resume`).
    """
    t_start = time.perf_counter()
    facts = check_train_config(cfg)
    resolved = OmegaConf.to_container(cfg, resolve=True)
    run_dir, state, complete = prepare_run_dir(cfg, Path(run_dir), resolved)
    if complete:
        print(f"{run_dir} holds a finished run ({RESULTS}); nothing to do")
        return json.loads((run_dir / RESULTS).read_text())
    run_dir.mkdir(parents=True, exist_ok=True)
    set_threads(cfg.threads)
    seed_everything(cfg.seed)
    model_name = cfg.model._target_.rsplit(".", 1)[-1].lower()
    name = state["run_name"] if state else run_name(cfg, model_name, job_number)
    run = RunProgress(run_dir, resolved, name, cfg.train.checkpoint_every, state)
    logger = None
    try:
        if not run.resumed:
            run.save("start")
        logger = job_logger(cfg, name, run_dir, resolved, group=f"{cfg.env.name}__{model_name}", run_id=name)
        results: dict[str, Any] = {"run_name": name, "torch_threads": torch.get_num_threads()}
        walls: dict[str, float] = {}
        if facts["learned"]:
            trained = train_model(cfg, facts, run_dir, resolved, logger, run)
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
            results.update({"wall_times": walls, "config": resolved, "reproduce": reproducibility(cfg)})
            write_json(run_dir / RESULTS, results)
            run.finish()
            print(f"eval.enabled=false: no value, no planning. Run directory: {run_dir}")
            return results

        profile = results["error_profile"]
        horizon = planning_horizon(cfg.planner, profile["recommended_max_horizon"] if profile else None)
        if cfg.planner.horizon == "auto":
            print(f"planner.horizon=auto: planning with the diagnostic's recommended horizon {horizon}")

        value_module = policy_module = None
        terminal_value = uses_terminal_value(cfg.planner, facts["action_spec"])
        policy_prior = uses_policy_prior(cfg.planner, available=terminal_value and facts["learned"])
        if (terminal_value or policy_prior) and facts["learned"]:
            if run.reached("value"):
                actor_critic = load_checkpoint(run_dir / VALUE, model.device)[0]
                value_history = run.state["value_history"]
            else:
                t0 = time.perf_counter()
                actor_critic, value_history = train_value(
                    cfg,
                    model,
                    train_data,
                    run_dir,
                    logger,
                    facts["action_spec"],
                    overwrite=cfg.overwrite or run.resumed,
                )
                walls["value_s"] = time.perf_counter() - t0
                run.save("value", value_history=value_history, walls=walls)
            value_module = actor_critic.value_module() if terminal_value else None
            policy_module = actor_critic.policy_module(deterministic=False) if policy_prior else None
            results["value_history"] = value_history
        elif terminal_value:
            print("planner.terminal_value: the known-dynamics model has no learned latent value; planning without one")

        run.restore_rng_at("value")
        t0 = time.perf_counter()
        evaluation = evaluate_planner(
            cfg, model, facts["action_spec"], value_module, logger, run_dir, horizon, policy_module
        )
        walls["eval_s"] = time.perf_counter() - t0
        walls["total_s"] = time.perf_counter() - t_start
        results.update(
            {**evaluation, "wall_times": walls, "resumed": run.resumed, "config": resolved,
             "reproduce": reproducibility(cfg)}
        )  # fmt: skip
        write_json(run_dir / RESULTS, results)
        run.finish()
        print(f"run directory: {run_dir} (total {walls['total_s']:.0f} s)")
        return results
    except BaseException as err:
        write_failure(run_dir, err, run)
        if isinstance(err, FloatingPointError) and run.last_saved:
            raise FloatingPointError(
                f"{err}. The last good state ({run.last_saved}) is in {run_dir / STATE}: resume={run_dir} "
                "continues from it with the same settings"
            ) from None
        raise
    finally:
        close_logger(logger)
