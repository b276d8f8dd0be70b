"""The improved Cross-Entropy Method (iCEM, Pinneri et al. 2020): more return per imagined step."""

from __future__ import annotations

from typing import Callable

import torch
from tensordict import NestedKey, TensorDictBase

from rssm_mpc import keys
from rssm_mpc.planners.base import PLAN_KEY, PlannerBase, check_positive_int, episode_start_mask
from rssm_mpc.planners.noise import colored_noise
from rssm_mpc.planners.objective import rankable


def _population(num_candidates: int, top_k: int, decay: float, iteration: int) -> int:
    return max(2 * top_k, int(num_candidates / decay**iteration))


class ICEMPlanner(PlannerBase):
    """iCEM: CEM with colored noise, a shrinking population, elites carried over, the best sequence executed.

    Per planning call, ``optim_steps`` iterations; iteration ``i`` samples
    ``max(2 top_k, num_candidates / population_decay ** i)`` sequences of
    colored noise (power spectrum ``1 / f ** noise_beta`` along the horizon:
    smooth, correlated actions) around the current mean, clamped to the
    bounds, and adds to them: at the first iteration the previous call's kept
    elites shifted by one step (warm start), at later ones the kept elites of
    the previous iteration, and at the last one the mean itself. The mean and
    std are refitted to the ``top_k`` elites with ``momentum`` (the std floored
    at ``min_std``, reset to ``init_std`` at every call); the first action of
    the best sequence seen in any iteration is executed (``return_best``, as
    the paper does; otherwise the mean's).

    Continuous actions only. The warm start (``plan_key``) holds the shifted
    mean and the shifted kept elites: ``[1 + n_keep, H, *action_shape]``.

    Args:
        env: a batch-unlocked torchrl env to imagine in.
        planning_horizon: length of each sequence.
        optim_steps: iterations per call.
        num_candidates: population of the first iteration.
        top_k: elites refitted per iteration.
        noise_beta: colored-noise exponent (0 white; 2-3 for slow tasks, 0.25 for fast-changing actions).
        population_decay: the population shrinks by this factor per iteration (``>= 1``).
        keep_elites: share of ``top_k`` carried to the next iteration and, shifted, to the next call.
        momentum: weight of the previous mean and std in each refit.
        init_std, min_std: the sampling std at each call's start, and its floor (action units).
        add_mean: add the mean as a candidate at the last iteration.
        return_best: execute the best sequence's first action (else the mean's).
        policy_samples: candidates the ``policy_module`` proposes per call (see
            :class:`~rssm_mpc.planners.PlannerBase`); ``None``: :attr:`AUTO_POLICY_SAMPLES`, or fewer where the
            last iteration's population would keep fewer than ``top_k`` samples of its own (0 without a
            ``policy_module``).
        gamma, warm_start, value_module, value_key, plan_key, use_fast_path, policy_module,
            reward_key, action_key: see :class:`~rssm_mpc.planners.PlannerBase`.

    Examples:
        >>> from torchrl.envs import PendulumEnv
        >>> env = PendulumEnv()
        >>> planner = ICEMPlanner(env, planning_horizon=5, optim_steps=3, num_candidates=32, top_k=4)
        >>> planner(env.reset(env.gen_params(batch_size=[2])))["action"].shape
        torch.Size([2, 1])
    """

    supports_discrete = False
    config_aliases = {**PlannerBase.config_aliases, "iterations": "optim_steps"}
    #: Proposals of the policy prior per call with ``policy_samples=None``: on the default Pendulum model, 32 of
    #: the 90 + 72 + 57 candidates scored better than 4 and 16 (docs/planners.md).
    AUTO_POLICY_SAMPLES = 32

    def __init__(
        self,
        env,
        planning_horizon: int,
        optim_steps: int = 3,
        num_candidates: int = 64,
        top_k: int | None = None,
        reward_key: NestedKey = (keys.NEXT, keys.REWARD),
        action_key: NestedKey = keys.ACTION,
        *,
        gamma: float = 0.99,
        noise_beta: float = 2.0,
        population_decay: float = 1.25,
        keep_elites: float = 0.3,
        momentum: float = 0.1,
        init_std: float | None = None,
        min_std: float | None = None,
        add_mean: bool = True,
        return_best: bool = True,
        warm_start: bool = True,
        value_module: Callable[[TensorDictBase], TensorDictBase] | None = None,
        value_key: NestedKey = keys.VALUE,
        plan_key: NestedKey = PLAN_KEY,
        use_fast_path: bool = True,
        policy_module: Callable[[TensorDictBase], TensorDictBase] | None = None,
        policy_samples: int | None = 0,
        uncertainty=None,
        constraint=None,
    ):
        top_k = max(1, round(0.1 * num_candidates)) if top_k is None and isinstance(num_candidates, int) else top_k
        check_positive_int("ICEMPlanner", optim_steps=optim_steps, num_candidates=num_candidates, top_k=top_k)
        if top_k > num_candidates:
            raise ValueError(f"ICEMPlanner: top_k={top_k} elites cannot exceed num_candidates={num_candidates}")
        for name, value, low, high in (("noise_beta", noise_beta, 0.0, 10.0), ("keep_elites", keep_elites, 0.0, 1.0),
                                       ("momentum", momentum, 0.0, 0.999)):  # fmt: skip
            if not (isinstance(value, (int, float)) and low <= value <= high):
                raise ValueError(f"ICEMPlanner: {name} must be in [{low}, {high}], got {value!r}")
        if not (isinstance(population_decay, (int, float)) and population_decay >= 1.0):
            raise ValueError(f"ICEMPlanner: population_decay must be >= 1, got {population_decay!r}")
        self.n_keep = int(round(keep_elites * top_k))
        if policy_samples is None:  # auto: up to AUTO_POLICY_SAMPLES, leaving top_k drawn in every iteration
            last = _population(num_candidates, top_k, population_decay, optim_steps - 1)
            policy_samples = min(self.AUTO_POLICY_SAMPLES, last - top_k) if policy_module is not None else 0
        super().__init__(
            env, planning_horizon, reward_key, action_key, gamma=gamma, warm_start=warm_start,
            value_module=value_module, value_key=value_key, plan_key=plan_key, use_fast_path=use_fast_path,
            policy_module=policy_module, policy_samples=policy_samples, uncertainty=uncertainty, constraint=constraint,
        )  # fmt: skip
        self.optim_steps, self.num_candidates, self.top_k = optim_steps, num_candidates, top_k
        self.noise_beta, self.population_decay, self.keep_elites = noise_beta, population_decay, keep_elites
        if policy_samples >= self.population(optim_steps - 1):
            raise ValueError(
                f"ICEMPlanner: policy_samples={policy_samples} must be below the last iteration's population "
                f"({self.population(optim_steps - 1)})"
            )
        self.momentum, self.add_mean, self.return_best = momentum, add_mean, return_best
        self.init_std, self.min_std, _ = self.sampling_settings(init_std, min_std)
        dim = self._center.numel()
        self._plan_shape = (1 + self.n_keep, planning_horizon, *self._action_shape)
        self._flat_plan = (1 + self.n_keep, planning_horizon, dim)

    def population(self, iteration: int) -> int:
        """Sequences sampled at ``iteration``: ``max(2 top_k, num_candidates / population_decay ** iteration)``."""
        return _population(self.num_candidates, self.top_k, self.population_decay, iteration)

    @property
    def imagined_steps(self) -> int:
        sampled = sum(self.population(i) for i in range(self.optim_steps))
        extra = self.n_keep * self.optim_steps + (1 if self.add_mean else 0)
        return (sampled + extra) * self.planning_horizon + self.policy_samples * self.planning_horizon

    def _warm_start(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """``(mean [*B, H, dim], elites [*B, n_keep, H, dim] or None, valid [*B])``: the previous call's shifted
        mean and kept elites where the tensordict carries them and no episode starts."""
        batch, dim = tensordict.batch_size, self._center.numel()
        fresh = self._center.expand(*batch, self.planning_horizon, dim).clone()
        previous = tensordict.get(self.plan_key, None) if self.warm_start else None
        if previous is None:
            return fresh, None, torch.zeros(batch, dtype=torch.bool, device=fresh.device)
        previous = previous.reshape(*batch, *self._flat_plan).to(fresh.dtype)
        starts = episode_start_mask(tensordict)
        valid = torch.ones(batch, dtype=torch.bool, device=fresh.device) if starts is None else ~starts
        mean = torch.where(valid[..., None, None], previous[..., 0, :, :], fresh)
        return mean, previous[..., 1:, :, :], valid

    def fallback(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """The previous call's shifted mean, executed; the next warm start holds it shifted on (its kept elites too)."""
        batch = tensordict.batch_size
        mean = self._warm_start(tensordict)[0]
        center = self._center.to(mean.dtype)
        mean = torch.where(torch.isfinite(mean), mean, center.expand_as(mean))
        action = self.clamp(mean[..., 0, :]).reshape(*batch, *self._action_shape)
        shifted = torch.cat([mean[..., 1:, :], center.expand(*batch, 1, center.numel())], -2)
        plan = shifted.unsqueeze(-3).expand(*batch, 1 + self.n_keep, *shifted.shape[-2:])
        return action, plan.reshape(*batch, *self._plan_shape)

    def plan_mean(self, plan: torch.Tensor, batch: tuple[int, ...]) -> torch.Tensor:
        return plan.reshape(*batch, *self._flat_plan)[..., 0, :, :]  # the mean, without the kept elites

    def _sample(self, mean: torch.Tensor, std: torch.Tensor, count: int) -> torch.Tensor:
        batch, horizon, dim = mean.shape[:-2], mean.shape[-2], mean.shape[-1]
        noise = colored_noise(self.noise_beta, *batch, count, dim, horizon, device=mean.device).transpose(-1, -2)
        return self.feasible(mean.unsqueeze(-3) + std.unsqueeze(-3) * noise)

    @torch.no_grad()
    def plan(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        batch = tensordict.batch_size
        k, keep = self.top_k, self.n_keep
        mean, carried, valid = self._warm_start(tensordict)
        std = torch.full_like(mean, self.init_std)
        start = self.start_state(tensordict, self.num_candidates)
        proposed = self.policy_candidates(start)
        best = mean.clone()
        best_return = torch.full(batch, -torch.inf, device=mean.device)
        kept = None
        for i in range(self.optim_steps):
            candidates = self.with_policy_candidates(self._sample(mean, std, self.population(i)), proposed)
            extra = []
            if i == 0 and keep:
                if carried is None:
                    extra.append(self._sample(mean, std, keep))
                else:
                    # The previous call's elites, one step on; a fresh sample stands in where no episode continues.
                    shifted = self.feasible(
                        torch.cat([carried[..., 1:, :], self._sample(mean, std, keep)[..., -1:, :]], -2)
                    )
                    extra.append(torch.where(valid[..., None, None, None], shifted, self._sample(mean, std, keep)))
            elif kept is not None:
                extra.append(kept)
            if self.add_mean and i == self.optim_steps - 1:
                extra.append(self.feasible(mean.unsqueeze(-3)))
            candidates = torch.cat([candidates, *extra], -3)
            returns = rankable(self.evaluate(self._start(start, candidates.shape[-3]), self.as_actions(candidates)))
            top = returns.topk(k, dim=-1)
            elites = candidates.gather(-3, top.indices[..., None, None].expand(*batch, k, *candidates.shape[-2:]))
            kept = elites[..., :keep, :, :] if keep else None
            improved = top.values[..., 0] > best_return
            best = torch.where(improved[..., None, None], elites[..., 0, :, :], best)
            best_return = torch.where(improved, top.values[..., 0], best_return)
            mean = self.momentum * mean + (1.0 - self.momentum) * elites.mean(-3)
            std = (self.momentum * std + (1.0 - self.momentum) * elites.std(-3, unbiased=False)).clamp_min(self.min_std)
        executed = best if self.return_best else mean
        action = executed[..., 0, :].reshape(*batch, *self._action_shape)
        shift = lambda x: torch.cat([x[..., 1:, :], self._center.expand(*x.shape[:-2], 1, x.shape[-1])], -2)  # noqa: E731
        parts = [shift(mean).unsqueeze(-3)] + ([shift(kept)] if keep else [])
        return action, torch.cat(parts, -3).reshape(*batch, *self._plan_shape)

    def _start(self, start: TensorDictBase, count: int) -> TensorDictBase:
        """The start state expanded (a view) to this iteration's ``count`` candidates."""
        return start[..., :1].expand(*start.batch_size[:-1], count)
