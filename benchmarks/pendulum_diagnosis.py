"""Where a Pendulum planner loses to the optimum: the model, the terminal value, the search or the discount.

    python benchmarks/pendulum_diagnosis.py --checkpoint outputs/<run>                 # seeds 1000-1019
    python benchmarks/pendulum_diagnosis.py --checkpoint outputs/<run> --first-seed 3000 --out /tmp/diagnosis_3000.json
    python benchmarks/pendulum_diagnosis.py --checkpoint outputs/<run> --dp-cache /tmp/pendulum_dp.pt  # DP solved once
    python benchmarks/pendulum_diagnosis.py --checkpoint outputs/<run> planner.policy_prior=false    # other settings

The planner (``--planner``, default ``icem``: the default Pendulum agent, with the run's terminal value and its
actor's proposals; more ``planner.<setting>=`` overrides after the options) is evaluated on ``--episodes`` seeded
starts exactly as ``scripts/evaluate.py checkpoint=<run> planner=<name> threads=1`` evaluates them (the same seed,
batch, precision and env wrappers: the returns are ``benchmarks/planner_returns.py``'s, bit for bit), recording at
every control step the plan it executes and every candidate sequence its objective scores. The optimum of each
start is ``benchmarks/pendulum_optimum.py``'s (finite-horizon dynamic programming on the angle x speed grid,
played greedily from the same seeded start). Every start more than ``--threshold`` below its optimum is diagnosed,
and for contrast the start closest to its optimum among those that need a swing-up (optimum below -10):

* **where**: the regret of each executed action, ``W(s_t) - r_t - W(s_t+1)``, ``W`` the return of the DP's greedy
  play with the steps left (simulated with Pendulum's equations). An episode's regrets add up to its gap to the
  optimum: they say at which steps the return was lost.
* **the value**: the terminal value ``V(z_t)`` on the posterior latent of the observation history (filtered as
  the agent filters), along the executed and the optimal trajectories, against the DP's discounted optimum
  ``V*_gamma(s_t)`` (the played return of the discounted DP's greedy policy). Both are in the env's reward units
  with the planner's gamma (0.99): the value is learned on the model's imagined rewards, which the model
  de-normalises (``reward_scale`` only scales its training targets), with the same discount. The ranking is also
  compared with the undiscounted optimum of the steps left (Pearson and Spearman).
* **the objective**: from each executed state, four scores of the DP's optimal next ``H`` actions and of the
  executed plan: the planner's objective (imagined discounted rewards plus ``gamma^H V`` at the imagined latent);
  the real discounted rewards plus ``gamma^H V`` at the posterior latent of the real outcome (a perfect model);
  the real rewards plus ``gamma^H V*_gamma`` of the real end state (a perfect value as well); and the sequence's
  true worth in the episode (its real rewards plus ``W`` of the steps left after it).
* **the search**: the distance (RMS over the ``H`` actions, N m) from the optimal sequence to the nearest
  candidate the objective scored, and the true worth of the best candidate the search had in hand.

Each step's regret is charged to the first link that ranks the executed plan above the optimal one: ``search``
(the objective prefers the optimal sequence: the planner never drew or kept it), ``model`` (the objective prefers
the executed plan; with the real outcome the same value would not), ``value`` (with the real outcome the learned
value still prefers it; ``V*_gamma`` would not) or ``discount`` (even ``V*_gamma`` prefers it: the discounted
objective itself, not the undiscounted return of the steps left, favours the executed plan). Prints a table;
writes ``--out`` (JSON, per start and per step) and ``--markdown`` (a short summary).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf
from pendulum_optimum import MAX_TORQUE, GreedyPolicy, Grid, step  # benchmarks/ is the script's own directory
from tensordict import TensorDict

from rssm_mpc import keys
from rssm_mpc.evaluation import evaluate_policy
from rssm_mpc.jobs.build import env_kwargs, planning_precision, seed_everything, set_threads
from rssm_mpc.jobs.checks import check_evaluation_config
from rssm_mpc.jobs.evaluate import EvaluatePhase, Planning, with_run_planner
from rssm_mpc.jobs.rundir import load_trained_run, resolve_checkpoints
from rssm_mpc.models import load_checkpoint
from rssm_mpc.planners.objective import imagined_return
from rssm_mpc.planners.sampling import SamplingPlanner

ROOT = Path(__file__).resolve().parents[1]
CAUSES = ("search", "model", "value", "discount")


# ---------------------------------------------------------------------------------------------------- the optimum
def solve_tables(grid: Grid, torques: torch.Tensor, horizon: int, gamma: float = 1.0,
                 tolerance: float | None = None) -> list[torch.Tensor]:  # fmt: skip
    """``pendulum_optimum.solve`` in preallocated buffers (the same numbers for ``gamma=1``, about twice as fast),
    with an optional discount, ``values[k] = max_a r(s, a) + gamma * values[k - 1](s')``, and an early stop once no
    value changes by more than ``tolerance`` (``None``: all ``horizon`` backups)."""
    theta, speed = torch.meshgrid(grid.theta, grid.speed, indexing="ij")
    nxt_theta, nxt_speed, reward = step(theta[..., None], speed[..., None], torques)
    index, weight = grid.weights(nxt_theta, nxt_speed)
    corners, q = torch.empty_like(weight), torch.empty_like(reward)
    values = [torch.zeros_like(theta)]
    for _ in range(horizon):
        torch.take(values[-1], index, out=corners)
        corners.mul_(weight)
        torch.sum(corners, -1, out=q)
        if gamma != 1.0:
            q.mul_(gamma)
        q.add_(reward)
        values.append(q.max(-1).values)
        if tolerance is not None and float((values[-1] - values[-2]).abs().max()) < tolerance:
            break
    return values


@dataclass
class Optimum:
    """The DP on one grid: undiscounted with ``k`` steps left (``tables[k]``: the episode's optimum, what
    :class:`GreedyPolicy` plays) and discounted by ``gamma`` over an unbounded horizon (``discounted``, converged).

    The values the diagnosis reports are the returns of these greedy policies played with Pendulum's equations
    (:meth:`play`, :meth:`play_discounted`), not interpolated table values: near the switching curves of the swing-up
    (where two strategies tie) the interpolation is off by several return units, a played return is not.
    """

    grid: Grid
    torques: torch.Tensor
    tables: torch.Tensor  # [horizon + 1, angles - 1, speeds]
    discounted: torch.Tensor  # [angles - 1, speeds]
    gamma: float
    discounted_steps: int  # the discounted return is played for this many steps (gamma^steps < 1%)

    @property
    def horizon(self) -> int:
        return self.tables.shape[0] - 1

    def value(self, theta: torch.Tensor, speed: torch.Tensor, left: torch.Tensor) -> torch.Tensor:
        """``V*_left(s)`` interpolated (``left`` clamped to ``[0, horizon]``), broadcast over ``theta``'s shape."""
        index, weight = self.grid.weights(theta, speed)
        left = left.clamp(0, self.horizon).long().expand(theta.shape)
        flat = self.tables.reshape(self.tables.shape[0], -1)
        return (flat[left[..., None], index] * weight).sum(-1)

    def greedy(self, theta: torch.Tensor, speed: torch.Tensor, left: torch.Tensor) -> torch.Tensor:
        """The torques ``[N]`` :class:`GreedyPolicy` takes at the states ``[N]`` with ``left >= 1`` steps left."""
        nxt_theta, nxt_speed, reward = step(theta[:, None], speed[:, None], self.torques)
        q = reward + self.value(nxt_theta, nxt_speed, left[:, None] - 1)
        return self.torques[q.argmax(-1)]

    def greedy_discounted(self, theta: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        nxt_theta, nxt_speed, reward = step(theta[:, None], speed[:, None], self.torques)
        return self.torques[(reward + self.gamma * self.grid.lookup(self.discounted, nxt_theta, nxt_speed)).argmax(-1)]

    def sequence(self, theta: torch.Tensor, speed: torch.Tensor, left: torch.Tensor, horizon: int) -> torch.Tensor:
        """``[N, horizon]``: the DP's greedy actions from the states ``[N]`` with ``left`` steps left (past the
        episode's end, as with one step left)."""
        actions = []
        for j in range(horizon):
            actions.append(self.greedy(theta, speed, (left - j).clamp(min=1)))
            theta, speed, _ = step(theta, speed, actions[-1])
        return torch.stack(actions, -1)

    def play(self, theta: torch.Tensor, speed: torch.Tensor, left: torch.Tensor) -> torch.Tensor:
        """The return of the DP's greedy play from each state with ``left`` steps left (0 where none is left)."""
        shape = theta.shape
        theta, speed = theta.reshape(-1), speed.reshape(-1)
        left = left.expand(shape).reshape(-1).long()
        total = torch.zeros_like(theta)
        for j in range(int(left.max().clamp(min=0))):
            k = left - j
            theta, speed, reward = step(theta, speed, self.greedy(theta, speed, k.clamp(min=1)))
            total += torch.where(k > 0, reward, torch.zeros_like(reward))
        return total.reshape(shape)

    def play_discounted(self, theta: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        """The discounted return of the discounted DP's greedy play from each state (``V*_gamma``, played)."""
        shape = theta.shape
        theta, speed = theta.reshape(-1), speed.reshape(-1)
        total = torch.zeros_like(theta)
        for j in range(self.discounted_steps):
            theta, speed, reward = step(theta, speed, self.greedy_discounted(theta, speed))
            total += self.gamma**j * reward
        return total.reshape(shape)


def solve_optimum(angles: int, speeds: int, torques: int, horizon: int, gamma: float, cache: Path | None) -> Optimum:
    """The DP tables (from ``cache`` where it holds these settings; written there otherwise)."""
    settings = {"angles": angles, "speeds": speeds, "torques": torques, "horizon": horizon, "gamma": gamma,
                "discounted_tolerance": 1e-4}  # fmt: skip
    steps = int(math.ceil(math.log(0.01) / math.log(gamma))) if gamma < 1 else horizon
    if cache is not None and cache.is_file():
        saved = torch.load(cache, weights_only=True)
        if saved.get("settings") == settings:
            return Optimum(Grid(angles, speeds), saved["torques"], saved["tables"], saved["discounted"], gamma, steps)
        print(f"--dp-cache {cache}: made with other settings ({saved.get('settings')}); solving again")
    grid = Grid(angles, speeds)
    actions = torch.linspace(-MAX_TORQUE, MAX_TORQUE, torques, dtype=torch.float64)
    tables = torch.stack(solve_tables(grid, actions, horizon))
    discounted = solve_tables(grid, actions, 4 * steps, gamma, tolerance=1e-4)[-1] if gamma < 1 else tables[-1]
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"settings": settings, "torques": actions, "tables": tables, "discounted": discounted}, cache)
    return Optimum(grid, actions, tables, discounted, gamma, steps)


def play_optimum(optimum: Optimum, env_id: str, first_seed: int, episodes: int, limit: dict) -> dict:
    """The DP's greedy episodes from the seeded starts (``pendulum_optimum.py``'s): returns, observations, actions."""
    policy = GreedyPolicy(optimum.grid, list(optimum.tables), optimum.torques, optimum.horizon)
    result = evaluate_policy(env_id, policy, episodes, first_seed, max_steps=optimum.horizon, env_kwargs=limit,
                             keep_rollout=True)  # fmt: skip
    rollout = result["rollout"]
    return {"returns": result["returns"], "observation": rollout.get(keys.OBSERVATION).float(),
            "action": rollout.get(keys.ACTION).float().reshape(*rollout.shape, -1)}  # fmt: skip


# ---------------------------------------------------------------------------------------------------- the planner
class Recorder:
    """Wraps a sampling planner's instance: records, per planning call, every candidate its objective scores and
    the plan it executes (the final mean, or the best sequence with ``return_best``). It changes nothing the
    planner computes or draws."""

    def __init__(self, planner: SamplingPlanner):
        if not isinstance(planner, SamplingPlanner) or planner.discrete:
            raise ValueError(f"the diagnosis records a sampling planner over continuous actions, not {planner!r}")
        self.planner, self.plans, self.candidates, self._scored = planner, [], [], []
        self._evaluate, self._plan, self._warm = planner.evaluate, planner.plan, planner.next_warm_start
        planner.evaluate, planner.plan, planner.next_warm_start = self.evaluate, self.plan, self.next_warm_start

    def evaluate(self, start, actions):
        self._scored.append(actions.detach().reshape(*start.batch_size, -1).float().clone())  # [*B, N, H]
        return self._evaluate(start, actions)

    def next_warm_start(self, search):
        executed = search.best if self.planner.return_best else search.mean
        self.plans.append(executed.detach().reshape(*executed.shape[:-2], -1).float().clone())
        return self._warm(search)

    def plan(self, tensordict):
        self._scored = []
        out = self._plan(tensordict)
        self.candidates.append(torch.cat(self._scored, -2))
        return out


def evaluation_config(checkpoint: str, planner: str, extra: list[str]):
    """``scripts/evaluate.py checkpoint=<checkpoint> planner=<planner> threads=1 progress=false``'s config."""
    overrides = [f"checkpoint={checkpoint}", f"planner={planner}", "threads=1", "progress=false",
                 "eval.random_baseline=false", "logger.backend=none", *extra]  # fmt: skip
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose(config_name="evaluate", overrides=overrides)
    ckpt, _ = resolve_checkpoints(cfg.checkpoint, None)
    cfg, _ = with_run_planner(cfg, load_checkpoint(ckpt)[1], overrides)
    return cfg


def planner_episodes(cfg) -> dict:
    """The planner's evaluation episodes, as ``scripts/evaluate.py`` runs them, with what :class:`Recorder` saw."""
    facts = check_evaluation_config(cfg)
    set_threads(cfg.threads)
    seed_everything(cfg.seed)  # the evaluation job's order: seed, load, build, evaluate
    run = load_trained_run(facts["checkpoint"], facts["value_checkpoint"], facts["device"])
    full = OmegaConf.merge(OmegaConf.to_container(cfg, resolve=True), {"env": run.env_cfg})
    value = run.value_module() if facts["terminal_value"] else None
    plan = Planning(run.model, run.action_spec, value, run.policy_module(), facts["horizon"])
    phase = EvaluatePhase(full, lambda: plan, None, Path("."))
    agent = phase.agent(plan, report=True)
    recorder = Recorder(agent.planner)
    start = time.perf_counter()
    episodes = cfg.eval.episodes
    result = phase.episodes(agent, plan, 0, episodes, keep=True)
    seconds = time.perf_counter() - start
    flat = result["rollout"]
    steps = flat.shape[0] // episodes
    if steps * episodes != flat.shape[0]:
        raise ValueError("the diagnosis needs episodes of one length (Pendulum's time limit)")
    rollout = flat.reshape(episodes, steps)
    plans, executed = torch.stack(recorder.plans, 1), rollout.get(keys.ACTION).float().reshape(episodes, steps, -1)
    if plans.shape[1] != steps or not torch.allclose(plans[..., 0], executed[..., 0], atol=1e-5):
        raise RuntimeError("the recorded plans are not the ones executed (a planner fell back to its previous plan?)")
    return {
        "returns": result["returns"], "seconds": seconds, "run": run, "cfg": full, "agent": agent,
        "observation": rollout.get(keys.OBSERVATION).float(), "action": executed,
        "next_observation": rollout.get((keys.NEXT, keys.OBSERVATION)).float(),
        "reward": rollout.get((keys.NEXT, keys.REWARD)).double().reshape(episodes, steps),
        "det_state": rollout.get(keys.DET_STATE), "stoch_state": rollout.get(keys.STOCH_STATE),
        "plans": plans,  # [episodes, steps, H]
        "candidates": torch.stack(recorder.candidates, 1),  # [episodes, steps, scored, H]
    }  # fmt: skip


# ---------------------------------------------------------------------------------------------------- diagnosis
def angle_and_speed(observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    obs = observation.double()
    return torch.atan2(obs[..., 1], obs[..., 0]), obs[..., 2]


def observation_of(theta: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
    return torch.stack([torch.cos(theta), torch.sin(theta), speed], -1).float()


@torch.no_grad()
def filtered_states(model, observation: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The posterior latents ``[B, T, *]`` of observation histories, as the MPC agent filters them (its mode)."""
    batch, steps = observation.shape[:2]
    h = model.initial_state((batch,), observation.device)[0]
    hs, ss = [], []
    for t in range(steps):
        s = model.posterior(h, observation[:, t], sample=False).sample
        hs.append(h), ss.append(s)
        h = model.sequence_step(h, s, action[:, t])
    return torch.stack(hs, 1), torch.stack(ss, 1)


def simulate(theta: torch.Tensor, speed: torch.Tensor, actions: torch.Tensor):
    """Real rewards ``[..., H]``, observations ``[..., H, 3]`` and end states of ``actions [..., H]`` from a state."""
    rewards, observations = [], []
    for j in range(actions.shape[-1]):
        theta, speed, reward = step(theta, speed, actions[..., j].double())
        rewards.append(reward), observations.append(observation_of(theta, speed))
    return torch.stack(rewards, -1), torch.stack(observations, -2), theta, speed


@torch.no_grad()
def terminal_value_after(model, value_module, h, s, actions: torch.Tensor, observations: torch.Tensor):
    """``V`` at the posterior latent after the real outcome of ``actions [N, H]`` (observations ``[N, H, 3]``)."""
    for j in range(actions.shape[-1]):
        h = model.sequence_step(h, s, actions[:, j : j + 1].to(h.dtype))
        s = model.posterior(h, observations[:, j], sample=False).sample
    return value_of(value_module, h, s)


@torch.no_grad()
def value_of(value_module, h: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    td = TensorDict({keys.DET_STATE: h, keys.STOCH_STATE: s}, batch_size=h.shape[:-1])
    return value_module(td).get(keys.VALUE).reshape(h.shape[:-1]).double()


@torch.no_grad()
def objective_parts(planner, h: torch.Tensor, s: torch.Tensor, actions: torch.Tensor) -> dict[str, torch.Tensor]:
    """The planner's objective of ``actions [N, M, H]`` from the latents ``[N, *]``: ``score`` (what it ranks by),
    and its imagined discounted ``rewards`` and discounted terminal ``value`` (``score = rewards + value``)."""
    objective = planner.objective
    n, m, horizon = actions.shape
    start = TensorDict({keys.DET_STATE: h, keys.STOCH_STATE: s}, batch_size=[n]).unsqueeze(-1).expand(n, m)
    acts = actions.reshape(n, m, horizon, *planner.space.shape).to(planner.space.center.dtype)
    score = objective(start, acts).double()
    rollout = objective.rollout(start, acts)
    rewards = imagined_return(rollout, objective.gamma, objective.reward_key, objective.done_keys).double()
    return {"score": score, "rewards": rewards, "value": score - rewards}


def discounted(rewards: torch.Tensor, gamma: float) -> torch.Tensor:
    return (rewards * gamma ** torch.arange(rewards.shape[-1], dtype=rewards.dtype)).sum(-1)


def correlation(x: torch.Tensor, y: torch.Tensor) -> float:
    x, y = x - x.mean(), y - y.mean()
    return float((x * y).sum() / (x.norm() * y.norm()).clamp_min(1e-12))


def ranks(x: torch.Tensor) -> torch.Tensor:
    return torch.empty_like(x).scatter_(0, x.argsort(), torch.arange(len(x), dtype=x.dtype))


def value_check(v: torch.Tensor, v_gamma: torch.Tensor, v_left: torch.Tensor) -> dict[str, float]:
    """The learned value against the DP's along states: bias and RMSE against the discounted optimum (one scale),
    Pearson and Spearman correlations against it and against the undiscounted optimum with the steps left."""
    return {
        "states": len(v), "bias": float((v - v_gamma).mean()), "rmse": float((v - v_gamma).pow(2).mean().sqrt()),
        "pearson_discounted": correlation(v, v_gamma), "spearman_discounted": correlation(ranks(v), ranks(v_gamma)),
        "pearson_steps_left": correlation(v, v_left), "spearman_steps_left": correlation(ranks(v), ranks(v_left)),
    }  # fmt: skip


def rounded(x: torch.Tensor, digits: int = 4) -> list[float]:
    return [round(float(v), digits) for v in x]


def pair(x: torch.Tensor) -> dict[str, float]:
    """``{"optimal": x[0], "executed": x[1]}``."""
    return {"optimal": float(x[0]), "executed": float(x[1])}


def diagnose(episode: int, optimum: Optimum, planned: dict, best: dict, regret_floor: float, top: int) -> dict:
    """One start: the DP's regret of each executed step, the value along both trajectories, and at each executed
    state the four scores of the optimal and the executed plans, the nearest candidate, and the cause."""
    model, planner = planned["run"].model, planned["agent"].planner
    value_module, gamma, horizon = planner.objective.value_module, planner.objective.gamma, planner.planning_horizon
    obs, act = planned["observation"][episode], planned["action"][episode, :, 0].double()
    steps = obs.shape[0]
    theta, speed = angle_and_speed(obs)
    left = torch.arange(optimum.horizon, optimum.horizon - steps, -1)
    # Where: W(s_t) - r_t - W(s_t+1), W the return of the DP's greedy play; they add up to W(s_0) - the return.
    worth = optimum.play(theta, speed, left)
    nxt_theta, nxt_speed = angle_and_speed(planned["next_observation"][episode])
    regret = worth - planned["reward"][episode] - optimum.play(nxt_theta, nxt_speed, left - 1)

    # 1. The learned value against the optimum, at the executed and the optimal trajectories' states.
    h, s = planned["det_state"][episode], planned["stoch_state"][episode]
    best_obs = best["observation"][episode : episode + 1]
    bh, bs = best["det_state"][episode : episode + 1], best["stoch_state"][episode : episode + 1]
    b_theta, b_speed = angle_and_speed(best_obs[0])
    values = {}
    trajectories = {"executed": (theta, speed, h, s), "optimal": (b_theta, b_speed, bh[0], bs[0])}
    for name, (th, sp, hh, ss) in trajectories.items():
        values[name] = {"V": value_of(value_module, hh, ss), "V*_gamma": optimum.play_discounted(th, sp),
                        "V*_left": worth if name == "executed" else optimum.play(th, sp, left)}  # fmt: skip
    values["both"] = {k: torch.cat([values["executed"][k], values["optimal"][k]]) for k in values["executed"]}
    value_stats = {name: value_check(d["V"], d["V*_gamma"], d["V*_left"]) for name, d in values.items()}

    # 2. The four scores of the optimal next H actions and of the executed plan, from every executed state.
    opt = optimum.sequence(theta, speed, left, horizon)  # [T, H]
    chosen = planned["plans"][episode].double()  # [T, H]
    both = torch.stack([opt, chosen], 1)  # [T, 2, H]
    parts = objective_parts(planner, h, s, both.float())
    rewards, observations, end_theta, end_speed = simulate(theta[:, None], speed[:, None], both)
    inside = (torch.arange(horizon)[None, None, :] < left[:, None, None]).double()  # steps before the episode ends
    true_worth = (rewards * inside).sum(-1) + optimum.play(end_theta, end_speed, left[:, None] - horizon)
    real = discounted(rewards, gamma)
    v_end = torch.stack([terminal_value_after(model, value_module, h, s, both[:, i].float(), observations[:, i])
                         for i in range(2)], 1)  # fmt: skip
    v_star_end = optimum.play_discounted(end_theta, end_speed)
    perfect_model = real + gamma**horizon * v_end
    perfect_value = real + gamma**horizon * v_star_end
    scores = {"objective": parts["score"], "perfect_model": perfect_model, "perfect_value": perfect_value,
              "true": true_worth}  # fmt: skip
    gaps = {k: v[:, 0] - v[:, 1] for k, v in scores.items()}  # optimal minus executed
    cause = np.where(gaps["objective"].numpy() > 0, "search",
                     np.where(gaps["perfect_model"].numpy() > 0, "model",
                              np.where(gaps["perfect_value"].numpy() > 0, "value", "discount")))  # fmt: skip

    # 3. The search: the nearest scored candidate to the optimal sequence, and the best one in truth.
    cands = planned["candidates"][episode].double()  # [T, C, H]
    distance = (cands - opt[:, None]).pow(2).mean(-1).sqrt().min(-1).values
    c_rewards, _, c_theta, c_speed = simulate(theta[:, None], speed[:, None], cands)
    c_worth = (c_rewards * inside).sum(-1) + optimum.value(c_theta, c_speed, left[:, None] - horizon)  # ranked only
    index = torch.arange(steps)
    best_candidate = cands[index, c_worth.argmax(-1)]  # [T, H]
    b_rewards, _, b_end_theta, b_end_speed = simulate(theta, speed, best_candidate)
    b_worth = (b_rewards * inside[:, 0]).sum(-1) + optimum.play(b_end_theta, b_end_speed, left - horizon)
    b_score = objective_parts(planner, h, s, best_candidate[:, None].float())["score"][:, 0]

    counted = regret > regret_floor
    pair_error = (v_star_end[:, 0] - v_star_end[:, 1]) - (v_end[:, 0] - v_end[:, 1])
    charged = {c: float(regret[counted & torch.from_numpy(cause == c)].sum()) for c in CAUSES}
    decisions = []
    for t in torch.argsort(regret, descending=True)[:top].tolist():
        decisions.append({
            "step": t, "regret": float(regret[t]), "cause": str(cause[t]),
            "state": {"theta": float(theta[t]), "speed": float(speed[t])},
            "executed_plan": rounded(chosen[t], 3), "optimal_plan": rounded(opt[t], 3),
            "objective": pair(parts["score"][t]), "imagined_rewards": pair(parts["rewards"][t]),
            "imagined_value": pair(parts["value"][t]), "real_rewards": pair(real[t]),
            "value_at_real_end": pair(v_end[t]), "optimum_at_real_end": pair(v_star_end[t]),
            "perfect_model": pair(perfect_model[t]), "perfect_value": pair(perfect_value[t]),
            "true_worth": pair(true_worth[t]), "nearest_candidate_rms": float(distance[t]),
            "executed_plan_rms": float((chosen[t] - opt[t]).pow(2).mean().sqrt()),
            "best_candidate": {"true_worth": float(b_worth[t]), "objective": float(b_score[t])},
        })  # fmt: skip
    return {
        "seed": planned["seeds"][episode], "return": planned["returns"][episode], "optimum": best["returns"][episode],
        "gap": best["returns"][episode] - planned["returns"][episode], "optimum_played_from_start": float(worth[0]),
        "regret_sum": float(regret.sum()), "regret_charged": charged,
        "regret_credit": float(regret[regret < 0].sum()), "steps_charged": int(counted.sum()),
        "loss_steps": [int(counted.nonzero()[0]), int(counted.nonzero()[-1])] if counted.any() else None,
        "value": value_stats, "filter_error": planned["filter_error"],
        "value_bias_where_lost": float((values["executed"]["V"] - values["executed"]["V*_gamma"])[counted].mean())
        if counted.any() else None,
        # How much more the value prefers the executed plan's real end state to the optimal plan's than V*_gamma does.
        "value_pair_error_where_lost": float(pair_error[counted].mean()) if counted.any() else None,
        "objective_prefers_optimal": float((gaps["objective"][counted] > 0).double().mean()) if counted.any() else None,
        "nearest_candidate_rms_median": float(distance[counted].median()) if counted.any() else None,
        "decisions": decisions,
        "per_step": {
            "regret": rounded(regret), "cause": [str(c) for c in cause], "theta": rounded(theta),
            "speed": rounded(speed), "action": rounded(act), "objective_gap": rounded(gaps["objective"]),
            "perfect_model_gap": rounded(gaps["perfect_model"]), "perfect_value_gap": rounded(gaps["perfect_value"]),
            "true_gap": rounded(gaps["true"]), "nearest_candidate_rms": rounded(distance),
            "best_candidate_true_gap": rounded(true_worth[:, 0] - b_worth),
            "V": rounded(values["executed"]["V"], 3), "V*_gamma": rounded(values["executed"]["V*_gamma"], 3),
            "V*_left": rounded(values["executed"]["V*_left"], 3),
            "V_optimal_trajectory": rounded(values["optimal"]["V"], 3),
            "V*_gamma_optimal_trajectory": rounded(values["optimal"]["V*_gamma"], 3),
        },
    }  # fmt: skip


def verdict(report: dict, failing: bool = True, share: float = 0.2) -> str:
    """The links that fail: each cause charged with at least ``share`` of the regret, largest first (``-`` for a
    start diagnosed for contrast)."""
    if not failing:
        return "- (contrast)"
    charged = report["regret_charged"]
    total = sum(charged.values())
    if total <= 0:
        return "none"
    failing = sorted((c for c in CAUSES if charged[c] >= share * total), key=lambda c: -charged[c])
    return " + ".join(f"{c} {charged[c] / total:.0%}" for c in failing)


def cpu_name() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        return next(line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name"))
    except (OSError, subprocess.CalledProcessError, StopIteration):
        return platform.processor() or "unknown"


def _or_na(value, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


def markdown(result: dict) -> str:
    """A short summary of the diagnosis (what docs/planners.md quotes)."""
    lines = [
        f"Seeds {result['seeds'][0]}-{result['seeds'][-1]}: {result['planner']} {result['planner_mean']:.1f}, optimum "
        f"{result['optimum_mean']:.1f}; {len(result['failing'])} start(s) more than {result['threshold']:g} short "
        f"({', '.join(str(s) for s in result['failing']) or 'none'}).",
        "",
        "| seed | return | optimum | gap | steps lost | regret charged: search / model / value / discount | "
        "value misranking where lost | V - V*_gamma, all states (bias, RMSE; Pearson) | objective prefers optimal | "
        "nearest candidate (RMS, N m) | fails |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["diagnosed"]:
        c, v = r["regret_charged"], r["value"]["both"]
        where = "n/a" if r["loss_steps"] is None else f"{r['loss_steps'][0]}-{r['loss_steps'][1]}"
        lines.append(
            f"| {r['seed']}{' (contrast)' if r['seed'] == result['contrast'] else ''} | {r['return']:.1f} | "
            f"{r['optimum']:.1f} | {r['gap']:.1f} | {where} | {' / '.join(f'{c[k]:.1f}' for k in CAUSES)} | "
            f"{_or_na(r['value_pair_error_where_lost'], '+.1f')} | {v['bias']:+.1f}, {v['rmse']:.1f}; "
            f"{v['pearson_discounted']:.3f} | {_or_na(r['objective_prefers_optimal'], '.0%')} | "
            f"{_or_na(r['nearest_candidate_rms_median'], '.2f')} | {verdict(r, r['seed'] in result['failing'])} |"
        )
    return "\n".join(lines) + "\n"


def print_table(result: dict) -> None:
    print(f"\n{'seed':>6} {'return':>8} {'optimum':>8} {'gap':>6} {'lost':>7}  {'search/model/value/discount':>29}  "
          f"{'V pair':>9} {'V bias':>7} {'V rmse':>7}  fails")  # fmt: skip
    for r in result["diagnosed"]:
        c, v = r["regret_charged"], r["value"]["both"]
        where = "-" if r["loss_steps"] is None else f"{r['loss_steps'][0]}-{r['loss_steps'][1]}"
        pair_error = _or_na(r["value_pair_error_where_lost"], "+9.1f")
        print(f"{r['seed']:>6} {r['return']:>8.1f} {r['optimum']:>8.1f} {r['gap']:>6.1f} {where:>7}  "
              f"{' / '.join(f'{c[k]:5.1f}' for k in CAUSES):>29}  {pair_error:>9} {v['bias']:>+7.1f} "
              f"{v['rmse']:>7.1f}  {verdict(r, r['seed'] in result['failing'])}")  # fmt: skip
        for d in r["decisions"]:
            o, pm, pv, tw = d["objective"], d["perfect_model"], d["perfect_value"], d["true_worth"]
            print(f"    step {d['step']:>3} regret {d['regret']:5.2f} [{d['cause']:>9}]  objective opt "
                  f"{o['optimal']:8.2f} exec {o['executed']:8.2f} | real+V opt {pm['optimal']:8.2f} exec "
                  f"{pm['executed']:8.2f} | real+V* opt {pv['optimal']:8.2f} exec {pv['executed']:8.2f} | true opt "
                  f"{tw['optimal']:8.2f} exec {tw['executed']:8.2f} | nearest "
                  f"{d['nearest_candidate_rms']:.2f}")  # fmt: skip


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, help="a training run's directory or its checkpoint.pt")
    parser.add_argument("--planner", default="icem", help="the planner group (configs/planner/<name>.yaml)")
    parser.add_argument("--first-seed", type=int, default=1000)
    parser.add_argument("--episodes", type=int, default=20, help="stepped in one batch, as the evaluation does")
    parser.add_argument("--threshold", type=float, default=20.0, help="diagnose starts more than this short")
    parser.add_argument("--regret-floor", type=float, default=0.05, help="steps with less regret are not charged")
    parser.add_argument("--top", type=int, default=5, help="steps of most regret shown per start")
    parser.add_argument("--angles", type=int, default=361)
    parser.add_argument("--speeds", type=int, default=321)
    parser.add_argument("--torques", type=int, default=81)
    parser.add_argument("--dp-cache", type=Path, default=None, help="keep the DP tables in this file")
    parser.add_argument("--out", type=Path, default=Path("pendulum_diagnosis.json"))
    parser.add_argument("--markdown", type=Path, default=None, help="default: --out with .md")
    parser.add_argument("overrides", nargs="*", help="more scripts/evaluate.py overrides (planner.<setting>=...)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    seeds = [f"eval.first_seed={args.first_seed}", f"eval.episodes={args.episodes}"]
    cfg = evaluation_config(args.checkpoint, args.planner, [*seeds, *args.overrides])
    planned = planner_episodes(cfg)
    planned["seeds"] = list(range(args.first_seed, args.first_seed + args.episodes))
    env_cfg = planned["cfg"].env
    if env_cfg.id != "Pendulum-v1":
        raise ValueError(f"the diagnosis compares against Pendulum-v1's optimum; {args.checkpoint} is of {env_cfg.id}")
    limit = env_kwargs(env_cfg)
    steps = planned["observation"].shape[1]
    gamma = planned["agent"].planner.objective.gamma
    t1 = time.perf_counter()
    optimum = solve_optimum(args.angles, args.speeds, args.torques, steps, gamma, args.dp_cache)
    t2 = time.perf_counter()
    best = play_optimum(optimum, env_cfg.id, args.first_seed, args.episodes, limit)
    gaps = [b - p for b, p in zip(best["returns"], planned["returns"])]
    failing = [i for i, g in enumerate(gaps) if g > args.threshold]
    swing = [i for i in range(args.episodes) if best["returns"][i] < -10 and i not in failing] or [
        i for i in range(args.episodes) if i not in failing
    ]
    contrast = min(swing, key=lambda i: gaps[i]) if swing else None
    run = planned["run"]
    with planning_precision(run.model, planned["cfg"].planner.dtype, run.action_spec, report=False):  # as planned
        # The optimal histories filtered as the agent filters its own, in one batch of all episodes (the float sums,
        # and with them the posterior's mode, depend on the batch); on the executed histories it gives the agent's.
        best["det_state"], best["stoch_state"] = filtered_states(run.model, best["observation"], best["action"])
        own = filtered_states(run.model, planned["observation"], planned["action"])
        planned["filter_error"] = max(float((own[0] - planned["det_state"]).abs().max()),
                                      float((own[1] - planned["stoch_state"]).abs().max()))  # fmt: skip
        diagnosed = [diagnose(i, optimum, planned, best, args.regret_floor, args.top)
                     for i in failing + ([contrast] if contrast is not None else [])]  # fmt: skip
    for report in diagnosed:
        report["fails"] = verdict(report, report["seed"] in [planned["seeds"][i] for i in failing])
    t3 = time.perf_counter()
    planner = planned["agent"].planner
    result = {
        "checkpoint": str(planned["run"].checkpoint), "planner": args.planner,
        "planner_settings": OmegaConf.to_container(planned["cfg"].planner, resolve=True),
        "horizon": planner.planning_horizon, "imagined_steps": planner.imagined_steps, "gamma": gamma,
        "seeds": planned["seeds"], "returns": planned["returns"], "optima": best["returns"], "gaps": gaps,
        "planner_mean": float(np.mean(planned["returns"])), "optimum_mean": float(np.mean(best["returns"])),
        "threshold": args.threshold, "failing": [planned["seeds"][i] for i in failing],
        "contrast": None if contrast is None else planned["seeds"][contrast], "diagnosed": diagnosed,
        "grid": {"angles": args.angles, "speeds": args.speeds, "torques": args.torques, "steps": steps,
                 "discounted_steps": optimum.discounted_steps},
        "seconds": {"planner": planned["seconds"], "dp": t2 - t1, "diagnosis": t3 - t2, "total": t3 - t0},
        "cpu": cpu_name(), "threads": torch.get_num_threads(),
    }  # fmt: skip
    print_table(result)
    summary = markdown(result)
    print("\n" + summary)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    md = args.markdown or args.out.with_suffix(".md")
    md.write_text(summary)
    print(f"wrote {args.out} and {md} ({t3 - t0:.0f} s: planner {planned['seconds']:.0f} s, DP {t2 - t1:.0f} s, "
          f"diagnosis {t3 - t2:.0f} s; {result['cpu']}, 1 thread)")  # fmt: skip
    return result


if __name__ == "__main__":
    main()
