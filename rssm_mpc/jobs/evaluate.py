"""Planning on the real env: the evaluation every job shares, and ``scripts/evaluate.py``'s job."""

from __future__ import annotations

import json
import time
from pathlib import Path

import gymnasium as gym
import torch
from omegaconf import DictConfig, OmegaConf

from rssm_mpc.agent import SafeMPCAgent
from rssm_mpc.data import save_dataset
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
from rssm_mpc.jobs.rundir import job_suffix, load_trained_run, planner_of_run, refuse_existing, write_json
from rssm_mpc.loggers import close_logger, log_figure, log_summary
from rssm_mpc.plotting import plot_returns

EVAL_RESULTS = "eval_results.json"
#: The folder of the planner's evaluation episodes (``eval.save_episodes=true``).
EPISODES = "episodes"


def evaluate_planner(
    cfg: DictConfig, model, action_spec, value_module, logger, run_dir: Path, horizon: int, policy_module=None
) -> dict:
    """MPC agent and (optionally) random policy on the same seeded episodes; bar chart.

    Returns:
        ``planned_returns``, ``random_returns`` (or ``None``), ``evaluation`` (means, stds,
        seeds, time per step of each), ``terminal_value`` and ``planner_fallbacks`` (planning calls
        where the planner's numerical guard executed the previous plan; 0 for a healthy model).
    """
    save_episodes = bool(cfg.eval.get("save_episodes", False))
    if save_episodes:
        refuse_existing(run_dir, (EPISODES,), "choose another hydra.run.dir, or leave eval.save_episodes false")
    constraint = job_constraint(cfg)
    agent = build_agent(cfg.planner, model, action_spec, value_module, horizon, policy_module, cfg.get("agent"),
                        cfg.get("constraint"))  # fmt: skip
    planner = agent.planner
    print(
        f"evaluating {cfg.planner.name} (H={planner.planning_horizon}, {planner.imagined_steps} imagined steps per "
        f"control step, terminal value: {value_module is not None}) on {cfg.eval.episodes} episodes"
    )
    limit = env_kwargs(cfg.env)
    max_steps = max(1000, limit.get("max_episode_steps", 0))
    progress = bool(cfg.get("progress", True))
    with planning_precision(model, cfg.planner.dtype, action_spec):
        planned = evaluate_policy(
            cfg.env.id, agent, cfg.eval.episodes, cfg.eval.first_seed, max_steps, str(model.device), env_kwargs=limit,
            progress=progress, expected_steps=limit.get("max_episode_steps"), constraint=constraint,
            keep_rollout=save_episodes,
        )  # fmt: skip
    if save_episodes:
        folder = save_dataset(rollout_episodes(planned.pop("rollout")).cpu(), run_dir / EPISODES, {
            "env_id": cfg.env.id, "env_version": gym.spec(cfg.env.id).version, "split": "evaluation",
            "env_seeds": planned["seeds"], "torch_seed": cfg.get("seed"),
            "policy": f"MPC agent ({cfg.planner.name}, H={planner.planning_horizon}, {planner.imagined_steps} "
            f"imagined steps per control step, terminal value: {value_module is not None})",
            "config": OmegaConf.to_container(cfg, resolve=True),
        })  # fmt: skip
        print(f"the planner's episodes: {folder} (a dataset folder: scripts/diagnose.py data=..., "
              "scripts/forecast.py data=...)")  # fmt: skip
    if constraint is not None:
        v = planned["violations"]
        print(f"constraint {constraint.describe()}: {sum(v) / len(v):.1f} "
              f"violating steps per episode (max {max(v)})")  # fmt: skip
    if planner.fallbacks:
        print(
            f"WARNING: the planner fell back to its previous plan in {planner.fallbacks} planning calls (no finite "
            "imagined return, or a non-finite action): the model or the value may have diverged"
        )
    out = {"planned": planned}
    interventions = None
    if isinstance(agent, SafeMPCAgent):
        interventions = agent.interventions
        print(f"safe agent: {interventions} planned actions replaced in {cfg.eval.episodes} episodes "
              f"of up to {planned['steps']} steps")  # fmt: skip
    label = f"{cfg.planner.name} H={planner.planning_horizon}"
    named = {label: planned["returns"]}
    if cfg.eval.random_baseline:
        # Seeded on its own, so the baseline is the same in every run, whatever ran before it.
        with torch.random.fork_rng():
            torch.manual_seed(cfg.eval.first_seed)
            out["random"] = evaluate_policy(
                cfg.env.id, None, cfg.eval.episodes, cfg.eval.first_seed, max_steps, env_kwargs=limit,
                constraint=constraint,
            )
        named = {"random": out["random"]["returns"], **named}
    for name, res in out.items():
        print(f"  {name:>8}: return {res['mean']:.1f} ± {res['std']:.1f} over {len(res['returns'])} episodes "
              f"({res['seconds_per_step'] * 1e3:.0f} ms per batched step)")  # fmt: skip
        if logger is not None:
            logger.log_scalar(f"eval/{name}_return_mean", res["mean"], step=0)
            logger.log_scalar(f"eval/{name}_return_std", res["std"], step=0)
    figure = plot_returns(named, run_dir / "returns.png", title=f"{cfg.env.id}: {cfg.eval.episodes} seeded episodes")
    log_figure(logger, "returns", figure)
    summary = {"planned_return_mean": planned["mean"], "planning_horizon": planner.planning_horizon,
               "imagined_steps_per_control_step": planner.imagined_steps}  # fmt: skip
    if "random" in out:
        summary["random_return_mean"] = out["random"]["mean"]
    log_summary(logger, summary)
    return {
        "planned_returns": out["planned"]["returns"],
        "random_returns": out.get("random", {}).get("returns"),
        "evaluation": out,
        "terminal_value": value_module is not None,
        "planning_horizon": planner.planning_horizon,
        "imagined_steps_per_control_step": planner.imagined_steps,
        "planner_fallbacks": planner.fallbacks,
        "safe_interventions": interventions,
        "violations": planned.get("violations"),
    }


