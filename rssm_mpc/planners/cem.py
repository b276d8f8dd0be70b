"""Cross-Entropy-Method planner for any batch-unlocked torchrl env."""

from __future__ import annotations

from typing import Callable

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.modules.planners import MPCPlannerBase
from torchrl.modules.planners.common import _mask_post_done_reward, _planning_done_keys

from rssm_mpc import keys

#: Where the planner leaves its shifted plan for the next control step (warm start).
PLAN_KEY = "cem_plan"


class ActionSequence:
    """A policy that replays ``actions[..., k, :]`` at its k-th call (for ``env.rollout``)."""

    def __init__(self, actions: torch.Tensor, action_key: NestedKey = keys.ACTION, action_ndim: int = 1):
        self.actions = actions
        self.action_key = action_key
        self.time_dim = actions.ndim - action_ndim - 1  # actions: [*batch, H, *action_shape]
        self.step = 0

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.step >= self.actions.shape[self.time_dim]:
            raise ValueError("ActionSequence: the action sequence is shorter than the rollout")
        tensordict.set(self.action_key, self.actions.select(self.time_dim, self.step))
        self.step += 1
        return tensordict


def episode_start_mask(tensordict: TensorDictBase) -> torch.Tensor | None:
    """``[*batch]`` bool, True where an episode starts; ``None`` if the tensordict cannot tell.

    Reads ``is_init`` (torchrl's ``InitTracker``) or ``step_count == 0``
    (``StepCounter``, which :func:`rssm_mpc.data.make_env` adds).
    """
    flag = tensordict.get("is_init", None)
    if flag is None:
        count = tensordict.get(keys.STEP_COUNT, None)
        if count is None:
            return None
        flag = count == 0
    return flag.reshape(tensordict.batch_size)


