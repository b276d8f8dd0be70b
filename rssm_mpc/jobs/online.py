"""``schedule=online``: an agent that learns as it collects (the loop of PlaNet, Dreamer and TD-MPC2).

After the seed episodes of a random policy (:class:`~rssm_mpc.jobs.phases.CollectPhase`), each iteration of
:class:`OnlinePhase`

1. collects ``schedule.episodes_per_iteration`` episodes with the MPC agent (from the first iteration on with
   the terminal value and the policy prior learned so far, and Gaussian exploration noise on continuous
   actions), saved under ``data/online/iteration_<i>``;
2. trains the world model ``schedule.train_ratio`` updates per collected agent step on all the data so far;
3. trains the actor-critic (the terminal value and the policy prior) ``schedule.value_ratio`` updates per
   collected agent step, in the updated model's imagination;
4. evaluates the agent (and its actor alone) on the fixed seeded evaluation episodes every ``eval.every`` env
   steps, with the compound-error profile of the model at that point: the learning curve.

It stops once ``schedule.env_steps`` env steps (agent steps x ``env.action_repeat``, the seed episodes
included; the held-out episodes of the diagnostic are not) have been collected. Iteration 0 trains on the seed
episodes alone. The state is saved after every iteration: a resumed run reloads the saved episodes, the weights,
the optimisers, the counters and the random streams, and ends where the uninterrupted run ends.
"""

from __future__ import annotations

import csv
import math
import time
from pathlib import Path

from omegaconf import DictConfig

from rssm_mpc import keys
from rssm_mpc.agent import MPCAgent
from rssm_mpc.data import collect_episodes, extend_buffer, load_dataset, split_episodes
from rssm_mpc.diagnostics import diagnose_compound_error
from rssm_mpc.envs import ImaginationEnv
from rssm_mpc.evaluation import evaluate_policy, step_violations
from rssm_mpc.jobs.build import build_agent, build_env, env_kwargs, job_constraint, planning_precision
from rssm_mpc.jobs.checks import planning_horizon
from rssm_mpc.jobs.phases import (
    FIT_REMEDIES,
    FitPhase,
    ValuePhase,
    calibrate,
    diagnose_settings,
    fit_optimizer,
    others,
    own,
    own_stream,
    plain,
    provenance,
    save_or_match,
    tagged,
)
from rssm_mpc.jobs.runner import PhaseStep
from rssm_mpc.planners import PolicyPlanner
from rssm_mpc.training import posterior_states, train_actor_critic, train_world_model

#: Online episodes use seeds this far from the training seed.
ONLINE_SEED_OFFSET = 30_000
CURVE_CSV, CURVE_PNG = "learning_curve.csv", "learning_curve.png"
#: Published returns at 100k env steps on DeepMind Control from state (mean over seeds): DreamerV3 (Hafner et al.,
#: 2023, proprioceptive) and TD-MPC2 (Hansen et al., 2024). PlaNet's are from pixels after 1M steps.
DMC_ANCHORS_100K = {
    "dmc/cartpole-swingup": {"DreamerV3": 528, "TD-MPC2": 839},
    "dmc/reacher-easy": {"DreamerV3": 693, "TD-MPC2": 937},
    "dmc/ball_in_cup-catch": {"DreamerV3": 730, "TD-MPC2": 981},
}
#: The same from 64 x 64 pixels: DreamerV3's vision figure at 100k env steps.
DMC_PIXEL_ANCHORS_100K = {"dmc/cartpole-swingup": {"DreamerV3": 597}}


def dmc_anchors(env_id: str, from_pixels: bool = False) -> dict:
    """The published returns at 100k env steps of a suite task, from state or from pixels (``{}``: none)."""
    return dict((DMC_PIXEL_ANCHORS_100K if from_pixels else DMC_ANCHORS_100K).get(env_id, {}))


def online_capacity(cfg: DictConfig) -> int:
    """Frames the replay buffer keeps room for: every agent step of the budget (the seed episodes' included)."""
    return math.ceil(int(cfg.schedule.env_steps) / int(cfg.env.get("action_repeat") or 1)) + cfg.env.max_episode_steps


