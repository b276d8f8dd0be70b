"""The sampling-planner layer: candidates, elites, iterations, momentum and the population budget, once.

CEM, iCEM, MPPI and random shooting are each an update rule on :class:`SamplingPlanner`'s loop: per
iteration, draw candidates around the current distribution (:meth:`SamplingPlanner.draw`), add the policy
prior's proposals and any others the rule keeps (:meth:`SamplingPlanner.extra_candidates`), score them with the
objective, take the ``top_k`` elites, and refit the distribution to them (:meth:`SamplingPlanner.refit`). The
best sequence seen in any iteration is tracked (executed with ``return_best``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase

from rssm_mpc.planners.base import PlannerBase
from rssm_mpc.planners.objective import rankable
from rssm_mpc.planners.options import check_positive_int


@dataclass
class Search:
    """One planning call's search state (continuous actions): the sampling Gaussian, the last elites, the best
    sequence seen and its return, and what a rule's warm start carries beyond the mean (``carried``)."""

    mean: torch.Tensor
    std: torch.Tensor
    best: torch.Tensor
    best_return: torch.Tensor
    elites: torch.Tensor | None = None
    carried: Any = None


class SamplingPlanner(PlannerBase):
    """A planner that samples candidate sequences, ranks them by the objective and refits what it samples from.

    Continuous actions: a per-step diagonal Gaussian (mean warm-started from the previous plan, std
    ``init_std`` at each call). Discrete (``OneHot`` / ``Categorical``): a per-step categorical (uniform at an
    episode start), refitted to the elites' weighted action frequencies (:meth:`elite_weights`), blended with
    ``momentum`` and floored at ``min_prob``. A subclass sets :attr:`defaults` and overrides the hooks
    (:meth:`population`, :meth:`draw`, :meth:`extra_candidates`, :meth:`refit`, :meth:`elite_weights`).

    Args:
        env: a batch-unlocked torchrl env to imagine in.
        planning_horizon: length of each candidate sequence.
        optim_steps: iterations per call (config: ``iterations``).
        num_candidates: sequences sampled per iteration (the first iteration's population).
        top_k: elites per iteration (``1 <= top_k <= num_candidates``; default 10% of ``num_candidates``).
        momentum: weight of the previous distribution in each refit, in ``[0, 1)``.
        init_std, min_std: continuous actions: the std at each call's start and its floor (defaults 1, 0.01).
        min_prob: discrete actions: each action's probability floor after a refit (default ``0.1 / n``).
        return_best: execute the best sequence seen in any iteration (else the final mean's, or the most
            likely first action).
        options: the shared options (:class:`~rssm_mpc.planners.options.PlannerOptions`).
    """

    #: The settings' defaults where an argument is not given (``None``): ``optim_steps`` and ``num_candidates``
    #: absent here are required; ``init_std`` and ``min_std`` absent take the action space's (1 and 0.01).
    defaults: ClassVar[dict[str, Any]] = {"momentum": 0.1, "return_best": False}
    sweepable = ("num_candidates", "top_k", "iterations", "momentum", "init_std", "min_std", "return_best",
                 "warm_start")  # fmt: skip

    def __init__(self, env, planning_horizon: int, optim_steps: int | None = None, num_candidates: int | None = None,
                 top_k: int | None = None, *, momentum: float | None = None, init_std: float | None = None,
                 min_std: float | None = None, min_prob: float | None = None, return_best: bool | None = None,
                 **options):  # fmt: skip
        name = type(self).__name__
        given = {"optim_steps": optim_steps, "num_candidates": num_candidates, "momentum": momentum,
                 "return_best": return_best, "init_std": init_std, "min_std": min_std}  # fmt: skip
        for setting, value in given.items():
            if value is None and setting in self.defaults:
                given[setting] = self.defaults[setting]
            elif value is None and setting in ("optim_steps", "num_candidates"):
                raise TypeError(f"{name}: missing the setting {setting}")
        optim_steps, num_candidates, momentum = given["optim_steps"], given["num_candidates"], given["momentum"]
        top_k = self.default_top_k(num_candidates) if top_k is None else top_k
        check_positive_int(name, optim_steps=optim_steps, num_candidates=num_candidates, top_k=top_k)
        if top_k > num_candidates:
            raise ValueError(f"{name}: top_k={top_k} elites cannot exceed num_candidates={num_candidates}")
        if not (isinstance(momentum, (int, float)) and 0.0 <= momentum < 1.0):
            raise ValueError(f"{name}: momentum must be in [0, 1), got {momentum!r}")
        self.optim_steps, self.num_candidates, self.top_k = optim_steps, num_candidates, top_k  # the hooks read them
        if options.get("policy_samples", 0) is None:  # auto: the rule's choice, 0 without a prior
            options["policy_samples"] = self.auto_policy_samples() if options.get("policy_module") is not None else 0
        super().__init__(env, planning_horizon, **options)
        self.momentum, self.return_best = momentum, bool(given["return_best"])
        stds = given["init_std"], given["min_std"]
        self.init_std, self.min_std, self.min_prob = self.sampling_settings(*stds, min_prob)
        samples = self.policy_samples
        if samples and samples >= self.population(optim_steps - 1):
            raise ValueError(
                f"{name}: policy_samples={samples} must be below the last iteration's population "
                f"({self.population(optim_steps - 1)})"
            )

    def auto_policy_samples(self) -> int:
        """``policy_samples=None`` with a policy prior: how many candidates the prior proposes (a rule may choose)."""
        return 0

    @staticmethod
    def default_top_k(num_candidates) -> int | None:
        """``top_k`` when unset: 10% of ``num_candidates`` (at least 1)."""
        return max(1, round(0.1 * num_candidates)) if isinstance(num_candidates, int) else None

    # ------------------------------------------------------------ the rule's hooks
    def population(self, iteration: int) -> int:
        """Sequences drawn at ``iteration`` (the policy prior's proposals among them)."""
        return self.num_candidates

    def extra_count(self, iteration: int) -> int:
        """Sequences :meth:`extra_candidates` adds at ``iteration``."""
        return 0

    def draw(self, search: Search, count: int) -> torch.Tensor:
        """``count`` feasible sequences ``[*batch, count, H, dim]`` around the search's Gaussian."""
        mean, std = search.mean, search.std
        noise = torch.randn(*mean.shape[:-2], count, *mean.shape[-2:], device=mean.device, dtype=mean.dtype)
        return self.feasible(mean.unsqueeze(-3) + std.unsqueeze(-3) * noise)

    def extra_candidates(self, search: Search, iteration: int) -> list[torch.Tensor]:
        """Sequences ranked beside the drawn ones at ``iteration`` (iCEM's kept elites and mean)."""
        return []

    def refit(self, search: Search, elite_returns: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The new ``(mean, std)`` from ``search.elites`` ``[*batch, K, H, dim]`` and their returns ``[*batch, K]``:
        CEM's, the elites' mean (with momentum) and biased std (floored; finite for ``top_k=1``)."""
        elites = search.elites
        std = elites.std(-3, unbiased=False).clamp_min(self.min_std)
        return self.momentum * search.mean + (1.0 - self.momentum) * elites.mean(-3), std

    def elite_weights(self, returns: torch.Tensor, threshold: torch.Tensor) -> torch.Tensor:
        """Discrete actions: each candidate's weight in the refit, from its return and the ``top_k``-th best
        (candidates tied with it are elites too: discrete returns tie often)."""
        return (returns >= threshold).to(returns.dtype)

    def start_search(self, tensordict: TensorDictBase) -> Search:
        """The call's initial search state: the warm-start mean, ``init_std``, no best yet."""
        mean = self.initial_plan(tensordict)  # [*B, H, dim]
        best_return = torch.full(tensordict.batch_size, -torch.inf, device=mean.device)
        return Search(mean=mean, std=torch.full_like(mean, self.init_std), best=mean.clone(), best_return=best_return)

    def next_warm_start(self, search: Search) -> torch.Tensor:
        """What the next call warm-starts from: the final mean, shifted."""
        return self.shifted(search.mean)

    def score(self, start: TensorDictBase, candidates: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The candidates to rank and their rankable returns (a refining variant, CEM + gradient, overrides it)."""
        return candidates, rankable(self.evaluate(start, self.space.as_actions(candidates)))

    @property
    def imagined_steps(self) -> int:
        drawn = sum(self.population(i) + self.extra_count(i) for i in range(self.optim_steps))
        return (drawn + self.policy_samples) * self.planning_horizon  # the prior's own rollout included

    # ------------------------------------------------------------ the loop
    @torch.no_grad()
    def plan(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        if self.discrete:
            return self._plan_discrete(tensordict)
        batch, k = tensordict.batch_size, self.top_k
        search = self.start_search(tensordict)
        start = self.start_state(tensordict, self.num_candidates)
        proposed = self.policy_candidates(start)
        for i in range(self.optim_steps):
            candidates = self.with_policy_candidates(self.draw(search, self.population(i)), proposed)
            extra = self.extra_candidates(search, i)
            if extra:
                candidates = torch.cat([candidates, *extra], -3)
            count = candidates.shape[-3]
            starts = start if count == self.num_candidates else start[..., :1].expand(*batch, count)
            candidates, returns = self.score(starts, candidates)
            top = returns.topk(k, dim=-1)
            search.elites = candidates.gather(
                -3, top.indices[..., None, None].expand(*batch, k, *candidates.shape[-2:])
            )
            if self.return_best:  # only what is executed is tracked: no work in the loop otherwise
                improved = top.values[..., 0] > search.best_return
                search.best = torch.where(improved[..., None, None], search.elites[..., 0, :, :], search.best)
                search.best_return = torch.where(improved, top.values[..., 0], search.best_return)
            search.mean, search.std = self.refit(search, top.values)
        executed = search.best if self.return_best else search.mean
        return executed[..., 0, :].reshape(*batch, *self.space.shape), self.next_warm_start(search)

    def _plan_discrete(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        batch, n, k = tensordict.batch_size, self.num_candidates, self.top_k
        probs = self.initial_plan(tensordict)  # [*B, H, n]
        start = self.start_state(tensordict, n)
        best_first = probs[..., 0, :].argmax(-1)
        best_return = torch.full(batch, -torch.inf, device=probs.device)
        for _ in range(self.optim_steps):
            index = self.sample_discrete(probs, n)  # [*B, N, H]
            returns = rankable(self.evaluate(start, self.space.discrete_actions(index)))
            top = returns.topk(k, dim=-1)
            if self.return_best:
                first = index[..., 0].gather(-1, top.indices[..., :1])[..., 0]
                improved = top.values[..., 0] > best_return
                best_first, best_return = (
                    torch.where(improved, first, best_first),
                    torch.maximum(top.values[..., 0], best_return),
                )
            weights = self.elite_weights(returns, top.values[..., -1:]).to(probs.dtype)  # [*B, N]
            probs = self.refit_categorical(probs, index, weights)
        first = best_first if self.return_best else probs[..., 0, :].argmax(-1)
        return self.space.discrete_actions(first), self.shifted(probs)

    # ------------------------------------------------------------ helpers
    def policy_candidates(self, start: TensorDictBase) -> torch.Tensor | None:
        """``[*batch, policy_samples, H, dim]`` sequences the policy prior proposes from ``start`` (``[*batch, N]``,
        the expanded start state), by rolling it out in the env; ``None`` without a prior."""
        n = self.policy_samples
        if n == 0:
            return None
        first = start[..., :n].clone()
        rollout = self.env.rollout(
            max_steps=self.planning_horizon,
            policy=self.policy_module,
            auto_reset=False,
            tensordict=first,
            break_when_any_done=False,
        )
        actions = rollout.get(self.action_key)  # [*batch, n, H, *action_shape]
        return self.feasible(actions.reshape(*actions.shape[: start.ndim + 1], -1).to(self.space.center.dtype))

    def with_policy_candidates(self, candidates: torch.Tensor, proposed: torch.Tensor | None) -> torch.Tensor:
        """``candidates [*batch, N, H, dim]`` with their last ``policy_samples`` replaced by the prior's proposals."""
        if proposed is None:
            return candidates
        n = proposed.shape[-3]
        return torch.cat([candidates[..., : candidates.shape[-3] - n, :, :], proposed], -3)

    # ------------------------------------------------------------ helpers
    def sampling_settings(
        self, init_std: float | None = None, min_std: float | None = None, min_prob: float | None = None
    ) -> tuple[float | None, float | None, float | None]:
        """Check the sampling settings against the action space; returns them with defaults filled in.

        Continuous actions take ``init_std`` (default 1) and ``min_std`` (default 0.01); discrete ones
        ``min_prob`` (default ``0.1 / n``, below ``1 / n``). A setting of the other kind is an error, not ignored.
        """
        name, spec = type(self).__name__, self.action_spec
        if self.discrete:
            for setting, value in (("init_std", init_std), ("min_std", min_std)):
                if value is not None:
                    raise ValueError(
                        f"{name}: {setting}={value!r} applies to continuous actions; this env's actions are discrete "
                        f"({type(spec).__name__}, {spec.space.n} choices): leave it unset, or set min_prob"
                    )
            choices = int(spec.space.n)
            min_prob = 0.1 / choices if min_prob is None else min_prob
            if not 0.0 <= min_prob < 1.0 / choices:
                raise ValueError(
                    f"{name}: min_prob must be in [0, 1/{choices}) for {choices} actions, got {min_prob!r}"
                )
            return None, None, min_prob
        if min_prob is not None:
            raise ValueError(
                f"{name}: min_prob={min_prob!r} applies to discrete actions; this env's actions are continuous: "
                "leave it unset, or set min_std"
            )
        init_std = 1.0 if init_std is None else init_std
        min_std = 0.01 if min_std is None else min_std
        if not init_std > 0 or not min_std >= 0:
            raise ValueError(f"{name}: init_std must be > 0 and min_std >= 0, got {init_std!r}, {min_std!r}")
        return init_std, min_std, None

    def refit_categorical(self, probs: torch.Tensor, index: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """Per-step probabilities ``[*batch, H, n]`` refitted to the drawn ``index [*batch, N, H]`` weighted by
        ``weights [*batch, N]`` (normalised here), blended with ``probs`` by ``momentum`` and floored at
        ``min_prob`` by a uniform mix (the distribution never collapses for good)."""
        choices = self.space.center.numel()
        one_hot = torch.nn.functional.one_hot(index, choices).to(probs.dtype)  # [*B, N, H, n]
        frequencies = (weights[..., None, None] * one_hot).sum(-3) / weights.sum(-1)[..., None, None]
        probs = self.momentum * probs + (1.0 - self.momentum) * frequencies
        return probs * (1.0 - choices * self.min_prob) + self.min_prob

    def sample_discrete(self, probs: torch.Tensor, candidates: int) -> torch.Tensor:
        """Inverse-CDF draws ``[*batch, N, H]`` of action indices from per-step probabilities ``[*batch, H, n]``."""
        u = torch.rand(*probs.shape[:-2], candidates, probs.shape[-2], 1, device=probs.device)
        return (probs.cumsum(-1).unsqueeze(-3) < u).sum(-1).clamp_(max=probs.shape[-1] - 1)