class CEMPlanner(MPCPlannerBase):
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
    rollouts should carry it), momentum,
    clamping to the action bounds, a discount, a minimum std, an optional
    terminal value, ``top_k=1``, and a fast path: when ``env`` has a batched
    ``imagine(tensordict, actions, states)`` method (see
    :meth:`rssm_mpc.envs.ImaginationEnv.imagine`: a ``[*B, H]`` tensordict
    shaped like ``env.rollout``'s output, with the ``"next"`` state entries
    when ``states`` is true) it is called instead of ``env.rollout``. Returns that are NaN or infinite never rank as elites.
    No iteration copies the input tensordict: only the start state is
    expanded (a view) to the candidates.

    Args:
        env: a batch-unlocked torchrl env to imagine in (a model-based env or
            any stateless env).
        planning_horizon: length of each candidate sequence.
        optim_steps: CEM iterations.
        num_candidates: sequences sampled per iteration.
        top_k: elites refitted per iteration (``1 <= top_k <= num_candidates``).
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

    Examples:
        >>> from torchrl.envs import PendulumEnv
        >>> env = PendulumEnv()  # stateless and batch-unlocked
        >>> planner = CEMPlanner(env, planning_horizon=5, optim_steps=3, num_candidates=20, top_k=4)
        >>> td = env.reset(env.gen_params(batch_size=[3]))
        >>> planner(td)["action"].shape
        torch.Size([3, 1])
    """

    def __init__(
        self,
        env,
        planning_horizon: int,
        optim_steps: int,
        num_candidates: int,
        top_k: int,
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
    ):
        for name, value in (
            ("planning_horizon", planning_horizon),
            ("optim_steps", optim_steps),
            ("num_candidates", num_candidates),
            ("top_k", top_k),
        ):
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"CEMPlanner: {name} must be a positive integer, got {value!r}")
        if top_k > num_candidates:
            raise ValueError(f"CEMPlanner: top_k={top_k} elites cannot exceed num_candidates={num_candidates}")
        if not 0.0 <= momentum < 1.0:
            raise ValueError(f"CEMPlanner: momentum must be in [0, 1), got {momentum!r}")
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"CEMPlanner: gamma must be in (0, 1], got {gamma!r}")
        super().__init__(env=env, action_key=action_key)
        spec = self.action_spec
        self.discrete = spec.domain == "discrete"
        if self.discrete:
            if not isinstance(spec, (OneHot, Categorical)) or (isinstance(spec, Categorical) and spec.shape.numel() > 1):
                raise ValueError(
                    f"CEMPlanner: discrete actions must be one OneHot or Categorical choice; got {type(spec).__name__} "
                    f"of shape {tuple(spec.shape)}"
                )
            for name, value in (("init_std", init_std), ("min_std", min_std)):
                if value is not None:
                    raise ValueError(
                        f"CEMPlanner: {name} applies to continuous actions; this env's actions are discrete "
                        f"({type(spec).__name__}, {spec.space.n} choices): leave it unset, or set min_prob"
                    )
            choices = int(spec.space.n)
            min_prob = 0.1 / choices if min_prob is None else min_prob
            if not 0.0 <= min_prob < 1.0 / choices:
                raise ValueError(f"CEMPlanner: min_prob must be in [0, 1/{choices}) for {choices} actions, got {min_prob!r}")
        else:
            if spec.domain != "continuous":
                raise ValueError(f"CEMPlanner: unsupported action spec {type(spec).__name__} (domain {spec.domain!r})")
            if min_prob is not None:
                raise ValueError(
                    "CEMPlanner: min_prob applies to discrete actions; this env's actions are continuous: "
                    "leave it unset, or set min_std"
                )
            init_std = 1.0 if init_std is None else init_std
            min_std = 0.01 if min_std is None else min_std
            if init_std <= 0 or min_std < 0:
                raise ValueError(f"CEMPlanner: init_std must be > 0 and min_std >= 0, got {init_std!r}, {min_std!r}")
        self.planning_horizon = planning_horizon
        self.optim_steps = optim_steps
        self.num_candidates = num_candidates
        self.top_k = top_k
        self.reward_key = reward_key
        self.action_key = action_key
        self.gamma = gamma
        self.momentum = momentum
        self.init_std = init_std
        self.min_std = min_std
        self.min_prob = min_prob
        self.warm_start = warm_start
        self.value_module = value_module
        self.value_key = value_key
        self.plan_key = plan_key
        self.return_best = return_best
        self.use_fast_path = use_fast_path and callable(getattr(env, "imagine", None))
        self._next_plan_key = (keys.NEXT, plan_key) if isinstance(plan_key, str) else (keys.NEXT, *plan_key)
        if warm_start:
            self.out_keys = [*self.out_keys, self._next_plan_key]
        self._done_keys = _planning_done_keys(env)

        self._action_shape = tuple(spec.shape)
        if isinstance(spec, Bounded):
            low, high = spec.space.low.reshape(-1), spec.space.high.reshape(-1)
        else:
            low = high = None
        self.register_buffer("_low", low if low is not None else torch.empty(0), persistent=False)
        self.register_buffer("_high", high if high is not None else torch.empty(0), persistent=False)
        if self.discrete:
            # The plan's "centre" of a discrete step: the uniform distribution over its choices.
            center = torch.full((int(spec.space.n),), 1.0 / int(spec.space.n))
        elif low is not None:
            center = (low + high) / 2
        else:
            center = torch.zeros(int(torch.tensor(self._action_shape).prod()))
        self.register_buffer("_center", center, persistent=False)
        #: What the plan (and its warm start) holds per step: the Gaussian's mean, or the categorical's probabilities.
        self._plan_shape = (planning_horizon, center.numel()) if self.discrete else (planning_horizon, *self._action_shape)
        self.register_buffer(
            "_discounts",
            gamma ** torch.arange(planning_horizon, dtype=torch.float32),
            persistent=False,
        )
        self._state_keys = None
        # MPCPlannerBase moved the module to the env's device before these buffers existed.
        self.to(env.device)

    def primer(self) -> TensorDictPrimer:
        """A transform declaring the warm-start entry in an env's specs (zeros at reset).

        torchrl's rollouts and collectors carry only entries the env's specs
        declare: ``TransformedEnv(env, planner.primer())`` lets the planner,
        used as the policy itself, warm-start from its previous plan.
        """
        return TensorDictPrimer(Composite({self.plan_key: Unbounded(self._plan_shape)}), default_value=0.0)

    # ----------------------------------------------------------------- API
    def planning(self, tensordict: TensorDictBase) -> torch.Tensor:
        return self.plan(tensordict)[0]

    def forward(self, tensordict: TensorDictBase, tensordict_out: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if "params" in kwargs or "vmap" in kwargs:
            raise ValueError("CEMPlanner does not support functional calls")
        action, next_plan = self.plan(tensordict)
        tensordict_out = tensordict if tensordict_out is None else tensordict_out
        tensordict_out.set(self.action_key, self.action_spec.project(action))
        if self.warm_start:
            tensordict_out.set(self._next_plan_key, next_plan)
        return tensordict_out

    @torch.no_grad()
    def plan(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """One MPC planning step.

        Returns:
            ``(action [*batch, *action_shape], next_plan [*batch, H, ...])``:
            the action to execute and the plan shifted by one step (the warm
            start of the next call: Gaussian means ``[*batch, H,
            *action_shape]``, or probabilities ``[*batch, H, n]`` for discrete
            actions).
        """
        if self.discrete:
            return self._plan_discrete(tensordict)
        batch = tensordict.batch_size
        n, horizon, k = self.num_candidates, self.planning_horizon, self.top_k
        dim = self._center.numel()
        mean = self._initial_mean(tensordict, batch)  # [*B, H, dim]
        std = torch.full_like(mean, self.init_std)
        start = self._start_state(tensordict).unsqueeze(-1).expand(*batch, n)
        bounded = self._low.numel() > 0
        for _ in range(self.optim_steps):
            noise = torch.randn(*batch, n, horizon, dim, device=mean.device, dtype=mean.dtype)
            candidates = mean.unsqueeze(-3) + std.unsqueeze(-3) * noise
            if bounded:
                candidates = torch.maximum(torch.minimum(candidates, self._high), self._low)
            returns = self.evaluate(start, candidates.reshape(*batch, n, horizon, *self._action_shape))
            # A NaN or infinite return (a diverged rollout) never ranks.
            returns = torch.where(torch.isfinite(returns), returns, torch.full_like(returns, -torch.inf))
            top = returns.topk(k, dim=-1).indices  # [*B, K]
            elites = candidates.gather(-3, top[..., None, None].expand(*batch, k, horizon, dim))
            new_mean = elites.mean(-3)
            # Biased std: finite for a single elite (top_k=1).
            new_std = elites.std(-3, unbiased=False).clamp_min(self.min_std)
            mean = self.momentum * mean + (1.0 - self.momentum) * new_mean
            std = new_std
        plan = elites[..., 0, :, :] if self.return_best else mean
        action = plan[..., 0, :].reshape(*batch, *self._action_shape)
        next_plan = torch.cat([mean[..., 1:, :], self._center.expand(*batch, 1, dim)], -2)
        return action, next_plan.reshape(*batch, horizon, *self._action_shape)

    def _plan_discrete(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        batch = tensordict.batch_size
        n, horizon, k = self.num_candidates, self.planning_horizon, self.top_k
        choices = self._center.numel()
        probs = self._initial_mean(tensordict, batch)  # [*B, H, n]
        start = self._start_state(tensordict).unsqueeze(-1).expand(*batch, n)
        for _ in range(self.optim_steps):
            # Inverse-CDF draws: one uniform number per step of each candidate.
            u = torch.rand(*batch, n, horizon, 1, device=probs.device)
            index = (probs.cumsum(-1).unsqueeze(-3) < u).sum(-1).clamp_(max=choices - 1)  # [*B, N, H]
            returns = self.evaluate(start, self._discrete_actions(index))
            returns = torch.where(torch.isfinite(returns), returns, torch.full_like(returns, -torch.inf))
            # Discrete returns tie often (in CartPole every sequence that survives the horizon earns the same):
            # the elites are all candidates at least as good as the K-th best, the textbook CEM's quantile
            # threshold, so the refit counts which actions keep more futures alive instead of an arbitrary
            # K of the tied ones.
            threshold = returns.topk(k, dim=-1).values[..., -1:]  # [*B, 1]
            weights = (returns >= threshold).to(probs.dtype)  # [*B, N]
            one_hot = torch.nn.functional.one_hot(index, choices).to(probs.dtype)  # [*B, N, H, n]
            frequencies = (weights[..., None, None] * one_hot).sum(-3) / weights.sum(-1)[..., None, None]
            probs = self.momentum * probs + (1.0 - self.momentum) * frequencies
            # A uniform mix floors every probability at min_prob: the distribution never collapses for good.
            probs = probs * (1.0 - choices * self.min_prob) + self.min_prob
        if self.return_best:
            first = index.gather(-2, returns.argmax(-1)[..., None, None].expand(*batch, 1, horizon))[..., 0, 0]
        else:
            first = probs[..., 0, :].argmax(-1)
        action = self._discrete_actions(first)
        next_plan = torch.cat([probs[..., 1:, :], self._center.expand(*batch, 1, choices)], -2)
        return action, next_plan

    def _discrete_actions(self, index: torch.Tensor) -> torch.Tensor:
        """Action indices ``[...]`` in the action spec's own form (a one-hot, or the index)."""
        spec = self.action_spec
        if isinstance(spec, OneHot):
            return torch.nn.functional.one_hot(index, self._center.numel()).to(spec.dtype)
        return index.reshape(*index.shape, *spec.shape).to(spec.dtype)

    def evaluate(self, start: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
        """Discounted imagined return ``[*batch, N]`` of ``actions [*batch, N, H, *action_shape]`` from ``start``."""
        if self.use_fast_path:
            rollout = self.env.imagine(start, actions, states=self.value_module is not None)
        else:
            rollout = self.env.rollout(
                max_steps=self.planning_horizon,
                policy=ActionSequence(actions, self.action_key, action_ndim=len(self._action_shape)),
                auto_reset=False,
                tensordict=start.clone(),
                break_when_any_done=False,
            )
        time_dim = rollout.ndim - 1
        rewards = rollout.get(self.reward_key).reshape(*rollout.shape, -1).sum(-1)  # [*batch, N, H]
        logit_key = (keys.NEXT, keys.TERMINATION_LOGIT)
        present = set(rollout.keys(True))
        done_keys = [key for key in self._done_keys if key in present]
        if logit_key in present:
            # A world model's termination probabilities: weight each reward by the chance the episode is
            # still running when it is earned (a hard mask would call a 40% risk safe, and a 60% one fatal).
            survival = torch.cumprod(1.0 - torch.sigmoid(rollout.get(logit_key).reshape(rewards.shape)), dim=-1)
            reached = torch.cat([torch.ones_like(survival[..., :1]), survival[..., :-1]], -1)
            rewards, alive = rewards * reached, survival[..., -1]
        elif done_keys:
            rewards = _mask_post_done_reward(rollout, self.reward_key, done_keys, time_dim=time_dim)
            rewards = rewards.reshape(*rollout.shape, -1).sum(-1)
            alive = (~torch.stack([rollout.get(key).reshape(*rollout.shape, -1).any(-1) for key in done_keys]).any(0).any(-1))
            alive = alive.to(rewards.dtype)
        else:
            alive = None
        returns = (rewards * self._discounts).sum(-1)
        if self.value_module is not None:
            final = rollout[..., -1].get(keys.NEXT)
            value = self.value_module(final).get(self.value_key).reshape(returns.shape)
            if alive is not None:
                value = value * alive
            returns = returns + self.gamma**self.planning_horizon * value
        return returns

    # ------------------------------------------------------------- helpers
    def _initial_mean(self, tensordict: TensorDictBase, batch: torch.Size) -> torch.Tensor:
        """The plan to start from: the shifted previous one (warm start), or the centre at an episode start."""
        dim = self._center.numel()
        fresh = self._center.expand(*batch, self.planning_horizon, dim).clone()
        if not self.warm_start:
            return fresh
        previous = tensordict.get(self.plan_key, None)
        if previous is None:
            return fresh
        previous = previous.reshape(*batch, self.planning_horizon, dim).to(fresh.dtype)
        if self.discrete:
            # A zero-filled entry (a primer's default) is no distribution: start afresh there.
            previous = torch.where(previous.sum(-1, keepdim=True) > 0.5, previous, fresh)
        starts = episode_start_mask(tensordict)
        if starts is None:
            return previous.clone()
        return torch.where(starts[..., None, None], fresh, previous)

    def _start_state(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The entries the env needs to step from (its state and observation specs), not a copy of everything."""
        if self._state_keys is None:
            spec_keys = set(self.env.full_state_spec.keys(True, True)) | set(self.env.observation_spec.keys(True, True))
            self._state_keys = sorted(spec_keys, key=str)
        return tensordict.select(*self._state_keys, strict=False)
