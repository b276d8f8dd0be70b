"""Planning on the real env: the evaluation every job shares, and ``scripts/evaluate.py``'s job."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf, open_dict
from tensordict import TensorDict

from rssm_mpc import keys
from rssm_mpc.agent import SafeMPCAgent
from rssm_mpc.data.envs import env_version
from rssm_mpc.evaluation import evaluate_policy, rollout_episodes
from rssm_mpc.jobs.build import (
    build_agent,
    env_kwargs,
    job_constraint,
    job_logger,
    planning_precision,
    seed_everything,
    set_threads,
)
from rssm_mpc.jobs.checks import check_evaluation_config
from rssm_mpc.jobs.lock import RunLock
from rssm_mpc.jobs.phases import save_or_match
from rssm_mpc.jobs.rundir import job_suffix, load_trained_run, refuse_existing, resolve_checkpoints, write_json
from rssm_mpc.jobs.runner import PhaseStep
from rssm_mpc.loggers import close_logger, log_figure, log_summary
from rssm_mpc.models import load_checkpoint
from rssm_mpc.plotting import plot_returns

EVAL_RESULTS = "eval_results.json"
#: The folder of the planner's evaluation episodes (``eval.save_episodes=true``).
EPISODES = "episodes"
NO_EPISODES_HINT = "choose another hydra.run.dir, or leave eval.save_episodes false"


@dataclass
class Planning:
    """What the evaluation plans with: the model, its env's action spec, the terminal value, the policy prior
    and the horizon (resolved)."""

    model: Any
    action_spec: Any
    value_module: Any = None
    policy_module: Any = None
    horizon: int | None = None


def episode_batches(episodes: int, batch: int | None) -> list[tuple[int, int]]:
    """``(first episode, count)`` of each batch of evaluation episodes (``batch``: ``None`` for one batch)."""
    size = episodes if not batch else min(batch, episodes)
    return [(first, min(size, episodes - first)) for first in range(0, episodes, size)]


def merged(results: list[dict]) -> dict:
    """The results of several batches of seeded episodes as one evaluation (in seed order)."""
    if len(results) == 1:
        return results[0]
    returns = [r for res in results for r in res["returns"]]
    steps = sum(res["steps"] for res in results)
    out = {
        "returns": returns,
        "mean": float(np.mean(returns)),
        "std": float(np.std(returns)),
        "seeds": [s for res in results for s in res["seeds"]],
        "steps": max(res["steps"] for res in results),
        "seconds_per_step": sum(res["seconds_per_step"] * res["steps"] for res in results) / max(1, steps),
    }
    if "violations" in results[0]:
        out["violations"] = [v for res in results for v in res["violations"]]
    return out


class EvaluatePhase:
    """The MPC agent and (optionally) a random policy on the same seeded episodes; a bar chart. Every planning
    job evaluates through it (``scripts/train.py``, ``scripts/evaluate.py``).

    Episodes run ``eval.batch_episodes`` at a time (``null``: all in one batch); a resumed run continues
    after its last finished batch.

    Returns:
        ``planned_returns``, ``random_returns`` (or ``None``), ``evaluation`` (means, stds, seeds, time per
        step of each), ``terminal_value``, ``planning_horizon``, ``imagined_steps_per_control_step``,
        ``planner_fallbacks`` (planning calls where the planner's numerical guard executed the previous
        plan; 0 for a healthy model), ``safe_interventions`` and ``violations``.
    """

    name, remedies = "evaluate", {}

    def __init__(self, cfg: DictConfig, planning: Callable[[], Planning], logger, run_dir: Path):
        self.cfg, self.planning, self.logger, self.run_dir = cfg, planning, logger, Path(run_dir)
        self.dtype: str | None = None  # the precision the planner's fast path ran in (where the model has one)

    def run(self, step: PhaseStep | None = None) -> dict:
        cfg, plan = self.cfg, self.planning()
        save_episodes = bool(cfg.eval.get("save_episodes", False))  # the jobs refuse an earlier episodes/
        saved = (step.partial if step is not None else None) or {"batches": [], "episodes": [], "counts": [0, 0]}
        batches, episodes, (fallbacks, interventions) = list(saved["batches"]), list(saved["episodes"]), saved["counts"]
        self.dtype = saved.get("dtype")
        agent = None
        for first, count in episode_batches(cfg.eval.episodes, cfg.eval.get("batch_episodes")):
            if first < sum(len(b["returns"]) for b in batches):
                continue  # evaluated before the run stopped
            if step is not None:
                step.resume_random_streams()
            agent = self.agent(plan, report=agent is None and not batches)
            result = self.episodes(agent, plan, first, count, save_episodes)
            if save_episodes:
                episodes.append(result.pop("rollout").to_dict())
            batches.append(result)
            fallbacks += agent.planner.fallbacks
            interventions += getattr(agent, "interventions", 0)
            if step is not None:
                step.save(len(batches), batches=batches, episodes=episodes, counts=[fallbacks, interventions],
                          dtype=self.dtype)  # fmt: skip
        agent = agent or self.agent(plan, report=False)
        planned = merged(batches)
        if save_episodes:
            self.save_episodes(episodes, planned, agent, plan)
        return self.report(planned, agent, plan, fallbacks, interventions if isinstance(agent, SafeMPCAgent) else None)

    def restore(self, outputs: dict) -> None:
        pass

    def agent(self, plan: Planning, report: bool):
        cfg = self.cfg
        agent = build_agent(cfg.planner, plan.model, plan.action_spec, plan.value_module, plan.horizon,
                            plan.policy_module, cfg.get("agent"), cfg.get("constraint"))  # fmt: skip
        if report:
            planner = agent.planner
            print(f"evaluating {cfg.planner.name} (H={planner.planning_horizon}, {planner.imagined_steps} imagined "
                  f"steps per control step, terminal value: {plan.value_module is not None}) on {cfg.eval.episodes} "
                  "episodes")  # fmt: skip
        return agent

    def episodes(self, agent, plan: Planning, first: int, count: int, keep: bool) -> dict:
        cfg = self.cfg
        limit = env_kwargs(cfg.env)
        max_steps = max(1000, limit.get("max_episode_steps", 0))
        with planning_precision(plan.model, cfg.planner.dtype, plan.action_spec, report=first == 0):
            fast_path = getattr(plan.model, "fast_path", None)
            self.dtype = None if fast_path is None else str(fast_path.matmul_dtype).removeprefix("torch.")
            result = evaluate_policy(
                cfg.env.id, agent, count, cfg.eval.first_seed + first, max_steps, str(plan.model.device),
                env_kwargs=limit, progress=bool(cfg.get("progress", True)),
                expected_steps=limit.get("max_episode_steps"), constraint=job_constraint(cfg), keep_rollout=keep,
            )  # fmt: skip
        if keep:
            flat = rollout_episodes(result["rollout"]).cpu()
            # The entries of every step (not a planner's warm start, which the first step lacks), as one tensordict.
            flat = flat.select(*flat.keys(True, True)).contiguous()
            flat.set(keys.TRAJ_ID, flat.get(keys.TRAJ_ID) + first)
            result["rollout"] = flat
        return result

    def save_episodes(self, episodes: list, planned: dict, agent, plan: Planning) -> None:
        cfg, planner = self.cfg, agent.planner
        data = torch.cat([TensorDict.from_dict(e, batch_size=[len(e[keys.ACTION])]) for e in episodes])
        folder = self.run_dir / EPISODES
        # A resumed run may have saved them just before it stopped: then they must be the same episodes.
        save_or_match(data, folder, {
            "env_id": cfg.env.id, "env_version": env_version(cfg.env.id), "split": "evaluation",
            "env_seeds": planned["seeds"], "torch_seed": cfg.get("seed"),
            "policy": f"MPC agent ({cfg.planner.name}, H={planner.planning_horizon}, {planner.imagined_steps} "
            f"imagined steps per control step, terminal value: {plan.value_module is not None})",
            "config": OmegaConf.to_container(cfg, resolve=True),
        })  # fmt: skip
        print(f"the planner's episodes: {folder} (a dataset folder: scripts/diagnose.py data=..., "
              "scripts/forecast.py data=...)")  # fmt: skip

    def random_baseline(self) -> dict:
        cfg = self.cfg
        limit = env_kwargs(cfg.env)
        # Seeded on its own, so the baseline is the same in every run, whatever ran before it.
        with torch.random.fork_rng():
            torch.manual_seed(cfg.eval.first_seed)
            return evaluate_policy(cfg.env.id, None, cfg.eval.episodes, cfg.eval.first_seed,
                                   max(1000, limit.get("max_episode_steps", 0)), env_kwargs=limit,
                                   constraint=job_constraint(cfg))  # fmt: skip

    def report(self, planned: dict, agent, plan: Planning, fallbacks: int, interventions: int | None) -> dict:
        cfg, planner, logger = self.cfg, agent.planner, self.logger
        constraint = job_constraint(cfg)
        if constraint is not None:
            v = planned["violations"]
            print(f"constraint {constraint.describe()}: {sum(v) / len(v):.1f} "
                  f"violating steps per episode (max {max(v)})")  # fmt: skip
        if fallbacks:
            print(f"WARNING: the planner fell back to its previous plan in {fallbacks} planning calls (no finite "
                  "imagined return, or a non-finite action): the model or the value may have diverged")  # fmt: skip
        if interventions is not None:
            print(f"safe agent: {interventions} planned actions replaced in {cfg.eval.episodes} episodes "
                  f"of up to {planned['steps']} steps")  # fmt: skip
        out = {"planned": planned}
        named = {f"{cfg.planner.name} H={planner.planning_horizon}": planned["returns"]}
        if cfg.eval.random_baseline:
            out["random"] = self.random_baseline()
            named = {"random": out["random"]["returns"], **named}
        for name, res in out.items():
            print(f"  {name:>8}: return {res['mean']:.1f} ± {res['std']:.1f} over {len(res['returns'])} episodes "
                  f"({res['seconds_per_step'] * 1e3:.0f} ms per batched step)")  # fmt: skip
            if logger is not None:
                logger.log_scalar(f"eval/{name}_return_mean", res["mean"], step=0)
                logger.log_scalar(f"eval/{name}_return_std", res["std"], step=0)
        title = f"{cfg.env.id}: {cfg.eval.episodes} seeded episodes"
        log_figure(logger, "returns", plot_returns(named, self.run_dir / "returns.png", title=title))
        summary = {"planned_return_mean": planned["mean"], "planning_horizon": planner.planning_horizon,
                   "imagined_steps_per_control_step": planner.imagined_steps}  # fmt: skip
        if "random" in out:
            summary["random_return_mean"] = out["random"]["mean"]
        log_summary(logger, summary)
        return {
            "planned_returns": planned["returns"], "random_returns": out.get("random", {}).get("returns"),
            "evaluation": out, "terminal_value": plan.value_module is not None,
            "planning_horizon": planner.planning_horizon, "imagined_steps_per_control_step": planner.imagined_steps,
            "planner_fallbacks": fallbacks, "safe_interventions": interventions,
            "violations": planned.get("violations"), "planner_dtype": self.dtype,
        }  # fmt: skip


def planner_choice(overrides: Sequence[str]) -> str | None:
    """The planner group chosen on the command line (``planner=<name>``), if one was."""
    for override in overrides:
        key, _, value = override.lstrip("+~").partition("=")
        if key == "planner":
            return value
    return None


def with_run_planner(
    cfg: DictConfig,
    metadata: dict,
    overrides: Sequence[str],
    on_top: tuple[str, Mapping[str, Any]] | None = None,
    origin: Callable[[str], str] | None = None,
    defaults: str = "the planner group's defaults",
) -> tuple[DictConfig, str]:
    """The settings to plan with: the training run's own planner settings (from its checkpoint), with the
    ``planner.<setting>=`` overrides of the command line on top; or, with ``planner=<name>`` on the command
    line, that planner group's. Returns the settings and a line saying which.

    Args:
        cfg: the job's composed config (its ``planner`` group holds the overrides' values).
        metadata: the checkpoint's metadata (the run's resolved config under ``config``).
        overrides: the job's overrides.
        on_top: ``(where they come from, {setting: value})``: planner settings applied over the base planner
            and under ``overrides`` (a lab grid's, on every cell); one that ``overrides`` also sets is theirs.
        origin: where each override comes from (by its text); by default the command line.
        defaults: how the line names the planner group's defaults (where the run recorded no planner).
    """
    origin = origin or (lambda override: "the command line")
    chosen, trained = planner_choice(overrides), (metadata.get("config") or {}).get("planner")
    given = [o for o in overrides if o.lstrip("+~").startswith("planner.")]
    keys = {o.lstrip("+~").partition("=")[0][len("planner."):] for o in given}
    where, fixed = on_top or ("", {})
    fixed = {k: v for k, v in fixed.items() if k not in keys}
    parts = {where: [f"planner.{k}={_setting_text(v)}" for k, v in fixed.items()]} if fixed else {}
    for override in given:
        parts.setdefault(origin(override), []).append(override.lstrip("+~"))
    extra = "".join(f"; from {source}: {' '.join(items)}" for source, items in parts.items())
    if chosen is not None or not trained:
        choice = next((o for o in overrides if o.lstrip("+~").partition("=")[0] == "planner"), "")
        source = f"planner={chosen} from {origin(choice)}" if chosen else defaults
        if trained and trained.get("name") != cfg.planner.name:
            source += f" (the run planned with {trained.get('name')})"
        if not fixed:
            return cfg, f"planning with {source}{extra}"
        planner = OmegaConf.create(OmegaConf.to_container(cfg.planner, resolve=True))
    else:
        planner, source = OmegaConf.create(trained), f"the run's planner settings ({trained.get('name')})"
    for name, value in fixed.items():
        OmegaConf.update(planner, name, value, merge=False, force_add=True)
    for override in given:
        key = override.lstrip("+~").partition("=")[0]
        name = key[len("planner."):]
        if override.startswith("~"):
            planner.pop(name, None)
        else:
            OmegaConf.update(planner, name, OmegaConf.select(cfg, key), merge=False, force_add=True)
    out = cfg.copy()
    with open_dict(out):
        out.planner = planner
    return out, f"planning with {source}{extra}"


def _setting_text(value: Any) -> str:
    """A setting's value as the command line writes it (``null``, ``true``)."""
    return "null" if value is None else str(value).lower() if isinstance(value, bool) else str(value)


def run_evaluation(
    cfg: DictConfig, run_dir: Path, job_number: int | None = None, record: Callable[[Path], None] | None = None,
    overrides: Sequence[str] = (),
) -> dict:
    """Load a trained model (and its terminal value), plan with the run's own planner settings (or those the
    command line gives, ``overrides``), evaluate; write ``eval_results.json``. ``record`` writes the job's
    record of its settings once the directory is known to be this job's."""
    ckpt_path, _ = resolve_checkpoints(cfg.checkpoint, None)
    cfg, source = with_run_planner(cfg, load_checkpoint(ckpt_path)[1], overrides)
    facts = check_evaluation_config(cfg)
    run_dir = Path(run_dir)
    lock = RunLock(run_dir, take_stale=True)  # a killed evaluation is started again from its beginning
    lock.check()
    if cfg.resume == "auto" and (run_dir / EVAL_RESULTS).is_file():
        print(f"resume=auto: {run_dir / EVAL_RESULTS} exists; nothing to do")
        return json.loads((run_dir / EVAL_RESULTS).read_text())
    refuse_existing(run_dir, (EVAL_RESULTS,), "choose another hydra.run.dir, or resume=auto to keep it")
    if cfg.eval.get("save_episodes", False):
        refuse_existing(run_dir, (EPISODES,), NO_EPISODES_HINT)
    with lock:
        if record is not None:
            record(run_dir)
        print(source)
        return evaluate_in(cfg, run_dir, facts, job_number)


def evaluate_in(cfg: DictConfig, run_dir: Path, facts: dict, job_number: int | None) -> dict:
    """The evaluation job in the directory it holds."""
    set_threads(cfg.threads)
    seed_everything(cfg.seed)
    run = load_trained_run(facts["checkpoint"], facts["value_checkpoint"], facts["device"])
    if cfg.planner.horizon == "auto":
        print(f"planner.horizon=auto: planning with the diagnostic's recommended horizon {facts['horizon']}")
    full = OmegaConf.merge(OmegaConf.to_container(cfg, resolve=True), {"env": run.env_cfg})
    resolved = OmegaConf.to_container(full, resolve=True)
    name = f"evaluate__{run.metadata.get('run_name', run.checkpoint.parent.name)}{job_suffix(job_number)}"
    logger = job_logger(cfg, name, run_dir, resolved)
    try:
        t0 = time.perf_counter()
        value = run.value_module() if facts["terminal_value"] else None
        plan = Planning(run.model, run.action_spec, value, run.policy_module(), facts["horizon"])
        evaluation = EvaluatePhase(full, lambda: plan, logger, run_dir).run()
        results = {
            "checkpoint": str(run.checkpoint),
            "value_checkpoint": None if run.value_checkpoint is None else str(run.value_checkpoint),
            **evaluation,
            "wall_times": {"eval_s": time.perf_counter() - t0},
            "config": resolved,
        }
        write_json(run_dir / EVAL_RESULTS, results)
        print(f"run directory: {run_dir}")
        return results
    finally:
        close_logger(logger)
