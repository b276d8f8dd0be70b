"""The phases of a training run (:mod:`rssm_mpc.jobs.runner`): collect, fit, planner-collected rounds,
calibrate and checkpoint, diagnose, value. The evaluation phase, which every planning job shares, is
:class:`rssm_mpc.jobs.evaluate.EvaluatePhase`.

Every phase reads the job's resolved settings (:class:`TrainJob`) and the parts the phases before it
made (:class:`Parts`), and writes its own into the latter; what it returns is plain data the runner
saves, which :meth:`restore` reads back when a resumed run skips the phase.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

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
from rssm_mpc.data.envs import env_version
from rssm_mpc.diagnostics import (
    OPEN_LOOP_STEPS,
    CompoundErrorHook,
    calibrate_confidence,
    calibrate_errors,
    diagnose_compound_error,
    diagnose_termination,
    open_loop_prediction,
    profile_scalars,
    summarize_profile,
)
from rssm_mpc.evaluation import step_violations
from rssm_mpc.files import sha256
from rssm_mpc.jobs.build import build_agent, build_env, build_model, job_constraint, planning_precision
from rssm_mpc.jobs.checks import check_data_fits_settings, planning_horizon
from rssm_mpc.jobs.resume import ResumeError
from rssm_mpc.jobs.rundir import CHECKPOINT, OPEN_LOOP_FIGURE, VALUE
from rssm_mpc.jobs.runner import PhaseStep
from rssm_mpc.loggers import log_figure, log_summary
from rssm_mpc.models import LatentActorCritic, MemberActorCritics, load_checkpoint, save_checkpoint
from rssm_mpc.plotting import plot_compound_error, plot_open_loop_prediction, plot_training_curves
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
#: Remedies a resume may change after the world model's training diverged.
FIT_REMEDIES = {"train.lr": "<lower>", "train.grad_clip": "<lower>", "train.nonfinite": "skip"}


@dataclass
class TrainJob:
    """A training run's settings, resolved once when the job starts (what the phases read).

    ``cfg`` is the composed config (read only), ``config`` its resolved form (saved with every state
    and the results); the rest is derived from them and the env's specs.
    """

    cfg: DictConfig
    config: dict
    run_dir: Path
    name: str
    device: torch.device
    obs_dim: int
    action_dim: int
    action_spec: Any
    learned: bool
    terminal_value: bool
    policy_prior: bool
    logger: Any = None

    @property
    def online(self) -> bool:
        """``schedule=online``: the agent learns as it collects (:mod:`rssm_mpc.jobs.online`)."""
        return self.cfg.get("schedule", {}).get("name") == "online"

    @property
    def value_needed(self) -> bool:
        """Whether the run learns the terminal value (and its actor, the policy prior)."""
        return self.learned and (self.terminal_value or self.policy_prior)


@dataclass
class Parts:
    """What the phases make, in the order they make it."""

    train_data: Any = None
    heldout_episodes: list = field(default_factory=list)
    data_info: dict = field(default_factory=dict)
    model: Any = None
    loss: Any = None
    buffer: Any = None
    updates: int = 0
    history: list = field(default_factory=list)
    calibration: dict | None = None
    profile: dict | None = None
    actor_critic: Any = None
    obs_scale: Any = None
    value_history: list = field(default_factory=list)
    curve: list = field(default_factory=list)


def provenance(job: TrainJob, split: str, seed: int, policy: str) -> dict:
    cfg = job.cfg
    return {"env_id": cfg.env.id, "env_version": env_version(cfg.env.id), "split": split, "env_seed": seed,
            "torch_seed": cfg.seed, "policy": policy, "config": job.config}  # fmt: skip


def save_or_match(data, folder: Path, record: dict) -> None:
    """Save a dataset, or (a resumed run that was stopped between saving it and recording it) check that the
    saved one is what was collected again."""
    if not folder.exists():
        save_dataset(data, folder, record)
        return
    saved, _ = load_dataset(folder)
    same = set(saved.keys(True, True)) == set(data.keys(True, True)) and saved.shape == data.shape
    if not same or not all(torch.equal(saved[k], data[k]) for k in data.keys(True, True)):
        raise ResumeError(
            f"{folder} holds other episodes than the resumed run collects again; it was not written by this run. "
            "Start a new run (another hydra.run.dir)"
        )


class CollectPhase:
    """Training and held-out random-policy episodes, collected (and saved under ``data/``) or loaded.

    Each split is checked against the settings that depend on the data as soon as it exists. Writes
    ``parts.train_data``, ``parts.heldout_episodes``, ``parts.data_info``.
    """

    name, remedies = "collect", {}

    def __init__(self, job: TrainJob, parts: Parts):
        self.job, self.parts = job, parts

    def splits(self):
        cfg = self.job.cfg
        source = cfg.schedule if self.job.online else cfg.collect  # online: the seed episodes
        episodes = source.seed_episodes if self.job.online else source.episodes
        return (("train", cfg.seed, episodes),
                ("heldout", cfg.seed + HELDOUT_SEED_OFFSET, source.heldout_episodes))  # fmt: skip

    def run(self, step: PhaseStep) -> dict:
        cfg = self.job.cfg
        if cfg.collect.load_from is not None:
            return self.restore({})
        done = list((step.partial or {}).get("splits", []))
        data, info = {}, {}
        for split, seed, episodes in self.splits():
            folder = self.job.run_dir / "data" / split
            if split in done:
                data[split], record = load_dataset(folder)
            else:
                step.resume_random_streams()
                data[split], record = self.collect(split, seed, episodes, folder)
                done.append(split)
                step.save(len(done), splits=list(done))
            check_data_fits_settings(cfg, data[split], split)
            info[split] = {k: v for k, v in record.items() if k not in ("config", "files")}
        self.keep(data["train"], data["heldout"], info)
        return {"data_info": info}

    def collect(self, split: str, seed: int, episodes: int, folder: Path):
        cfg = self.job.cfg
        env = build_env(cfg.env, seed=seed)
        scale = cfg.collect.random_action_scale
        policy = None if scale == 1.0 else ScaledRandomPolicy(env.action_spec, scale)
        data = collect_episodes(env, episodes, policy=policy, frames_per_batch=cfg.collect.frames_per_batch,
                                progress=cfg.progress)  # fmt: skip
        env.close()
        described = ("uniform random over the action spec" if policy is None
                     else f"uniform random over the central {scale:g} of the action spec's bounds")  # fmt: skip
        save_or_match(data, folder, provenance(self.job, split, seed, described))
        return data, read_provenance(folder)  # as saved, as a resumed run reads it

    def keep(self, train, heldout, info: dict) -> None:
        self.parts.train_data, self.parts.heldout_episodes = train, split_episodes(heldout)
        self.parts.data_info = info
        print(f"data: {train.shape[0]} training frames, {heldout.shape[0]} held-out frames")

    def restore(self, outputs: dict) -> dict:
        cfg = self.job.cfg
        if cfg.collect.load_from is None:
            train, _ = load_dataset(self.job.run_dir / "data" / "train")
            heldout, _ = load_dataset(self.job.run_dir / "data" / "heldout")
            self.keep(train, heldout, outputs["data_info"])
            return outputs
        source = Path(cfg.collect.load_from).expanduser()
        train, train_info = load_dataset(source / "train")
        heldout, heldout_info = load_dataset(source / "heldout")
        for record, split in ((train_info, "train"), (heldout_info, "heldout")):
            if record.get("env_id") != cfg.env.id:
                raise ValueError(
                    f"collect.load_from={cfg.collect.load_from}: its {split} data is of {record.get('env_id')} "
                    f"but env.id={cfg.env.id}"
                )
        check_data_fits_settings(cfg, train, "train")
        check_data_fits_settings(cfg, heldout, "heldout")
        info = {"loaded_from": str(source), **{k: v for k, v in train_info.items() if k != "files"}}
        self.keep(train, heldout, info)
        return {"data_info": info}


def diagnose_settings(cfg: DictConfig, parts: Parts) -> dict:
    return dict(max_horizon=cfg.diagnose.max_horizon, warmup=cfg.diagnose.warmup, stride=cfg.diagnose.stride,
                scale=parts.obs_scale)  # fmt: skip


def plain(value: Any) -> Any:
    """Plain Python data (what a saved state holds): numpy and tensor numbers as floats and lists."""
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, torch.Tensor):
        return plain(value.tolist())
    if hasattr(value, "item") and hasattr(value, "dtype"):  # a numpy scalar
        return value.item()
    return value


def fit_optimizer(job: TrainJob, parts: Parts, saved: dict | None):
    """A fresh Adam over the loss's parameters, or the saved one (at the learning rate of the settings: a resume
    after a divergence may lower it)."""
    optimizer = torch.optim.Adam([p for p in parts.loss.parameters() if p.requires_grad], lr=job.cfg.train.lr)
    if saved is not None and saved.get("optimizer") is not None:
        optimizer.load_state_dict(saved["optimizer"])
        for group in optimizer.param_groups:
            group["lr"] = job.cfg.train.lr
    return optimizer


class FitPhase:
    """The world model trained on the random-policy episodes (resumes at its last saved epoch).

    Reads ``parts.train_data`` and ``parts.heldout_episodes``; writes ``parts.model``, ``parts.loss``,
    ``parts.buffer``, ``parts.updates`` and ``parts.history``.
    """

    name, remedies = "fit", FIT_REMEDIES

    def __init__(self, job: TrainJob, parts: Parts):
        self.job, self.parts = job, parts

    def set_up(self, capacity: int | None = None) -> None:
        cfg, parts, job = self.job.cfg, self.parts, self.job
        data = parts.train_data
        # Room for the planner's own episodes, if any: a full buffer would overwrite the oldest frames.
        extra = cfg.collect.planner_rounds * cfg.collect.planner_episodes * cfg.env.max_episode_steps
        capacity = data.shape[0] + (extra if capacity is None else capacity)
        parts.buffer = make_sequence_buffer(data, cfg.train.batch_size, cfg.train.seq_len, capacity=capacity,
                                            device=job.device)  # fmt: skip
        parts.model = build_model(cfg.model, job.obs_dim, job.action_dim).to(job.device)
        stats = data_statistics(data)
        parts.model.set_normalization(**stats)
        parts.obs_scale = stats["obs_scale"]
        t = cfg.train
        parts.loss = ELBOLoss(
            parts.model, kl_balance=t.kl_balance, free_nats=t.free_nats, obs_weight=t.obs_weight,
            reward_weight=t.reward_weight, kl_weight=t.kl_weight,
            overshooting_distance=t.overshooting.distance if t.overshooting.enabled else 0,
            overshooting_weight=t.overshooting.weight,
        )  # fmt: skip
        parts.updates = t.updates_per_epoch or updates_per_epoch(data.shape[0], t.batch_size, t.seq_len)

    def run(self, step: PhaseStep) -> dict:
        cfg, parts = self.job.cfg, self.parts
        self.set_up()
        saved = step.partial
        if saved is not None:
            parts.model.load_state_dict(saved["model"])
        history, done = list((saved or {}).get("history", [])), (saved or {}).get("epoch", 0)
        hooks = []
        if cfg.diagnose.interval > 0:
            hook = CompoundErrorHook(parts.model, parts.heldout_episodes, interval=cfg.diagnose.interval,
                                     **diagnose_settings(cfg, parts))  # fmt: skip
            hook.load_state_dict({"calls": done})  # it counts its calls
            hooks.append(hook)
        optimizer = fit_optimizer(self.job, parts, saved)
        step.resume_random_streams()
        epochs = cfg.train.epochs

        def save(epoch: int, record: dict, optimizer) -> None:
            history.append(record)
            if epoch % cfg.train.checkpoint_every == 0 or epoch == epochs:
                step.save(epoch, epoch=epoch, model=parts.model.state_dict(), optimizer=optimizer.state_dict(),
                          history=list(history))  # fmt: skip

        train_world_model(
            parts.loss, parts.buffer, epochs=epochs, updates=parts.updates, lr=cfg.train.lr,
            grad_clip=cfg.train.grad_clip, logger=self.job.logger, epoch_hooks=hooks, progress=cfg.progress,
            optimizer=optimizer, start_epoch=done, on_epoch_end=save, skip_nonfinite=cfg.train.nonfinite == "skip",
        )  # fmt: skip
        parts.model.eval()
        parts.history = history
        return {"model": parts.model.state_dict(), "history": history}

    def restore(self, outputs: dict) -> None:
        self.set_up()
        self.parts.model.load_state_dict(outputs["model"])
        self.parts.model.eval()
        self.parts.history = list(outputs["history"])


def own_stream(device, seed: int | None = None):
    """A random stream of its own for a side computation (calibration, a figure, a summary): the generators of
    the CPU and of ``device`` (a GPU's, where it is one) are restored afterwards, so the run's own stream goes on
    as if nothing had drawn; with ``seed``, the side computation starts from it."""
    device = torch.device(device)

    @contextmanager
    def forked():
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
            if seed is not None:
                torch.manual_seed(seed)
            yield

    return forked()


def calibrate_model_errors(cfg: DictConfig, model, heldout_episodes) -> None:
    """The model's k-step errors per observation dimension on the held-out episodes, where a tightened constraint
    reads them (``constraint.tighten``; saved with the checkpoint), drawn from a stream of their own."""
    constraint = job_constraint(cfg)
    if constraint is None or constraint.tighten is None or getattr(model, "image_shape", None) is not None:
        return
    settings = {"max_horizon": cfg.diagnose.max_horizon, "warmup": cfg.diagnose.warmup,
                "stride": cfg.diagnose.stride}  # fmt: skip
    usable = [e for e in heldout_episodes if e.shape[0] >= settings["warmup"] + settings["max_horizon"] + 1]
    if not usable:
        return
    with own_stream(model.device, cfg.seed):
        model.error_calibration = calibrate_errors(model, usable, **settings)


def calibrate(cfg: DictConfig, model, heldout_episodes, report: bool = True) -> dict | None:
    """The model's confidence thresholds on the held-out episodes (saved with its checkpoint), drawn from a
    generator of their own so that the run's random stream, and every result after it, is unchanged."""
    if not model.learned or not model.confidence_signals:
        return None
    quantile = cfg.diagnose.calibration_quantile
    with own_stream(model.device, cfg.seed):
        thresholds = calibrate_confidence(model, heldout_episodes, quantile=quantile, warmup=cfg.diagnose.warmup)
    calibrate_model_errors(cfg, model, heldout_episodes)
    if report:
        print(f"confidence thresholds ({quantile:.0%} of the held-out one-step values): "
              + ", ".join(f"{k} {v:.4g}" for k, v in sorted(thresholds.items())))  # fmt: skip
    return {"quantile": quantile, "thresholds": thresholds}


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
        with own_stream(model.device, cfg.seed + round_):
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


class PlannerRoundsPhase:
    """Collect with the MPC agent, add the episodes to the buffer, train on; ``collect.planner_rounds`` times.

    Random-policy data rarely shows what acting well leads to (CartPole's random episodes fall within about
    22 steps): episodes of the planner itself cover the states it will plan from. Each round's episodes are
    saved under ``data/planner_round_<r>`` with their provenance; the agent plans without a terminal value
    (none is learned yet), and with ``planner.horizon=auto`` at the horizon the diagnostic recommends for the
    model of that round. Each round trains with a fresh optimiser on all the data so far; a resumed run
    reloads the rounds it saved and continues at the last saved epoch. Appends to ``parts.history``.
    """

    name, remedies = "planner_rounds", FIT_REMEDIES

    def __init__(self, job: TrainJob, parts: Parts):
        self.job, self.parts = job, parts

    def point(self, round_: int, epoch: int) -> int:
        return (round_ - 1) * (self.job.cfg.collect.planner_epochs + 1) + 1 + epoch

    def run(self, step: PhaseStep) -> dict:
        cfg, parts = self.job.cfg, self.parts
        saved = step.partial
        if saved is not None:
            parts.model.load_state_dict(saved["model"])
            parts.history = list(saved["history"])
        for round_ in range(1, cfg.collect.planner_rounds + 1):
            folder = self.job.run_dir / "data" / f"planner_round_{round_}"
            here = saved if saved is not None and saved["round"] == round_ else None
            if saved is not None and saved["round"] > round_:
                extend_buffer(parts.buffer, load_dataset(folder)[0].select(*self.kept()))  # an earlier round
                continue
            if here is not None:
                data, summary = load_dataset(folder)[0], here["summary"]
            else:
                step.resume_random_streams()  # the previous round's (or the fit's) last epoch
                data, summary = self.collect(round_, folder)
                step.save(self.point(round_, 0), round=round_, epoch=0, summary=summary,
                          model=parts.model.state_dict(), history=list(parts.history), optimizer=None)  # fmt: skip
            extend_buffer(parts.buffer, data.select(*self.kept()))
            self.train(step, round_, data, summary, here)
        return {"model": parts.model.state_dict(), "history": parts.history}

    def kept(self) -> list:
        return list(self.parts.train_data.keys(True, True))

    def collect(self, round_: int, folder: Path):
        cfg, job, model = self.job.cfg, self.job, self.parts.model
        offset = cfg.train.epochs + (round_ - 1) * cfg.collect.planner_epochs
        seed = cfg.seed + PLANNER_SEED_OFFSET + round_
        env = build_env(cfg.env, seed=seed)
        recommended = None
        if cfg.planner.horizon == "auto":
            profile = diagnose_compound_error(model, self.parts.heldout_episodes, **diagnose_settings(cfg, self.parts))
            recommended = profile["recommended_max_horizon"]
        horizon = planning_horizon(cfg.planner, recommended)
        # This round's model (fine-tuned on the rounds before): its planner and safe agent read the thresholds.
        calibration = calibrate(cfg, model, self.parts.heldout_episodes, report=False)
        agent = build_agent(collection_planner(cfg), model, job.action_spec, None, horizon, agent_cfg=cfg.agent,
                            constraint=cfg.constraint)  # fmt: skip
        with planning_precision(model, cfg.planner.dtype, job.action_spec):
            data = collect_episodes(env, cfg.collect.planner_episodes, policy=agent,
                                    frames_per_batch=cfg.collect.frames_per_batch, progress=cfg.progress)  # fmt: skip
        env.close()
        # The safe agent's record of each step (whether it replaced the plan, the gated signal, the plan) is
        # saved with the episodes; training reads the data's own entries.
        recorded = [k for k in (keys.SAFE_MODE, keys.PLANNED_ACTION, getattr(agent, "signal", None))
                    if k is not None and k in data.keys()]  # fmt: skip
        data = data.select(*self.kept(), *recorded)
        policy = (f"MPC agent ({cfg.planner.name}, H={horizon}, {agent.planner.imagined_steps} imagined steps "
                  f"per control step) on the model after {offset} epochs")  # fmt: skip
        save_or_match(data, folder, provenance(job, f"planner_round_{round_}", seed, policy))
        summary = round_summary(cfg, model, data, round_)
        for name, value in sorted(((calibration or {}).get("thresholds") or {}).items()):
            summary[f"round_threshold_{name}"] = value  # what this round's agent gated and planned against
        return data, summary

    def train(self, step: PhaseStep, round_: int, data, summary: dict, saved: dict | None) -> None:
        cfg, parts, logger = self.job.cfg, self.parts, self.job.logger
        per_round = cfg.collect.planner_epochs
        offset = cfg.train.epochs + (round_ - 1) * per_round
        done = 0 if saved is None else saved["epoch"]
        if done == per_round:
            return
        lengths = episode_lengths(data)
        print(f"planner round {round_}: {len(lengths)} episodes, mean return {summary['round_return']:.1f}, mean "
              f"length {float(lengths.float().mean()):.1f} steps, one-step error of the model on them "
              f"{summary['round_one_step_error']:.4f}; training {per_round} epochs")  # fmt: skip
        optimizer = fit_optimizer(self.job, parts, saved if done > 0 else None)
        step.resume_random_streams()

        def on_epoch_end(epoch, record, optimizer):
            record["planner_round"] = round_
            record.update(summary)
            if logger is not None:
                for k, v in record.items():
                    if k not in ("epoch", "planner_round"):
                        logger.log_scalar(f"train/{k}", v, step=epoch)
            parts.history.append(record)
            local = epoch - offset
            if local % cfg.train.checkpoint_every == 0 or local == per_round:
                step.save(self.point(round_, local), round=round_, epoch=local, summary=summary,
                          model=parts.model.state_dict(), optimizer=optimizer.state_dict(),
                          history=list(parts.history))  # fmt: skip

        train_world_model(
            parts.loss, parts.buffer, epochs=per_round, updates=parts.updates, lr=cfg.train.lr,
            grad_clip=cfg.train.grad_clip, logger=None, progress=cfg.progress, optimizer=optimizer,
            start_epoch=done, epoch_offset=offset, on_epoch_end=on_epoch_end,
            skip_nonfinite=cfg.train.nonfinite == "skip",
        )  # fmt: skip
        parts.model.eval()

    def restore(self, outputs: dict) -> None:
        for round_ in range(1, self.job.cfg.collect.planner_rounds + 1):
            folder = self.job.run_dir / "data" / f"planner_round_{round_}"
            extend_buffer(self.parts.buffer, load_dataset(folder)[0].select(*self.kept()))
        self.parts.model.load_state_dict(outputs["model"])
        self.parts.model.eval()
        self.parts.history = list(outputs["history"])


class CheckpointPhase:
    """The trained model's confidence thresholds, ``checkpoint.pt`` and the training curves.

    Reads ``parts.model``, ``parts.history``; writes ``parts.calibration`` (and ``model.calibration``).
    """

    name, remedies = "checkpoint", {}

    def __init__(self, job: TrainJob, parts: Parts):
        self.job, self.parts = job, parts

    def run(self, step: PhaseStep) -> dict:
        job, parts = self.job, self.parts
        parts.calibration = calibrate(job.cfg, parts.model, parts.heldout_episodes)
        save_checkpoint(
            job.run_dir / CHECKPOINT, parts.model,
            metadata={"env": OmegaConf.to_container(job.cfg.env), "run_name": job.name, "config": job.config},
            overwrite=step.runner.resumed,  # a resumed run may have written it just before it stopped
        )  # fmt: skip
        figure = plot_training_curves(parts.history, job.run_dir / "training_curves.png")
        log_figure(job.logger, "training_curves", figure)
        return {"calibration": parts.calibration}

    def restore(self, outputs: dict) -> None:
        self.parts.calibration = outputs["calibration"]
        if self.parts.calibration is not None:
            self.parts.model.calibration = self.parts.calibration["thresholds"]
            calibrate_model_errors(self.job.cfg, self.parts.model, self.parts.heldout_episodes)


class DiagnosePhase:
    """The compound-error diagnostic on the held-out episodes (and termination, where the model predicts it).

    Reads ``parts.model``; writes ``parts.profile``; returns the results' ``error_profile``,
    ``one_step_prediction`` and ``termination_prediction``.
    """

    name, remedies = "diagnose", {}

    def __init__(self, job: TrainJob, parts: Parts):
        self.job, self.parts = job, parts

    def run(self, step: PhaseStep) -> dict:
        cfg, job, model = self.job.cfg, self.job, self.parts.model
        episodes = self.parts.heldout_episodes
        profile = plain(diagnose_compound_error(model, episodes, **diagnose_settings(cfg, self.parts)))
        log_figure(job.logger, "compound_error", plot_compound_error(profile, job.run_dir / "compound_error.png",
                                                                     title=job.name))  # fmt: skip
        print(summarize_profile(profile))
        if getattr(model, "image_shape", None) is not None:
            self.open_loop_figure(model, episodes)
        errors, baseline = profile["mean_errors"], profile["baseline_mean_errors"]
        one_step = {"model_rmse": errors[1], "no_change_rmse": baseline[1], "ratio": errors[1] / baseline[1]}
        print(f"one-step prediction on held-out episodes (normalised RMSE): model {one_step['model_rmse']:.4f}, "
              f"repeat-last-observation {one_step['no_change_rmse']:.4f} (ratio {one_step['ratio']:.3f})")  # fmt: skip
        termination = None
        if model.predicts_termination:
            termination = plain(diagnose_termination(model, self.parts.heldout_episodes))
            print(f"termination on held-out episodes: {termination['terminations']} of {termination['transitions']} "
                  f"transitions; recall {termination['recall']:.2f}, false alarms "
                  f"{termination['false_alarm_rate']:.3f} (p > 0.5)")  # fmt: skip
        self.log(profile, one_step, termination)
        outputs = {"error_profile": profile, "one_step_prediction": one_step, "termination_prediction": termination}
        self.restore(outputs)
        return outputs

    def open_loop_figure(self, model, episodes) -> None:
        """An image model's open-loop frames (``open_loop_prediction.png``), where an episode is long enough."""
        warmup, steps = self.job.cfg.diagnose.warmup, OPEN_LOOP_STEPS
        usable = [e for e in episodes if e.shape[0] >= warmup + max(steps) + 1][:3]
        if not usable:
            print(f"open-loop prediction figure: no held-out episode has {warmup + max(steps) + 1} steps")
            return
        with own_stream(model.device):  # the run's random stream stays as it was
            prediction = open_loop_prediction(model, usable, steps, start=warmup)
        path = plot_open_loop_prediction(prediction, self.job.run_dir / OPEN_LOOP_FIGURE, title=self.job.name)
        log_figure(self.job.logger, "open_loop_prediction", path)
        print("open-loop prediction (per-pixel RMSE, 0..255): "
              + ", ".join(f"k={k} {v:.1f}" for k, v in prediction["rmse"].items()))  # fmt: skip

    def log(self, profile: dict, one_step: dict, termination: dict | None) -> None:
        logger = self.job.logger
        if logger is None:
            return
        scalars = profile_scalars(profile, "diagnose")
        if termination is not None:
            scalars.update({f"diagnose/termination_{k}": v for k, v in termination.items()})
        scalars["diagnose/one_step_ratio_to_no_change"] = one_step["ratio"]
        for key, value in scalars.items():
            logger.log_scalar(key, value, step=self.job.cfg.train.epochs)
        log_summary(logger, {"recommended_horizon": profile["recommended_max_horizon"],
                             "one_step_error": profile["single_step_rmse"],
                             "growth_rate": profile["growth_rate"]})  # fmt: skip

    def restore(self, outputs: dict) -> None:
        self.parts.profile = outputs["error_profile"]


def value_per_member(value_cfg, model) -> bool:
    """``value.per_member``: one actor-critic per ensemble member, each in its member's latent space and
    imagination (:class:`~rssm_mpc.models.MemberActorCritics`); ``auto``: for every model of more than one
    member. ``false``: one actor-critic on the ensemble's joint state, in the ensemble's imagination. A model
    of one member (one RSSM, or an ensemble of one) always gets the one actor-critic, whatever the setting."""
    setting = value_cfg.get("per_member", "auto")
    several = len(model.members()) > 1
    return several if setting == "auto" else bool(setting) and several


def value_metadata(gamma: float, model_file: Path) -> dict:
    """What ``value.pt`` records beside its weights: its discount, and the checkpoint of the model it was learned
    on (its SHA-256), so that a planning job refuses it beside another model."""
    return {"gamma": gamma, "model_checkpoint": {"name": Path(model_file).name, "sha256": sha256(model_file)}}


def train_value(cfg: DictConfig, model, train_data, out_dir: Path, action_spec, model_file: Path, logger=None):
    """The value phase on its own (a benchmark's, outside a run): the actor-critic of ``cfg.value`` on ``model``
    (saved as ``model_file``) from the latent states of ``train_data``, saved as ``out_dir/value.pt``. Returns it
    and its history."""
    job = TrainJob(cfg=cfg, config={}, run_dir=Path(out_dir), name="", device=model.device, obs_dim=0,
                   action_dim=0, action_spec=action_spec, learned=True, terminal_value=True, policy_prior=True,
                   logger=logger)  # fmt: skip
    parts = Parts(train_data=train_data, model=model)
    history = ValuePhase(job, parts, model_file=Path(model_file)).run()["value_history"]
    return parts.actor_critic, history


def tagged(records: list, member: int | None) -> list:
    """History records of one member's actor-critic, naming it (``None``: the one actor-critic)."""
    return list(records) if member is None else [dict(r, member=member) for r in records]


def own(history: list, member: int | None) -> list:
    return list(history) if member is None else [r for r in history if r.get("member") == member]


def others(history: list, member: int | None) -> list:
    return [] if member is None else [r for r in history if r.get("member") != member]


class ValuePhase:
    """The planner's terminal value: an actor-critic trained in the model's imagination (with
    ``value.per_member``, one per ensemble member, one after the other; each history record then names its
    ``member``), saved as ``value.pt``. Resumes at its last record (every 50 updates of each member).

    Reads ``parts.model`` and ``parts.train_data``; writes ``parts.actor_critic``; returns ``value_history``.
    """

    name, remedies = "value", {"value.actor_lr": "<lower>", "value.critic_lr": "<lower>"}

    def __init__(self, job: TrainJob, parts: Parts, model_file: Path | None = None, trained: bool = False):
        self.job, self.parts = job, parts
        #: The checkpoint of the model the value is learned on (recorded in ``value.pt``).
        self.model_file = job.run_dir / CHECKPOINT if model_file is None else model_file
        #: The actor-critic was trained already (``parts.actor_critic``, by the online loop): only save it.
        self.trained = trained

    def build(self):
        cfg, model = self.job.cfg.value, self.parts.model
        reward = float(model.reward_scale)
        scale = reward / (1.0 - cfg.gamma) if cfg.gamma < 1 else reward * cfg.horizon
        low, high = self.job.action_spec.space.low, self.job.action_spec.space.high
        if value_per_member(cfg, model):
            members = model.members()
            return MemberActorCritics(len(members), members[0].det_size, members[0].stoch_size, low, high,
                                      hidden_size=cfg.hidden_size, value_scale=scale).to(model.device)  # fmt: skip
        return LatentActorCritic(model.det_size, model.stoch_size, low, high, hidden_size=cfg.hidden_size,
                                 value_scale=scale).to(model.device)  # fmt: skip

    def run(self, step: PhaseStep | None = None) -> dict:
        cfg, model = self.job.cfg, self.parts.model
        if self.trained:
            self.save(self.parts.actor_critic, step)
            return {"value_history": self.parts.value_history}
        start_h, start_s = posterior_states(model, split_episodes(self.parts.train_data))
        actor_critic = self.build()
        saved = (step.partial if step is not None else None) or {}
        if saved:
            actor_critic.load_state_dict(saved["actor_critic"])
        v = cfg.value
        settings = dict(updates=v.updates, horizon=v.horizon, batch_size=v.batch_size, gamma=v.gamma, lam=v.lam,
                        actor_lr=v.actor_lr, critic_lr=v.critic_lr, entropy_weight=v.entropy_weight,
                        target_tau=v.target_tau, progress=cfg.progress)  # fmt: skip
        history = list(saved.get("history", []))
        for member, net, h, s, index in self.learners(actor_critic, start_h, start_s):
            if index is not None and index < saved.get("member", 0):
                continue  # learned before the run stopped
            done = saved.get("update", 0) if saved.get("member", 0) == (index or 0) else 0
            if done == v.updates:
                continue
            optimizers = saved.get("optimizers") if done else None
            if optimizers is not None:  # at the settings' rates: a resume after a divergence may lower them
                for name, lr in (("actor", v.actor_lr), ("critic", v.critic_lr)):
                    for group in optimizers[name]["param_groups"]:
                        group["lr"] = lr
            if step is not None:
                step.resume_random_streams()

            def on_record(update, records, optimizers, index=index):
                if step is None:
                    return
                step.save(update + (index or 0) * v.updates, member=index or 0, update=update,
                          actor_critic=actor_critic.state_dict(), optimizers=optimizers,
                          history=others(history, index) + tagged(records, index))  # fmt: skip

            prefix = "value" if index is None else f"value/member{index}"
            records = train_actor_critic(member, net, h, s, logger=self.job.logger, log_prefix=prefix, **settings,
                                         start_update=done, history=own(history, index) if done else [],
                                         optimizer_states=optimizers, on_record=on_record)  # fmt: skip
            history = others(history, index) + tagged(records, index)
        self.save(actor_critic, step)
        return {"value_history": history}

    def save(self, actor_critic, step: PhaseStep | None) -> None:
        """``value.pt``, recording the model checkpoint it belongs to; ``parts.actor_critic``."""
        actor_critic.eval()
        gamma = self.job.cfg.value.gamma
        save_checkpoint(self.job.run_dir / VALUE, actor_critic, metadata=value_metadata(gamma, self.model_file),
                        overwrite=step is not None and step.runner.resumed)  # fmt: skip
        self.parts.actor_critic = actor_critic

    def learners(self, actor_critic, start_h, start_s):
        """``(model, actor-critic, start h, start s, member index or None)`` for each actor-critic to train."""
        model = self.parts.model
        if not isinstance(actor_critic, MemberActorCritics):
            return [(model, actor_critic, start_h, start_s, None)]
        members = model.members()
        starts = zip(start_h.split(members[0].det_size, -1), start_s.split(members[0].stoch_size, -1))
        return [(m, net, h, s, e) for e, (m, net, (h, s)) in enumerate(zip(members, actor_critic.members_list, starts))]

    def restore(self, outputs: dict) -> None:
        self.parts.actor_critic = load_checkpoint(self.job.run_dir / VALUE, self.parts.model.device)[0]
