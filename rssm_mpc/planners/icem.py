"""The improved Cross-Entropy Method (iCEM, Pinneri et al. 2020): more return per imagined step."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from rssm_mpc.planners.base import episode_start_mask
from rssm_mpc.planners.noise import colored_noise
from rssm_mpc.planners.sampling import SamplingPlanner, Search


def _population(num_candidates: int, top_k: int, decay: float, iteration: int) -> int:
    return max(2 * top_k, int(num_candidates / decay**iteration))


class ICEMPlanner(SamplingPlanner):
    """iCEM: CEM with colored noise, a shrinking population, elites carried over, the best sequence executed.

    Per planning call, ``optim_steps`` iterations; iteration ``i`` samples
    ``max(2 top_k, num_candidates / population_decay ** i)`` sequences of colored noise (power spectrum
    ``1 / f ** noise_beta`` along the horizon: smooth, correlated actions) around the current mean, clamped to
    the bounds, and adds to them: at the first iteration the previous call's kept elites shifted by one step
    (warm start), at later ones the kept elites of the previous iteration, and at the last one the mean
    itself. The mean and std are refitted to the ``top_k`` elites with ``momentum`` (the std floored at
    ``min_std``, reset to ``init_std`` at every call); the first action of the best sequence seen in any
    iteration is executed (``return_best``, as the paper does; otherwise the mean's).

    Continuous actions only. The warm start (``plan_key``) holds the shifted mean and the shifted kept elites:
    ``[1 + n_keep, H, *action_shape]``.

    Args:
        env: a batch-unlocked torchrl env to imagine in.
        planning_horizon, optim_steps, num_candidates, top_k, momentum, init_std, min_std, return_best: the
            sampling settings (:class:`~rssm_mpc.planners.sampling.SamplingPlanner`; defaults 3 iterations,
            64 candidates, momentum 0.1, ``return_best=True``).
        noise_beta: colored-noise exponent (0 white; 2-3 for slow tasks, 0.25 for fast-changing actions).
        population_decay: the population shrinks by this factor per iteration (``>= 1``).
        keep_elites: share of ``top_k`` carried to the next iteration and, shifted, to the next call.
        add_mean: add the mean as a candidate at the last iteration.
        options: the shared options (:class:`~rssm_mpc.planners.options.PlannerOptions`); ``policy_samples``
            ``None``: :attr:`AUTO_POLICY_SAMPLES`, or fewer where the last iteration's population would keep
            fewer than ``top_k`` samples of its own (0 without a ``policy_module``).

    Examples:
        >>> from torchrl.envs import PendulumEnv
        >>> env = PendulumEnv()
        >>> planner = ICEMPlanner(env, planning_horizon=5, optim_steps=3, num_candidates=32, top_k=4)
        >>> planner(env.reset(env.gen_params(batch_size=[2])))["action"].shape
        torch.Size([2, 1])
    """

    supports_discrete = False
    fixed = ("min_prob",)  # discrete actions only
    defaults = {"optim_steps": 3, "num_candidates": 64, "momentum": 0.1, "return_best": True}
    sweepable = (*SamplingPlanner.sweepable, "noise_beta", "population_decay", "keep_elites", "add_mean",
                 "policy_samples")  # fmt: skip
    #: Proposals of the policy prior per call with ``policy_samples=None``: on the default Pendulum model, 32 of
    #: the 90 + 72 + 57 candidates scored better than 4 and 16 (docs/planners.md).
    AUTO_POLICY_SAMPLES = 32

    def __init__(self, *args, noise_beta: float = 2.0, population_decay: float = 1.25, keep_elites: float = 0.3,
                 add_mean: bool = True, **settings):  # fmt: skip
        for name, value, low, high in (("noise_beta", noise_beta, 0.0, 10.0), ("keep_elites", keep_elites, 0.0, 1.0)):
            if not (isinstance(value, (int, float)) and low <= value <= high):
                raise ValueError(f"ICEMPlanner: {name} must be in [{low}, {high}], got {value!r}")
        if not (isinstance(population_decay, (int, float)) and population_decay >= 1.0):
            raise ValueError(f"ICEMPlanner: population_decay must be >= 1, got {population_decay!r}")
        self.noise_beta, self.population_decay, self.keep_elites = noise_beta, population_decay, keep_elites
        self.add_mean = add_mean
        super().__init__(*args, **settings)
        self._plan_shape = (1 + self.n_keep, self.planning_horizon, *self.space.shape)
        self._flat_plan = (1 + self.n_keep, self.planning_horizon, self.space.center.numel())

    @property
    def n_keep(self) -> int:
        """Elites kept for the next iteration and, shifted, for the next call: ``round(keep_elites * top_k)``."""
        return int(round(self.keep_elites * self.top_k))

    def auto_policy_samples(self) -> int:
        """Up to :attr:`AUTO_POLICY_SAMPLES`, leaving ``top_k`` drawn in the last iteration."""
        return min(self.AUTO_POLICY_SAMPLES, self.population(self.optim_steps - 1) - self.top_k)

    def population(self, iteration: int) -> int:
        """Sequences sampled at ``iteration``: ``max(2 top_k, num_candidates / population_decay ** iteration)``."""
        return _population(self.num_candidates, self.top_k, self.population_decay, iteration)

    def extra_count(self, iteration: int) -> int:
        return self.n_keep + (1 if self.add_mean and iteration == self.optim_steps - 1 else 0)

    def draw(self, search: Search, count: int) -> torch.Tensor:
        mean, std = search.mean, search.std
        batch, horizon, dim = mean.shape[:-2], mean.shape[-2], mean.shape[-1]
        noise = colored_noise(self.noise_beta, *batch, count, dim, horizon, device=mean.device).transpose(-1, -2)
        return self.feasible(mean.unsqueeze(-3) + std.unsqueeze(-3) * noise)

    def extra_candidates(self, search: Search, iteration: int) -> list[torch.Tensor]:
        extra, keep = [], self.n_keep
        if iteration == 0 and keep:
            carried, valid = search.carried
            if carried is None:
                extra.append(self.draw(search, keep))
            else:
                # The previous call's elites, one step on; a fresh sample stands in where no episode continues.
                shifted = self.feasible(torch.cat([carried[..., 1:, :], self.draw(search, keep)[..., -1:, :]], -2))
                extra.append(torch.where(valid[..., None, None, None], shifted, self.draw(search, keep)))
        elif keep and search.elites is not None:
            extra.append(search.elites[..., :keep, :, :])
        if self.add_mean and iteration == self.optim_steps - 1:
            extra.append(self.feasible(search.mean.unsqueeze(-3)))
        return extra

    def refit(self, search: Search, elite_returns: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        m, elites = self.momentum, search.elites
        std = (m * search.std + (1.0 - m) * elites.std(-3, unbiased=False)).clamp_min(self.min_std)
        return m * search.mean + (1.0 - m) * elites.mean(-3), std

    def _warm_start(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """``(mean [*B, H, dim], elites [*B, n_keep, H, dim] or None, valid [*B])``: the previous call's shifted
        mean and kept elites where the tensordict carries them and no episode starts."""
        batch, dim = tensordict.batch_size, self.space.center.numel()
        fresh = self.space.center.expand(*batch, self.planning_horizon, dim).clone()
        previous = tensordict.get(self.plan_key, None) if self.warm_start else None
        if previous is None:
            return fresh, None, torch.zeros(batch, dtype=torch.bool, device=fresh.device)
        previous = previous.reshape(*batch, *self._flat_plan).to(fresh.dtype)
        starts = episode_start_mask(tensordict)
        valid = torch.ones(batch, dtype=torch.bool, device=fresh.device) if starts is None else ~starts
        mean = torch.where(valid[..., None, None], previous[..., 0, :, :], fresh)
        return mean, previous[..., 1:, :, :], valid

    def start_search(self, tensordict: TensorDictBase) -> Search:
        mean, carried, valid = self._warm_start(tensordict)
        best_return = torch.full(tensordict.batch_size, -torch.inf, device=mean.device)
        return Search(mean=mean, std=torch.full_like(mean, self.init_std), best=mean.clone(), best_return=best_return,
                      carried=(carried, valid))  # fmt: skip

    def next_warm_start(self, search: Search) -> torch.Tensor:
        """The shifted mean and the shifted kept elites."""
        batch = search.mean.shape[:-2]
        shift = lambda x: torch.cat([x[..., 1:, :], self.space.center.expand(*x.shape[:-2], 1, x.shape[-1])], -2)  # noqa: E731
        parts = [shift(search.mean).unsqueeze(-3)] + (
            [shift(search.elites[..., : self.n_keep, :, :])] if self.n_keep else []
        )
        return torch.cat(parts, -3).reshape(*batch, *self._plan_shape)

    def fallback(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """The previous call's shifted mean, executed; the next warm start holds it shifted on (its kept elites too)."""
        batch = tensordict.batch_size
        mean = self._warm_start(tensordict)[0]
        center = self.space.center.to(mean.dtype)
        mean = torch.where(torch.isfinite(mean), mean, center.expand_as(mean))
        action = self.space.clamp(mean[..., 0, :]).reshape(*batch, *self.space.shape)
        shifted = torch.cat([mean[..., 1:, :], center.expand(*batch, 1, center.numel())], -2)
        plan = shifted.unsqueeze(-3).expand(*batch, 1 + self.n_keep, *shifted.shape[-2:])
        return action, plan.reshape(*batch, *self._plan_shape)

    def plan_mean(self, plan: torch.Tensor, batch: tuple[int, ...]) -> torch.Tensor:
        return plan.reshape(*batch, *self._flat_plan)[..., 0, :, :]  # the mean, without the kept elites
