"""Evaluating policies on the real environment: seeded episodes, all stepping together."""

from __future__ import annotations

import time
from functools import partial
from typing import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import SerialEnv

from rssm_mpc import keys
from rssm_mpc.data.envs import make_env


def episode_seeds(first_seed: int, episodes: int) -> list[int]:
    """Seeds of the evaluation episodes: every method is compared on the same starts."""
    return [first_seed + i for i in range(episodes)]


def make_eval_env(env_id: str, seeds: Sequence[int], device: str = "cpu", **env_kwargs) -> SerialEnv:
    """One sub-env per episode, each seeded with its own seed, stepped as one batch."""
    return SerialEnv(len(seeds), [partial(make_env, env_id, seed=s, device=device, **env_kwargs) for s in seeds])


def step_violations(observations: torch.Tensor, actions: torch.Tensor, constraint) -> torch.Tensor:
    """``[..., T]`` bool: step ``t`` of one episode's ``observations`` (the next ones, ``[..., T, obs_dim]``) and
    ``actions`` (``[..., T, dim]``) breaks a limit of ``constraint``: its next observation lies beyond the
    observation limit, or its action changes by more than ``action_change`` from the step before."""
    violated = constraint.violated(observations)
    if constraint.action_change is not None:
        actions = actions.reshape(*actions.shape[:-1], -1).float()
        changed = constraint.change_violated(actions[..., 1:, :], actions[..., :-1, :])
        violated = violated.clone()
        violated[..., 1:] |= changed
    return violated


def episode_violations(rollout, constraint) -> torch.Tensor:
    """``[batch]`` steps of the first episode of each row that break a limit of ``constraint``
    (:func:`step_violations`)."""
    obs = rollout.get((keys.NEXT, keys.OBSERVATION))
    done = rollout.get((keys.NEXT, keys.DONE)).reshape(*rollout.shape).long()
    before_first_done = (done.cumsum(-1) - done) == 0
    violated = step_violations(obs, rollout.get(keys.ACTION), constraint).reshape(*rollout.shape)
    return (violated & before_first_done).sum(-1)


def episode_returns(rollout) -> torch.Tensor:
    """``[batch]`` return of the first episode of each row of a ``[batch, time]`` rollout."""
    reward = rollout.get((keys.NEXT, keys.REWARD)).reshape(*rollout.shape)
    done = rollout.get((keys.NEXT, keys.DONE)).reshape(*rollout.shape).long()
    before_first_done = (done.cumsum(-1) - done) == 0
    return (reward * before_first_done).sum(-1)


class _Progress:
    """Wraps a policy: one progress-bar tick per batched control step, with the episodes still running."""

    def __init__(self, policy, total: int | None, episodes: int):
        from tqdm.auto import tqdm

        self.policy = policy
        self.bar = tqdm(total=total, desc="evaluate", unit="step", leave=False)
        self.episodes = episodes

    def __call__(self, tensordict):
        done = tensordict.get(keys.DONE, None)
        running = self.episodes if done is None else int((~done.reshape(self.episodes, -1).any(-1)).sum())
        self.bar.set_postfix(running=f"{running}/{self.episodes}", refresh=False)
        self.bar.update(1)
        return self.policy(tensordict)

    def close(self):
        self.bar.close()


def rollout_episodes(rollout) -> TensorDictBase:
    """The first episode of each row of a ``[batch, time]`` rollout as one flat ``[frames]`` tensordict in the
    collector's layout (what :func:`~rssm_mpc.data.save_dataset` saves and the diagnostic, the forecast and
    training read): each row's steps up to and including its first ``done``, numbered by row in
    ``("collector", "traj_ids")``."""
    done = rollout.get((keys.NEXT, keys.DONE)).reshape(rollout.shape)
    episodes = []
    for row in range(rollout.shape[0]):
        ended = done[row].nonzero()
        length = int(ended[0]) + 1 if ended.numel() else rollout.shape[1]
        episode = rollout[row, :length].clone()
        episode.set(keys.TRAJ_ID, torch.full((length,), row, dtype=torch.int64, device=episode.device))
        episodes.append(episode)
    return torch.cat(episodes)


@torch.no_grad()
def evaluate_policy(
    env_id: str,
    policy=None,
    episodes: int = 20,
    first_seed: int = 0,
    max_steps: int = 1000,
    device: str = "cpu",
    env_kwargs: dict | None = None,
    progress: bool = False,
    expected_steps: int | None = None,
    constraint=None,
    keep_rollout: bool = False,
) -> dict:
    """Run ``policy`` (``None``: uniform random actions) for ``episodes`` seeded episodes in one batch.

    Episodes end at the env's own end (termination or time limit; ``env_kwargs``
    go to ``gymnasium.make``, e.g. ``max_episode_steps``) or after ``max_steps``.

    Returns:
        ``returns`` (one per episode, in seed order), ``mean``, ``std``,
        ``seeds``, ``steps`` (control steps taken by the batch) and
        ``seconds_per_step`` (wall time of one batched control step).

    Raises a ``FloatingPointError`` naming the seeds when an episode's return is not finite.

    ``progress=True`` shows a progress bar of the control steps (out of
    ``expected_steps``, e.g. the time limit) and the episodes still running.

    With a ``constraint`` (:class:`~rssm_mpc.planners.objective.Constraint`) it also returns
    ``violations``: per episode, the steps whose observation lay beyond the limit. With ``keep_rollout``
    it also returns ``rollout``, the ``[episodes, steps]`` tensordict the env stepped (see
    :func:`rollout_episodes`).
    """
    if episodes <= 0:
        raise ValueError(f"eval.episodes must be a positive integer, got {episodes!r}")
    seeds = episode_seeds(first_seed, episodes)
    # Closing torchrl's batched env raises torch's thread count (to what torch started with): keep the caller's.
    threads = torch.get_num_threads()
    env = make_eval_env(env_id, seeds, device, **(env_kwargs or {}))
    shown = _Progress(policy, expected_steps or max_steps, episodes) if progress and policy is not None else None
    try:
        start = time.perf_counter()
        rollout = env.rollout(
            max_steps,
            policy=shown if shown is not None else policy,
            break_when_any_done=False,
            break_when_all_done=True,
        )
        elapsed = time.perf_counter() - start
    finally:
        if shown is not None:
            shown.close()
        env.close()
        torch.set_num_threads(threads)
    returns = episode_returns(rollout).cpu().numpy().astype(float)
    broken = [seed for seed, ret in zip(seeds, returns) if not np.isfinite(ret)]
    if broken:
        # A NaN return is a failure (a policy that emitted non-finite actions), never a number to average.
        raise FloatingPointError(
            f"evaluation on {env_id}: the episodes of seeds {broken} have non-finite returns (the policy's actions "
            "were not finite); check the model and the planner"
        )
    out = {}
    if constraint is not None:
        out["violations"] = episode_violations(rollout, constraint).cpu().tolist()
    if keep_rollout:
        out["rollout"] = rollout
    return {
        **out,
        "returns": returns.tolist(),
        "mean": float(np.mean(returns)),
        "std": float(np.std(returns)),
        "seeds": seeds,
        "steps": int(rollout.shape[-1]),
        "seconds_per_step": elapsed / max(1, rollout.shape[-1]),
    }
