"""``scripts/train.py``'s job: collect, train, diagnose, learn the terminal value, plan and evaluate.

The job resolves its settings once (:class:`~rssm_mpc.jobs.phases.TrainJob`), takes its run directory
(:func:`prepare_run_dir`), and runs its phases on one :class:`~rssm_mpc.jobs.runner.Runner`
(:func:`train_phases`); then it writes ``results.json``.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import time
from pathlib import Path
from typing import Any, Callable

import torch
from omegaconf import DictConfig, OmegaConf

from rssm_mpc.jobs.build import (
    build_model,
    job_logger,
    seed_everything,
    set_threads,
    uses_policy_prior,
    uses_terminal_value,
)
from rssm_mpc.jobs.checks import check_train_config, planning_horizon
from rssm_mpc.jobs.evaluate import EvaluatePhase, Planning
from rssm_mpc.jobs.lock import LOCK_FILE as LOCK
from rssm_mpc.jobs.lock import RunLock
from rssm_mpc.jobs.online import CurvePhase, OnlinePhase
from rssm_mpc.jobs.phases import (
    CheckpointPhase,
    CollectPhase,
    DiagnosePhase,
    FitPhase,
    Parts,
    PlannerRoundsPhase,
    TrainJob,
    ValuePhase,
)
from rssm_mpc.jobs.resume import STATE, ResumeError, changed_settings, config_differences, load_state
from rssm_mpc.jobs.rundir import RESULTS, RUN_FILES, reproducibility, run_name, write_json
from rssm_mpc.jobs.runner import Runner, describe_point
from rssm_mpc.loggers import close_logger


def train_phases(job: TrainJob, parts: Parts) -> list:
    """The phases of a training run, in order."""
    cfg = job.cfg
    if job.online:
        return online_phases(job, parts)
    phases: list = []
    if job.learned:
        phases += [CollectPhase(job, parts), FitPhase(job, parts)]
        if cfg.collect.planner_rounds > 0:
            phases.append(PlannerRoundsPhase(job, parts))
        phases += [CheckpointPhase(job, parts), DiagnosePhase(job, parts)]
    if not cfg.eval.enabled:
        return phases
    if job.value_needed:
        phases.append(ValuePhase(job, parts))
    return [*phases, EvaluatePhase(cfg, lambda: planning(job, parts), job.logger, job.run_dir)]


def online_phases(job: TrainJob, parts: Parts) -> list:
    """``schedule=online``: the seed episodes, the online loop, then the one-pass run's last phases and the
    learning curve."""
    phases: list = [CollectPhase(job, parts), OnlinePhase(job, parts), CheckpointPhase(job, parts),
                    DiagnosePhase(job, parts)]  # fmt: skip
    if job.value_needed:
        phases.append(ValuePhase(job, parts, trained=True))
    if not job.cfg.eval.enabled:
        return phases
    return [*phases, EvaluatePhase(job.cfg, lambda: planning(job, parts), job.logger, job.run_dir),
            CurvePhase(job, parts)]


def planning(job: TrainJob, parts: Parts) -> Planning:
    """What the evaluation plans with, once the phases before it have run: the horizon resolved (``auto``: the
    diagnostic's), the terminal value and the policy prior where the run learned them."""
    cfg = job.cfg
    horizon = planning_horizon(cfg.planner, parts.profile["recommended_max_horizon"] if parts.profile else None)
    if cfg.planner.horizon == "auto":
        print(f"planner.horizon=auto: planning with the diagnostic's recommended horizon {horizon}")
    if job.terminal_value and not job.learned:
        print("planner.terminal_value: the known-dynamics model has no learned latent value; planning without one")
    ac = parts.actor_critic
    value = ac.value_module() if ac is not None and job.terminal_value else None
    prior = ac.policy_module(deterministic=False) if ac is not None and job.policy_prior else None
    return Planning(parts.model, job.action_spec, value, prior, horizon)


def resolve_job(cfg: DictConfig, run_dir: Path, name: str, config: dict, facts: dict[str, Any]) -> TrainJob:
    """The run's settings with every ``auto`` that does not depend on training resolved."""
    terminal_value = uses_terminal_value(cfg.planner, facts["action_spec"])
    policy_prior = uses_policy_prior(cfg.planner, available=terminal_value and facts["learned"])
    return TrainJob(cfg=cfg, config=config, run_dir=run_dir, name=name, device=facts["device"],
                    obs_dim=facts["obs_dim"], action_dim=facts["action_dim"], action_spec=facts["action_spec"],
                    learned=facts["learned"], terminal_value=terminal_value, policy_prior=policy_prior)  # fmt: skip


def results_of(job: TrainJob, runner: Runner, parts: Parts) -> dict:
    """``results.json``: every phase's outputs, the wall times, the settings and what reproducing it takes."""
    done = runner.state["outputs"]
    results: dict[str, Any] = {"run_name": job.name, "torch_threads": torch.get_num_threads()}
    if job.learned:
        results.update(done["diagnose"])
        results.update({"training_history": parts.history, "confidence_calibration": parts.calibration,
                        "updates_per_epoch": parts.updates, "data": done["collect"]["data_info"]})  # fmt: skip
    else:
        results.update({"training_history": [], "error_profile": None})
    if "value" in done:
        results["value_history"] = done["value"]["value_history"]
    results.update(done.get("evaluate", {}))
    if "online" in done:
        results.update({"env_steps": done["online"]["env_steps"], "online_iterations": done["online"]["iterations"]})
        cost = done["online"].get("cost")
        if cost is not None:  # violating real steps over all training (the field's cost rate)
            results.update({"cost_rate": cost["cost_rate"], "training_cost": cost})
    results.update(done.get("curve", {}))
    resolved = {"device": str(job.device), "obs_dim": job.obs_dim, "action_dim": job.action_dim,
                "action_space": job.action_spec.domain, "max_episode_steps": job.cfg.env.max_episode_steps,
                "terminal_value": job.terminal_value, "policy_prior": job.policy_prior,
                "planning_horizon": results.get("planning_horizon"), "planner_dtype": results.get("planner_dtype")}
    results.update({"wall_times": dict(runner.walls), "resumed": runner.resumed, "config": job.config,
                    "resolved": resolved, "reproduce": reproducibility(job.cfg)})  # fmt: skip
    if runner.state.get("changed"):
        results["changed_on_resume"] = runner.state["changed"]
    return results


def run_training(
    cfg: DictConfig, run_dir: Path, job_number: int | None = None, record: Callable[[Path], None] | None = None
) -> dict:
    """The main job: (collect, train, diagnose,) learn the terminal value, plan and evaluate; all into ``run_dir``.

    Resumable: with ``resume=<run dir>`` (or ``resume=auto``) a stopped run continues from its last
    saved state and reaches what the uninterrupted run would have (:mod:`rssm_mpc.jobs.resume`).
    ``record`` writes the job's record of its settings (Hydra's ``.hydra`` folder) once the directory is
    known to be this run's: a refused command writes nothing into it.
    """
    t_start = time.perf_counter()
    facts = check_train_config(cfg)
    config = OmegaConf.to_container(cfg, resolve=True)
    lock = run_lock(cfg, Path(run_dir))
    lock.check(take_stale=True)  # a live run in the directory is named before anything else is said of it
    run_dir, state, complete = prepare_run_dir(cfg, Path(run_dir), config)
    if complete:
        print(f"{run_dir} holds a finished run ({RESULTS}); nothing to do")
        return json.loads((run_dir / RESULTS).read_text())
    with lock:
        if cfg.overwrite and any((run_dir / name).exists() for name in RUN_FILES):
            move_aside(run_dir)
        if record is not None and state is None:  # a resumed run keeps the record of the command that started it
            record(run_dir)
        return train_in(cfg, run_dir, state, facts, config, job_number, t_start)


def run_lock(cfg: DictConfig, run_dir: Path) -> RunLock:
    """The lock of the directory the run writes into (``resume=<dir>``: that one). ``resume=`` and
    ``overwrite=true`` take over the lock of a run that was killed."""
    target = Path(cfg.resume).expanduser() if cfg.resume not in (None, "auto") else run_dir
    if not target.is_dir() and cfg.resume not in (None, "auto"):
        raise FileNotFoundError(f"resume={cfg.resume!r}: no such run directory")
    hint = f"resume={target} continues the stopped run and takes its lock over; overwrite=true starts afresh"
    return RunLock(target, take_stale=cfg.resume is not None or cfg.overwrite, take_over_hint=hint)


def train_in(cfg: DictConfig, run_dir: Path, state: dict | None, facts: dict, config: dict,
             job_number: int | None, t_start: float) -> dict:  # fmt: skip
    """The run itself, in the directory it holds: its phases on one runner, then ``results.json``."""
    set_threads(cfg.threads)
    seed_everything(cfg.seed)
    # A model that reads frames is named apart from the same model on the state (runs, logger groups).
    model_name = cfg.model._target_.rsplit(".", 1)[-1].lower() + ("_pixels" if cfg.env.get("from_pixels") else "")
    name = state["run_name"] if state else run_name(cfg, model_name, job_number)
    job = resolve_job(cfg, run_dir, name, config, facts)
    runner = Runner(run_dir, config, name, state)
    try:
        runner.start()
        job.logger = job_logger(cfg, name, run_dir, config, group=f"{cfg.env.name}__{model_name}", run_id=name)
        parts = Parts()
        if not job.learned:
            parts.model = build_model(cfg.model, job.obs_dim, job.action_dim).to(job.device)
            print(f"model {model_name}: known dynamics, nothing to collect or train")
        runner.run(train_phases(job, parts))
        runner.walls["total_s"] = runner.walls.get("total_s", 0.0) + time.perf_counter() - t_start
        results = results_of(job, runner, parts)
        write_json(run_dir / RESULTS, results)
        runner.finish()
        done = "eval.enabled=false: no value, no planning. Run directory" if not cfg.eval.enabled else "run directory"
        print(f"{done}: {run_dir} (total {runner.walls['total_s']:.0f} s)")
        return results
    except BaseException as err:
        advised = runner.failed(err)
        if advised is err:
            raise
        raise advised from None
    finally:
        close_logger(job.logger)


def prepare_run_dir(cfg: DictConfig, run_dir: Path, config: dict) -> tuple[Path, dict | None, bool]:
    """Where the run writes, and the state it continues from: ``(run_dir, state or None, complete)``.

    A new run refuses a directory that holds a run (partial or complete) unless ``overwrite=true``
    (the job then moves every file of the earlier run aside: :func:`move_aside`). ``resume=<dir>`` continues
    the run in ``dir``; ``resume=auto`` continues the run in ``run_dir`` if there is one and starts one
    otherwise. ``complete`` is true when the directory already holds a finished run. It writes nothing.
    """
    resume = cfg.resume
    if resume not in (None, "auto"):
        if cfg.overwrite:
            raise ValueError("resume=<run dir> continues a run and overwrite=true starts one afresh: set one of them")
        run_dir = Path(resume).expanduser()
        if (run_dir / RESULTS).is_file():
            return run_dir, None, True
        state = load_state(run_dir)
        if state is None:
            raise ResumeError(
                f"resume={resume!r}: {run_dir} holds no {STATE}, so there is nothing to continue (a run stopped "
                "before it started, or one written by an older version); start a new run"
            )
        return run_dir, checked_state(state, config, run_dir), False
    if resume == "auto" and not cfg.overwrite:
        if (run_dir / RESULTS).is_file():
            return run_dir, None, True
        state = load_state(run_dir)
        if state is not None:
            return run_dir, checked_state(state, config, run_dir), False
    present = [name for name in RUN_FILES if (run_dir / name).exists()]
    if present and not cfg.overwrite:
        state = load_state(run_dir)
        if state is not None:
            raise FileExistsError(
                f"{run_dir} already holds a partial run (stopped {describe_point(state)}); "
                f"continue it with resume={run_dir}, or start over with overwrite=true"
            )
        raise FileExistsError(
            f"{run_dir} already holds {present[0]}; choose another hydra.run.dir, continue a stopped run with "
            "resume=<dir>, or set overwrite=true (the earlier files are moved aside)"
        )
    return run_dir, None, False


def move_aside(run_dir: Path) -> Path:
    """``overwrite=true``: every file of the earlier run (its logs included) into ``replaced_<time>/``; earlier
    ``replaced_*`` folders and this run's lock stay. A log file this process writes into (Hydra's job log) is
    reopened at its place, so the new run's log starts empty and the earlier one is kept whole."""
    aside = run_dir / f"replaced_{_dt.datetime.now():%Y%m%d-%H%M%S-%f}"
    names = sorted(p.name for p in run_dir.iterdir() if not p.name.startswith("replaced_") and p.name != LOCK)
    aside.mkdir()
    for name in names:
        (run_dir / name).rename(aside / name)
    for handler in logging.getLogger().handlers:
        if isinstance(handler, logging.FileHandler) and Path(handler.baseFilename).parent == run_dir.resolve():
            handler.close()  # the next record opens a new file at the same path
    print(f"overwrite=true: the earlier run's files ({', '.join(names)}) moved to {aside}")
    return aside


def checked_state(state: dict, config: dict, run_dir: Path) -> dict:
    """The stopped run's state, if the settings are its own (after a divergence, the diverged phase's
    remedies may differ: they are recorded in the state as ``changed``)."""
    remedies = (state.get("diverged") or {}).get("remedies", [])
    differences = config_differences(state.get("config", {}), config, allowed=remedies)
    if differences:
        allowed = f" (after its divergence a resume may change {', '.join(remedies)})" if remedies else ""
        raise ResumeError(
            f"cannot resume {run_dir}: these settings differ from the stopped run's: {'; '.join(differences[:6])}"
            f"{' ...' if len(differences) > 6 else ''}{allowed}. Resume with the same settings, or start a new run"
        )
    changed = changed_settings(state.get("config", {}), config, remedies)
    state = {**state, "diverged": None if changed else state.get("diverged")}
    if changed:
        state["changed"] = [*state.get("changed", []), changed]
        print(f"resuming {run_dir} with " + ", ".join(f"{k}={v[1]!r} (was {v[0]!r})" for k, v in changed.items()))
    print(f"resuming {run_dir}: stopped {describe_point(state)}")
    return state