class OnlinePhase(FitPhase):
    """The online loop (module docstring). Reads what :class:`~rssm_mpc.jobs.phases.CollectPhase` collected (the
    seed episodes); writes ``parts.model``, ``parts.history``, ``parts.actor_critic`` and ``parts.curve``; returns
    ``model``, ``history``, ``actor_critic``, ``value_history``, ``curve`` and ``env_steps``."""

    name, remedies = "online", {**FIT_REMEDIES, **ValuePhase.remedies}

    def __init__(self, job, parts):
        super().__init__(job, parts)
        self.value = ValuePhase(job, parts)
        self.repeat = int(job.cfg.env.get("action_repeat") or 1)

    def run(self, step: PhaseStep) -> dict:
        cfg, parts = self.job.cfg, self.parts
        self.set_up(capacity=online_capacity(cfg))
        actor_critic = self.value.build() if self.job.value_needed else None
        saved = step.partial or {}
        progress = {"iteration": -1, "agent_steps": 0, "history": [], "value_history": [], "curve": [],
                    "carry": [0.0, 0.0], "optimizer": None, "value_optimizers": {}, "wall_s": 0.0}  # fmt: skip
        progress.update({k: v for k, v in saved.items() if k not in ("model", "actor_critic")})
        if saved:
            parts.model.load_state_dict(saved["model"])
            if actor_critic is not None:
                actor_critic.load_state_dict(saved["actor_critic"])
            for i in range(1, progress["iteration"] + 1):
                extend_buffer(parts.buffer, load_dataset(self.folder(i))[0].select(*self.kept()))
        parts.actor_critic = actor_critic
        optimizer = fit_optimizer(self.job, parts, {"optimizer": progress["optimizer"]})
        step.resume_random_streams()
        start = time.perf_counter() - progress["wall_s"]
        while progress["iteration"] < 0 or progress["agent_steps"] * self.repeat < cfg.schedule.env_steps:
            i = progress["iteration"] + 1
            new = parts.train_data.shape[0] if i == 0 else self.collect(i)
            progress["agent_steps"] += new
            progress["collected"] = progress.get("collected", []) + ([self.collected] if i else [])
            self.fit(optimizer, progress, i, new)
            if actor_critic is not None:
                self.learn_value(actor_critic, progress, new)
            env_steps = progress["agent_steps"] * self.repeat
            every = cfg.eval.get("every")
            previous = (progress["agent_steps"] - new) * self.repeat
            if every and env_steps < cfg.schedule.env_steps and env_steps // every > previous // every:
                progress["curve"].append(self.evaluate(i, env_steps, time.perf_counter() - start))
            progress.update(iteration=i, optimizer=optimizer.state_dict(), wall_s=time.perf_counter() - start)
            if i:
                loss = f"model loss {progress['history'][-1]['total_loss']:.3f}, " if progress["history"] else ""
                print(f"online iteration {i}: {env_steps} env steps, collected return {self.collected['return']:.1f}, "
                      f"{loss}{progress['wall_s']:.0f} s")
            step.save(i, model=parts.model.state_dict(),
                      actor_critic=None if actor_critic is None else actor_critic.state_dict(), **progress)  # fmt: skip
        parts.model.eval()
        parts.history, parts.curve = progress["history"], progress["curve"]
        parts.value_history = progress["value_history"]
        cost = training_cost(job_constraint(cfg), parts.train_data, progress.get("collected", []))
        return {"cost": cost, "model": parts.model.state_dict(), "history": parts.history,
                "value_history": parts.value_history,
                "actor_critic": None if actor_critic is None else actor_critic.state_dict(), "curve": parts.curve,
                "env_steps": progress["agent_steps"] * self.repeat, "iterations": progress["iteration"],
                "wall_s": progress["wall_s"], "collected": progress.get("collected", [])}  # fmt: skip

    def folder(self, iteration: int) -> Path:
        return self.job.run_dir / "data" / "online" / f"iteration_{iteration:04d}"

    def kept(self) -> list:
        return list(self.parts.train_data.keys(True, True))

    def collect(self, iteration: int) -> int:
        """One iteration's episodes with the exploring MPC agent, saved and added to the buffer; their frames."""
        cfg, job, parts = self.job.cfg, self.job, self.parts
        episodes = int(cfg.schedule.episodes_per_iteration)
        seed = cfg.seed + ONLINE_SEED_OFFSET + iteration
        env = build_env(cfg.env, seed=seed)
        constraint = job_constraint(cfg)
        agent = self.agent(cfg.schedule.exploration_noise)
        with planning_precision(parts.model, cfg.planner.dtype, job.action_spec, report=False):
            data = collect_episodes(env, episodes, policy=agent, progress=False,
                                    frames_per_batch=episodes * int(cfg.env.max_episode_steps))  # fmt: skip
        env.close()
        data = data.select(*self.kept())
        policy = (f"MPC agent ({cfg.planner.name}, H={agent.planner.planning_horizon}, exploration noise "
                  f"{cfg.schedule.exploration_noise:g}) after {iteration} iterations")  # fmt: skip
        save_or_match(data, self.folder(iteration), provenance(job, f"online_{iteration}", seed, policy))
        extend_buffer(parts.buffer, data)
        #: The collected episodes' mean return (with the exploration noise), for the record.
        self.collected = {"iteration": iteration, "return": float(data["next", "reward"].sum()) / episodes,
                          "steps": int(data.shape[0])}  # fmt: skip
        if constraint is not None:
            self.collected["violations"] = violating_steps(data, constraint)
        return int(data.shape[0])

    def agent(self, exploration_noise: float = 0.0) -> MPCAgent:
        cfg, job, parts = self.job.cfg, self.job, self.parts
        constraint = job_constraint(cfg)
        if cfg.agent.safe or (constraint is not None and constraint.tighten is not None):
            # The safe agent's thresholds and a tightened constraint's margins, fitted to the model as it is now.
            calibrate(cfg, parts.model, parts.heldout_episodes, report=False)
        recommended = None
        if cfg.planner.horizon == "auto":
            profile = diagnose_compound_error(parts.model, parts.heldout_episodes, **diagnose_settings(cfg, parts))
            recommended = profile["recommended_max_horizon"]
        ac = parts.actor_critic
        value = ac.value_module() if ac is not None and job.terminal_value else None
        prior = ac.policy_module(deterministic=False) if ac is not None and job.policy_prior else None
        horizon = planning_horizon(cfg.planner, recommended)
        return build_agent(cfg.planner, parts.model, job.action_spec, value, horizon, prior, agent_cfg=cfg.agent,
                           constraint=cfg.constraint, exploration_noise=exploration_noise)  # fmt: skip

    def updates(self, progress: dict, which: int, ratio: float, new: int) -> int:
        """Updates due for ``new`` collected steps at ``ratio`` per step (the fraction carried to the next time)."""
        due = progress["carry"][which] + float(ratio) * new
        progress["carry"][which] = due - math.floor(due)
        return int(math.floor(due))

    def fit(self, optimizer, progress: dict, iteration: int, new: int) -> None:
        cfg, parts = self.job.cfg, self.parts
        updates = self.updates(progress, 0, cfg.schedule.train_ratio, new)
        if updates == 0:
            return
        records = train_world_model(
            parts.loss, parts.buffer, epochs=1, updates=updates, lr=cfg.train.lr, grad_clip=cfg.train.grad_clip,
            logger=self.job.logger, progress=False, optimizer=optimizer, epoch_offset=iteration - 1,
            skip_nonfinite=cfg.train.nonfinite == "skip",
        )  # fmt: skip
        parts.model.eval()
        for record in records:
            record.update(iteration=iteration, updates=updates, env_steps=progress["agent_steps"] * self.repeat)
        progress["history"] += records

    def learn_value(self, actor_critic, progress: dict, new: int) -> None:
        """The actor-critic's updates for ``new`` steps, from the posterior states of all the data so far (each
        ensemble member's in turn, as :class:`~rssm_mpc.jobs.phases.ValuePhase` trains them)."""
        cfg, parts = self.job.cfg, self.parts
        updates = self.updates(progress, 1, cfg.schedule.value_ratio, new)
        if updates == 0:
            return
        v = cfg.value
        start_h, start_s = posterior_states(parts.model, split_episodes(parts.buffer.storage[: len(parts.buffer)]))
        history = progress["value_history"]
        for member, net, h, s, index in self.value.learners(actor_critic, start_h, start_s):
            key, kept = str(index or 0), {}
            records = train_actor_critic(
                member, net, h, s, updates=updates, horizon=v.horizon, batch_size=v.batch_size, gamma=v.gamma,
                lam=v.lam, actor_lr=v.actor_lr, critic_lr=v.critic_lr, entropy_weight=v.entropy_weight,
                target_tau=v.target_tau, progress=False, log_every=updates,
                optimizer_states=progress["value_optimizers"].get(key),
                on_record=lambda update, records, optimizers: kept.update(optimizers),
            )  # fmt: skip
            progress["value_optimizers"][key] = kept
            steps = progress["agent_steps"] * self.repeat
            history = others(history, index) + own(history, index) + tagged(
                [dict(r, env_steps=steps) for r in records], index)  # fmt: skip
        progress["value_history"] = history

    def evaluate(self, iteration: int, env_steps: int, wall_s: float) -> dict:
        """A point of the learning curve: the agent and its actor alone on the evaluation episodes, and the
        model's compound-error profile on the held-out episodes."""
        cfg, parts = self.job.cfg, self.parts
        point = {"env_steps": env_steps, "iteration": iteration, "wall_s": wall_s}
        point.update(evaluate_agents(cfg, parts, self.agent(), self.job.action_spec))
        profile = diagnose_compound_error(parts.model, parts.heldout_episodes, **diagnose_settings(cfg, parts))
        point["error_profile"] = plain(profile["mean_errors"])
        point["recommended_horizon"] = profile["recommended_max_horizon"]
        print(f"online: {env_steps} env steps, iteration {iteration}: planner {point['return_mean']:.1f}"
              + (f", actor alone {point['policy_return_mean']:.1f}" if "policy_return_mean" in point else "")
              + f" ({wall_s:.0f} s)")  # fmt: skip
        log = self.job.logger
        if log is not None:
            for key in ("return_mean", "policy_return_mean"):
                if key in point:
                    log.log_scalar(f"curve/{key}", point[key], step=env_steps)
        return point

    def restore(self, outputs: dict) -> None:
        self.set_up(capacity=online_capacity(self.job.cfg))
        for i in range(1, outputs["iterations"] + 1):
            extend_buffer(self.parts.buffer, load_dataset(self.folder(i))[0].select(*self.kept()))
        self.parts.model.load_state_dict(outputs["model"])
        self.parts.model.eval()
        self.parts.history, self.parts.curve = list(outputs["history"]), list(outputs["curve"])
        self.parts.value_history = list(outputs["value_history"])
        if outputs["actor_critic"] is not None:
            self.parts.actor_critic = self.value.build()
            self.parts.actor_critic.load_state_dict(outputs["actor_critic"])
            self.parts.actor_critic.eval()


