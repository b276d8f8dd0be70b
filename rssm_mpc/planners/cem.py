"""Cross-Entropy-Method planner for any batch-unlocked torchrl env."""

from __future__ import annotations

from typing import Callable

import torch
from tensordict import NestedKey, TensorDictBase

from rssm_mpc import keys
from rssm_mpc.planners.base import PLAN_KEY, PlannerBase, check_positive_int
from rssm_mpc.planners.objective import rankable


class CEMPlanner(PlannerBase):
    """Cross-Entropy Method MPC planner: a drop-in for torchrl's ``CEMPlanner``.

    Each call samples ``num_candidates`` action sequences of length
    ``planning_horizon`` per batch element, scores them by their discounted
    imagined return, refits the sampling distribution to the ``top_k`` best
    (with momentum and a floor), ``optim_steps`` times, and returns the first
    action of the final distribution's centre (or of the best sequence).

    The action spec chooses the distribution. Continuous (``Bounded`` /
    ``Unbounded``): a diagonal Gaussian per step, refitted to the elites' mean
    and std (floored at ``min_std``), returning the mean. Discrete
    (``OneHot`` or ``Categorical``): a categorical per step, initialised
    uniform, refitted to the elites' action frequencies (each probability
    floored at ``min_prob``), returning its most likely action; candidates
    tied with the ``top_k``-th best are elites too.

    Rewards after a predicted ``done`` (a failure in imagination) do not
    count. When the rollout also carries a world model's
    ``("next", "termination_logit")``, as :class:`~rssm_mpc.envs.ImaginationEnv`'s
    fast path does, each reward is weighted by the predicted probability that
    the episode is still running when it is earned.

    Beyond torchrl's planner it has warm starts (the previous plan shifted by
    one step, written to ``("next", plan_key)`` so it follows each batch
    element and restarts with its episode; add :meth:`primer` to an env whose
    rollouts should carry it; see :class:`~rssm_mpc.planners.PlannerBase`), momentum,
    clamping to the action bounds, a discount, a minimum std, an optional
    terminal value, ``top_k=1``, and a fast path: when ``env`` has a batched
    ``imagine(tensordict, actions, states)`` method (see
    :meth:`rssm_mpc.envs.ImaginationEnv.imagine`: a ``[*B, H]`` tensordict
    shaped like ``env.rollout``'s output, with the ``"next"`` state entries
    when ``states`` is true) it is called instead of ``env.rollout``.
    Returns that are NaN or infinite never rank as elites.
    No iteration copies the input tensordict: only the start state is
    expanded (a view) to the candidates.

    Args:
        env: a batch-unlocked torchrl env to imagine in (a model-based env or
            any stateless env).
        planning_horizon: length of each candidate sequence.
        optim_steps: CEM iterations.
        num_candidates: sequences sampled per iteration.
        top_k: elites refitted per iteration (``1 <= top_k <= num_candidates``; default 10% of them).
        reward_key: reward entry of the imagined rollout.
        action_key: action entry written by the planner.
        gamma: discount of imagined rewards.
        momentum: weight of the previous mean in each refit.
        init_std: initial std (action units; continuous actions only, default 1).
        min_std: lower bound of the std after each refit (continuous actions
            only, default 0.01).
        min_prob: lower bound of each action's probability after each refit,
            kept by mixing the refit with the uniform distribution (discrete
            actions only, default ``0.1 / n`` for ``n`` actions; must be below
            ``1 / n``).
        warm_start: start from the shifted previous plan.
        value_module: optional terminal value: called on the last imagined
            ``"next"`` tensordict ``[*batch, N]``, it must write ``value_key``
            (``[*batch, N, 1]``); added with weight ``gamma ** horizon`` to
            candidates not done by then.
        value_key: entry written by ``value_module``.
        plan_key: where the shifted plan is stored for the next call.
        return_best: return the first action of the best sequence seen in the
            last iteration instead of the final mean.
        use_fast_path: call ``env.imagine`` when the env has it.
        policy_module, policy_samples: a policy prior proposing that many of the candidates of every iteration
            (continuous actions; see :class:`~rssm_mpc.planners.PlannerBase`).

    Examples:
        >>> from torchrl.envs import PendulumEnv
        >>> env = PendulumEnv()  # stateless and batch-unlocked
        >>> planner = CEMPlanner(env, planning_horizon=5, optim_steps=3, num_candidates=20, top_k=4)
        >>> td = env.reset(env.gen_params(batch_size=[3]))
        >>> planner(td)["action"].shape
        torch.Size([3, 1])
    """

    config_aliases = {**PlannerBase.config_aliases, "iterations": "optim_steps"}

    def __init__(
        self,
        env,
        planning_horizon: int,
        optim_steps: int,
        num_candidates: int,
        top_k: int | None = None,
        reward_key: NestedKey = (keys.NEXT, keys.REWARD),
        action_key: NestedKey = keys.ACTION,
        *,
        gamma: float = 0.99,
        momentum: float = 0.1,
        init_std: float | None = None,
        min_std: float | None = None,
        min_prob: float | None = None,
        warm_start: bool = True,
        value_module: Callable[[TensorDictBase], TensorDictBase] | None = None,
        value_key: NestedKey = keys.VALUE,
        plan_key: NestedKey = PLAN_KEY,
        return_best: bool = False,
        use_fast_path: bool = True,
        policy_module: Callable[[TensorDictBase], TensorDictBase] | None = None,
        policy_samples: int = 0,
        uncertainty=None,
        constraint=None,
    ):
        top_k = max(1, round(0.1 * num_candidates)) if top_k is None and isinstance(num_candidates, int) else top_k
        check_positive_int("CEMPlanner", optim_steps=optim_steps, num_candidates=num_candidates, top_k=top_k)
        if top_k > num_candidates:
            raise ValueError(f"CEMPlanner: top_k={top_k} elites cannot exceed num_candidates={num_candidates}")
        if not 0.0 <= momentum < 1.0:
            raise ValueError(f"CEMPlanner: momentum must be in [0, 1), got {momentum!r}")
        super().__init__(
            env, planning_horizon, reward_key, action_key, gamma=gamma, warm_start=warm_start,
            value_module=value_module, value_key=value_key, plan_key=plan_key, use_fast_path=use_fast_path,
            policy_module=policy_module, policy_samples=policy_samples, uncertainty=uncertainty, constraint=constraint,
        )  # fmt: skip
        self.optim_steps = optim_steps
        self.num_candidates = num_candidates
        self.top_k = top_k
        self.momentum = momentum
        self.return_best = return_best
        self.init_std, self.min_std, self.min_prob = self.sampling_settings(init_std, min_std, min_prob)

    @property
    def imagined_steps(self) -> int:
        prior = self.policy_samples * self.planning_horizon  # the prior's own rollout
        return self.num_candidates * self.planning_horizon * self.optim_steps + prior

    def score(self, start: TensorDictBase, candidates: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The candidates to rank and their (rankable) returns: the hook a refining variant overrides."""
        return candidates, rankable(self.evaluate(start, self.as_actions(candidates)))

    @torch.no_grad()
    def plan(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        if self.discrete:
            return self._plan_discrete(tensordict)
        batch = tensordict.batch_size
        n, horizon, k = self.num_candidates, self.planning_horizon, self.top_k
        dim = self._center.numel()
        mean = self.initial_plan(tensordict)  # [*B, H, dim]
        std = torch.full_like(mean, self.init_std)
        start = self.start_state(tensordict, n)
        proposed = self.policy_candidates(start)
        for _ in range(self.optim_steps):
            noise = torch.randn(*batch, n, horizon, dim, device=mean.device, dtype=mean.dtype)
            candidates = self.feasible(mean.unsqueeze(-3) + std.unsqueeze(-3) * noise)
            candidates, returns = self.score(start, self.with_policy_candidates(candidates, proposed))
            top = returns.topk(k, dim=-1).indices  # [*B, K]
            elites = candidates.gather(-3, top[..., None, None].expand(*batch, k, horizon, dim))
            new_mean = elites.mean(-3)
            # Biased std: finite for a single elite (top_k=1).
            new_std = elites.std(-3, unbiased=False).clamp_min(self.min_std)
            mean = self.momentum * mean + (1.0 - self.momentum) * new_mean
            std = new_std
        plan = elites[..., 0, :, :] if self.return_best else mean
        action = plan[..., 0, :].reshape(*batch, *self._action_shape)
        return action, self.shifted(mean)

    def _plan_discrete(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        batch = tensordict.batch_size
        n, horizon, k = self.num_candidates, self.planning_horizon, self.top_k
        probs = self.initial_plan(tensordict)  # [*B, H, n]
        start = self.start_state(tensordict, n)
        for _ in range(self.optim_steps):
            index = self.sample_discrete(probs, n)  # [*B, N, H]
            returns = rankable(self.evaluate(start, self.discrete_actions(index)))
            # Discrete returns tie often (in CartPole every sequence that survives the horizon earns the same):
            # the elites are all candidates at least as good as the K-th best, the textbook CEM's quantile
            # threshold, so the refit counts which actions keep more futures alive instead of an arbitrary
            # K of the tied ones.
            threshold = returns.topk(k, dim=-1).values[..., -1:]  # [*B, 1]
            probs = self.refit_categorical(probs, index, (returns >= threshold).to(probs.dtype))
        if self.return_best:
            first = index.gather(-2, returns.argmax(-1)[..., None, None].expand(*batch, 1, horizon))[..., 0, 0]
        else:
            first = probs[..., 0, :].argmax(-1)
        return self.discrete_actions(first), self.shifted(probs)
