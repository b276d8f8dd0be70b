"""Model predictive path integral control (MPPI), as TD-MPC2 plans: return-weighted elites, std clamped."""

from __future__ import annotations

import torch

from rssm_mpc.planners.sampling import SamplingPlanner, Search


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


class MPPIPlanner(SamplingPlanner):
    """MPPI over the ``top_k`` best of ``num_candidates`` Gaussian samples, ``optim_steps`` times per call.

    Each iteration samples around the mean (warm-started from the previous plan, shifted), keeps the
    ``top_k`` best sequences and refits the mean and std to them weighted by ``exp(temperature * (R - max R))``
    (the maximum is subtracted, so large returns never overflow; torchrl's ``MPPIPlanner`` does not, and
    re-initialises every call), the std clamped to ``[min_std, max_std]``. The first action of the final mean
    is executed. TD-MPC2's settings: 512 samples, 64 elites, 6 iterations, 24 from a policy prior, temperature
    0.5, std in ``[0.05, 2]``.

    Discrete actions (``OneHot`` / ``Categorical`` specs): the same rule on per-step categorical
    distributions: the elites are every candidate at least as good as the ``top_k``-th best, weighted by
    ``exp(temperature (R - max R))``; each step's new distribution is the weighted frequency of the elites'
    actions, floored at ``min_prob``; the most likely first action is executed. ``init_std``, ``min_std`` and
    ``max_std`` apply to continuous actions only.

    Args:
        env: a batch-unlocked torchrl env to imagine in.
        planning_horizon, optim_steps, num_candidates, top_k, momentum, min_prob, return_best: the sampling
            settings (:class:`~rssm_mpc.planners.sampling.SamplingPlanner`; defaults 6 iterations, 512
            candidates, momentum 0).
        temperature: the weights' inverse temperature (larger: closer to the best elite alone).
        init_std: the std at each call's start (default ``max_std``).
        min_std, max_std: the std's range after each refit (action units; defaults 0.05 and 2, TD-MPC2's).
        options: the shared options (:class:`~rssm_mpc.planners.options.PlannerOptions`).

    Examples:
        >>> from torchrl.envs import PendulumEnv
        >>> env = PendulumEnv()
        >>> planner = MPPIPlanner(env, planning_horizon=5, optim_steps=3, num_candidates=32, top_k=8)
        >>> planner(env.reset(env.gen_params(batch_size=[2])))["action"].shape
        torch.Size([2, 1])
    """

    defaults = {"optim_steps": 6, "num_candidates": 512, "momentum": 0.0, "return_best": False}
    sweepable = (*SamplingPlanner.sweepable, "temperature", "max_std", "policy_samples")

    def __init__(self, env, *args, temperature: float = 0.5, max_std: float | None = None, **settings):
        if not (isinstance(temperature, (int, float)) and temperature > 0):
            raise ValueError(f"MPPIPlanner: temperature must be > 0, got {temperature!r}")
        if getattr(env, "action_spec", None) is not None and env.action_spec.domain == "discrete":
            if max_std is not None:
                raise ValueError(
                    f"MPPIPlanner: max_std={max_std!r} applies to continuous actions; this env's actions are "
                    "discrete: leave it unset, or set min_prob"
                )
        else:  # TD-MPC2's range, the std starting at its top
            max_std = 2.0 if max_std is None else max_std
            min_std = 0.05 if settings.get("min_std") is None else settings["min_std"]
            if not (0.0 <= min_std <= max_std) or max_std <= 0:
                raise ValueError(
                    f"MPPIPlanner: need 0 <= min_std <= max_std and max_std > 0, got {min_std!r}, {max_std!r}"
                )
            init_std = max_std if settings.get("init_std") is None else settings["init_std"]
            settings.update(min_std=min_std, init_std=init_std)
        self.temperature, self.max_std = temperature, max_std
        super().__init__(env, *args, **settings)

    def refit(self, search: Search, elite_returns: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        elites = search.elites
        weights = mppi_weights(elite_returns, self.temperature)[..., None, None]  # [*B, K, 1, 1]
        new_mean = (weights * elites).sum(-3)
        std = (weights * (elites - new_mean.unsqueeze(-3)) ** 2).sum(-3).sqrt().clamp(self.min_std, self.max_std)
        return self.momentum * search.mean + (1.0 - self.momentum) * new_mean, std

    def elite_weights(self, returns: torch.Tensor, threshold: torch.Tensor) -> torch.Tensor:
        elite_returns = torch.where(returns >= threshold, returns, torch.full_like(returns, -torch.inf))
        return mppi_weights(elite_returns, self.temperature)