def violating_steps(data, constraint) -> int:
    """Steps of the collected episodes in ``data`` that break a limit of ``constraint`` (per episode, so that an
    action-change limit never compares one episode's last action with the next one's first)."""
    return int(sum(int(step_violations(e[keys.NEXT, keys.OBSERVATION], e[keys.ACTION], constraint).sum())
                   for e in split_episodes(data)))  # fmt: skip


def training_cost(constraint, seed_data, collected: list[dict]) -> dict | None:
    """The cost of training in the field's form (LAMBDA, SafeDreamer, OmniSafe): violating real steps over
    every real step collected, the seed episodes' included (``None`` without a constraint)."""
    if constraint is None:
        return None
    violations = violating_steps(seed_data, constraint) + sum(int(c.get("violations", 0)) for c in collected)
    steps = int(seed_data.shape[0]) + sum(int(c.get("steps", 0)) for c in collected)
    return {"violating_steps": violations, "steps": steps, "cost_rate": violations / max(steps, 1),
            "per_iteration": [c.get("violations") for c in collected]}  # fmt: skip


def evaluate_agents(cfg: DictConfig, parts, agent: MPCAgent, action_spec) -> dict:
    """The planner's and (with a learned actor) the actor's own returns on the evaluation episodes."""
    limit = env_kwargs(cfg.env)
    steps = max(1000, limit.get("max_episode_steps", 0))
    out = {}
    agents = {} if agent is None else {"": agent}
    ac = parts.actor_critic
    if ac is not None and action_spec.domain == "continuous":
        actor = PolicyPlanner(ImaginationEnv(parts.model, action_spec), 1, policy_module=ac.policy_module())
        agents["policy_"] = MPCAgent(parts.model, actor)
    for prefix, policy in agents.items():
        with planning_precision(parts.model, cfg.planner.dtype, action_spec, report=False):
            result = evaluate_policy(cfg.env.id, policy, cfg.eval.episodes, cfg.eval.first_seed, steps,
                                     str(parts.model.device), env_kwargs=limit)  # fmt: skip
        out.update({f"{prefix}return_mean": result["mean"], f"{prefix}return_std": result["std"],
                    f"{prefix}returns": result["returns"]})  # fmt: skip
    return out