def run_evaluation(cfg: DictConfig, run_dir: Path, job_number: int | None = None) -> dict:
    """Load a trained model (and its terminal value), plan with ``cfg.planner``, evaluate;
    write ``eval_results.json``."""
    facts = check_evaluation_config(cfg)
    run_dir = Path(run_dir)
    if cfg.resume == "auto" and (run_dir / EVAL_RESULTS).is_file():
        print(f"resume=auto: {run_dir / EVAL_RESULTS} exists; nothing to do")
        return json.loads((run_dir / EVAL_RESULTS).read_text())
    refuse_existing(run_dir, (EVAL_RESULTS,), "choose another hydra.run.dir, or resume=auto to keep it")
    if cfg.eval.get("save_episodes", False):
        refuse_existing(run_dir, (EPISODES,), "choose another hydra.run.dir, or leave eval.save_episodes false")
    set_threads(cfg.threads)
    seed_everything(cfg.seed)
    run = load_trained_run(facts["checkpoint"], facts["value_checkpoint"], facts["device"])
    trained_with = planner_of_run(run.metadata)
    if trained_with is not None and trained_with != cfg.planner.name:
        print(f"note: the training run planned with {trained_with}; this evaluation plans with {cfg.planner.name} "
              f"(planner={trained_with} for that planner config)")
    if cfg.planner.horizon == "auto":
        print(f"planner.horizon=auto: planning with the diagnostic's recommended horizon {facts['horizon']}")
    run_dir.mkdir(parents=True, exist_ok=True)
    full = OmegaConf.merge(OmegaConf.to_container(cfg, resolve=True), {"env": run.env_cfg})
    resolved = OmegaConf.to_container(full, resolve=True)
    name = f"evaluate__{run.metadata.get('run_name', run.checkpoint.parent.name)}{job_suffix(job_number)}"
    logger = job_logger(cfg, name, run_dir, resolved)
    try:
        t0 = time.perf_counter()
        evaluation = evaluate_planner(
            full,
            run.model,
            run.action_spec,
            run.value_module() if facts["terminal_value"] else None,
            logger,
            run_dir,
            facts["horizon"],
            run.policy_module(),
        )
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
