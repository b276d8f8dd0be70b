"""Model predictive path integral control (MPPI), as TD-MPC2 plans: return-weighted elites, std clamped."""

from __future__ import annotations

from typing import Callable

import torch
from tensordict import NestedKey, TensorDictBase

from rssm_mpc import keys
from rssm_mpc.planners.base import PLAN_KEY, PlannerBase, check_positive_int
from rssm_mpc.planners.objective import rankable


def mppi_weights(returns: torch.Tensor, temperature: float) -> torch.Tensor:
    """Normalised weights ``exp(temperature (R - max R))`` over the last dimension: never overflows.

    A NaN or infinite return gets weight 0 (``returns`` as :func:`~rssm_mpc.planners.rankable` leaves them);
    where every return is non-finite the weights are uniform.
    """
    finite = torch.isfinite(returns)
    top = torch.where(finite, returns, torch.full_like(returns, -torch.inf)).amax(-1, keepdim=True)
    top = torch.where(torch.isfinite(top), top, torch.zeros_like(top))
    scores = torch.where(finite, torch.exp(temperature * (returns - top)), torch.zeros_like(returns))
    total = scores.sum(-1, keepdim=True)
    uniform = torch.full_like(scores, 1.0 / scores.shape[-1])
    return torch.where(total > 0, scores / total.clamp_min(torch.finfo(scores.dtype).tiny), uniform)