class CurvePhase:
    """``learning_curve.csv`` and ``learning_curve.png``: the online loop's points and the final evaluation's, the
    actor alone beside the planner, the random policy's return and (DeepMind Control) the anchors at 100k steps.

    Returns ``learning_curve`` (the points) and ``policy_returns`` (the actor alone at the end)."""

    name, remedies = "curve", {}

    def __init__(self, job, parts):
        self.job, self.parts = job, parts

    def run(self, step: PhaseStep) -> dict:
        cfg, parts = self.job.cfg, self.parts
        done = step.runner.state["outputs"]
        final, online = done["evaluate"], done["online"]
        profile = done["diagnose"]["error_profile"]
        point = {"env_steps": online["env_steps"], "iteration": online["iterations"], "wall_s": online["wall_s"],
                 "error_profile": profile["mean_errors"], "recommended_horizon": profile["recommended_max_horizon"],
                 "return_mean": final["evaluation"]["planned"]["mean"],
                 "return_std": final["evaluation"]["planned"]["std"], "returns": final["planned_returns"]}  # fmt: skip
        if parts.actor_critic is not None and self.job.action_spec.domain == "continuous":
            with own_stream(parts.model.device, cfg.seed):
                alone = evaluate_agents(cfg, parts, None, self.job.action_spec)
            point.update({k: v for k, v in alone.items() if k.startswith("policy_")})
        curve = [*online["curve"], point]
        random = final.get("random_returns")
        random_mean = None if random is None else sum(random) / len(random)
        write_curve(self.job.run_dir / CURVE_CSV, curve, random_mean)
        figure = plot_learning_curve(curve, random_mean, dmc_anchors(cfg.env.id, bool(cfg.env.get("from_pixels"))),
                                     self.job.run_dir / CURVE_PNG, title=f"{cfg.env.id} ({cfg.planner.name})")
        from rssm_mpc.loggers import log_figure

        log_figure(self.job.logger, "learning_curve", figure)
        return {"learning_curve": curve, "policy_returns": point.get("policy_returns")}

    def restore(self, outputs: dict) -> None:
        pass


def write_curve(path: Path, curve: list[dict], random_mean: float | None) -> None:
    """One row per evaluation: env steps, the planner's and the actor's mean and std, the random policy's mean."""
    columns = ["env_steps", "iteration", "wall_s", "return_mean", "return_std", "policy_return_mean",
               "policy_return_std", "random_return_mean", "recommended_horizon", "one_step_error"]  # fmt: skip
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        for p in curve:
            row = {k: p.get(k) for k in columns}
            row["random_return_mean"] = random_mean
            profile = p.get("error_profile")
            row["one_step_error"] = profile[1] if profile and len(profile) > 1 else None
            writer.writerow(row)


def plot_learning_curve(curve: list[dict], random_mean, anchors: dict | None, path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    x = [p["env_steps"] for p in curve]
    for key, label in (("return_mean", "planner"), ("policy_return_mean", "actor alone")):
        points = [(xi, p[key], p.get(key.replace("mean", "std"), 0.0)) for xi, p in zip(x, curve) if key in p]
        if points:
            xs, ys, ss = zip(*points)
            ax.plot(xs, ys, marker="o", label=label)
            ax.fill_between(xs, [y - s for y, s in zip(ys, ss)], [y + s for y, s in zip(ys, ss)], alpha=0.15)
    if random_mean is not None:
        ax.axhline(random_mean, color="grey", linestyle=":", label="random policy")
    for i, (name, value) in enumerate((anchors or {}).items()):
        ax.scatter([100_000], [value], marker="*", s=120, color=f"C{i + 2}", label=f"{name} at 100k", zorder=3)
    ax.set_xlabel("env steps")
    ax.set_ylabel("episode return (mean of the evaluation episodes)")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)