class MPPIPlanner(PlannerBase):
    """MPPI over the ``top_k`` best of ``num_candidates`` Gaussian samples, ``optim_steps`` times per call.

    Each iteration samples around the mean (warm-started from the previous
    plan, shifted), keeps the ``top_k`` best sequences and refits the mean and
    std to them weighted by ``exp(temperature * (R - max R))`` (the maximum is
    subtracted, so large returns never overflow; torchrl's ``MPPIPlanner``
    does not, and re-initialises every call), the std clamped to
    ``[min_std, max_std]``. The first action of the final mean is executed.
    TD-MPC2's settings: 512 samples, 64 elites, 6 iterations, 24 from a
    policy prior, temperature 0.5, std in ``[0.05, 2]``.

    Discrete actions (``OneHot`` / ``Categorical`` specs): the same rule on per-step
    categorical distributions. Sequences are drawn from them, the elites are every
    candidate at least as good as the ``top_k``-th best (discrete returns tie: in
    CartPole every sequence that survives the horizon earns the same), weighted by
    ``exp(temperature (R - max R))``; each step's new distribution is the weighted
    frequency of the elites' actions, floored at ``min_prob``; the most likely first
    action is executed. ``init_std``, ``min_std`` and ``max_std`` apply to continuous
    actions only.

    Args:
        env: a batch-unlocked torchrl env to imagine in.
        planning_horizon, optim_steps, num_candidates, top_k: as for CEM.
        temperature: the weights' inverse temperature (larger: closer to the best elite alone).
        init_std: the std at each call's start (default ``max_std``).
        min_std, max_std: the std's range after each refit (action units; defaults 0.05 and 2, TD-MPC2's).
        min_prob: discrete actions: the floor of each action's probability after each refit (default ``0.1 / n``).
        momentum: weight of the previous mean in each refit.
        gamma, warm_start, value_module, value_key, plan_key, use_fast_path, policy_module, policy_samples,
            reward_key, action_key: see :class:`~rssm_mpc.planners.PlannerBase`.

    Examples:
        >>> from torchrl.envs import PendulumEnv
        >>> env = PendulumEnv()
        >>> planner = MPPIPlanner(env, planning_horizon=5, optim_steps=3, num_candidates=32, top_k=8)
        >>> planner(env.reset(env.gen_params(batch_size=[2])))["action"].shape
        torch.Size([2, 1])
    """

    supports_discrete = True
    config_aliases = {**PlannerBase.config_aliases, "iterations": "optim_steps"}

    def __init__(
        self,
        env,
        planning_horizon: int,
        optim_steps: int = 6,
        num_candidates: int = 512,
        top_k: int | None = None,
        reward_key: NestedKey = (keys.NEXT, keys.REWARD),
        action_key: NestedKey = keys.ACTION,
        *,
        gamma: float = 0.99,
        temperature: float = 0.5,
        init_std: float | None = None,
        min_std: float | None = None,
        max_std: float | None = None,
        min_prob: float | None = None,
        momentum: float = 0.0,
        warm_start: bool = True,
        value_module: Callable[[TensorDictBase], TensorDictBase] | None = None,
        value_key: NestedKey = keys.VALUE,
        plan_key: NestedKey = PLAN_KEY,
        use_fast_path: bool = True,
        policy_module: Callable[[TensorDictBase], TensorDictBase] | None = None,
        policy_samples: int = 0,
        uncertainty=None,
        constraint=None,
    ):
        top_k = max(1, round(0.1 * num_candidates)) if top_k is None and isinstance(num_candidates, int) else top_k
        check_positive_int("MPPIPlanner", optim_steps=optim_steps, num_candidates=num_candidates, top_k=top_k)
        if top_k > num_candidates:
            raise ValueError(f"MPPIPlanner: top_k={top_k} elites cannot exceed num_candidates={num_candidates}")
        if not (isinstance(temperature, (int, float)) and temperature > 0):
            raise ValueError(f"MPPIPlanner: temperature must be > 0, got {temperature!r}")
        if not 0.0 <= momentum < 1.0:
            raise ValueError(f"MPPIPlanner: momentum must be in [0, 1), got {momentum!r}")
        if policy_samples >= num_candidates:
            raise ValueError(
                f"MPPIPlanner: policy_samples={policy_samples} must be below num_candidates={num_candidates}"
            )
        super().__init__(
            env, planning_horizon, reward_key, action_key, gamma=gamma, warm_start=warm_start,
            value_module=value_module, value_key=value_key, plan_key=plan_key, use_fast_path=use_fast_path,
            policy_module=policy_module, policy_samples=policy_samples, uncertainty=uncertainty, constraint=constraint,
        )  # fmt: skip
        self.optim_steps, self.num_candidates, self.top_k = optim_steps, num_candidates, top_k
        self.temperature, self.momentum = temperature, momentum
        if self.discrete:
            if max_std is not None:
                raise ValueError(
                    f"MPPIPlanner: max_std={max_std!r} applies to continuous actions; this env's actions are "
                    "discrete: leave it unset, or set min_prob"
                )
            self.init_std, self.min_std, self.min_prob = self.sampling_settings(init_std, min_std, min_prob)
            self.max_std = None
            return
        max_std = 2.0 if max_std is None else max_std
        min_std = 0.05 if min_std is None else min_std
        if not (0.0 <= min_std <= max_std) or max_std <= 0:
            raise ValueError(f"MPPIPlanner: need 0 <= min_std <= max_std and max_std > 0, got {min_std!r}, {max_std!r}")
        self.init_std, self.min_std, self.min_prob = self.sampling_settings(
            max_std if init_std is None else init_std, min_std, min_prob
        )
        self.max_std = max_std

    @property
    def imagined_steps(self) -> int:
        return (self.num_candidates * self.optim_steps + self.policy_samples) * self.planning_horizon

    @torch.no_grad()
    def plan(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        if self.discrete:
            return self._plan_discrete(tensordict)
        batch = tensordict.batch_size
        n, horizon, k = self.num_candidates, self.planning_horizon, self.top_k
        mean = self.initial_plan(tensordict)  # [*B, H, dim]
        std = torch.full_like(mean, self.init_std)
        start = self.start_state(tensordict, n)
        proposed = self.policy_candidates(start)
        for _ in range(self.optim_steps):
            noise = torch.randn(*batch, n, horizon, mean.shape[-1], device=mean.device, dtype=mean.dtype)
            candidates = self.with_policy_candidates(
                self.feasible(mean.unsqueeze(-3) + std.unsqueeze(-3) * noise), proposed
            )
            returns = rankable(self.evaluate(start, self.as_actions(candidates)))
            top = returns.topk(k, dim=-1)
            elites = candidates.gather(-3, top.indices[..., None, None].expand(*batch, k, *candidates.shape[-2:]))
            weights = mppi_weights(top.values, self.temperature)[..., None, None]  # [*B, K, 1, 1]
            new_mean = (weights * elites).sum(-3)
            std = (weights * (elites - new_mean.unsqueeze(-3)) ** 2).sum(-3).sqrt().clamp(self.min_std, self.max_std)
            mean = self.momentum * mean + (1.0 - self.momentum) * new_mean
        return mean[..., 0, :].reshape(*batch, *self._action_shape), self.shifted(mean)

    def _plan_discrete(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        n, k = self.num_candidates, self.top_k
        probs = self.initial_plan(tensordict)  # [*B, H, n]
        start = self.start_state(tensordict, n)
        for _ in range(self.optim_steps):
            index = self.sample_discrete(probs, n)  # [*B, N, H]
            returns = rankable(self.evaluate(start, self.discrete_actions(index)))
            threshold = returns.topk(k, dim=-1).values[..., -1:]  # [*B, 1]: ties with the K-th best are elites
            elite_returns = torch.where(returns >= threshold, returns, torch.full_like(returns, -torch.inf))
            probs = self.refit_categorical(probs, index, mppi_weights(elite_returns, self.temperature).to(probs.dtype))
        return self.discrete_actions(probs[..., 0, :].argmax(-1)), self.shifted(probs)
