"""What every planner of this package shares: the objective, warm starts, bounds, the action space.

A planner is then its update rule: subclass :class:`PlannerBase`, implement
:meth:`PlannerBase.plan`, and add ``configs/planner/<name>.yaml`` whose
``_target_`` names the class. Planners know torchrl's env interface and,
for their fast path, one documented protocol (an env method
``imagine(tensordict, actions, states) -> [*B, H] rollout``, see
:meth:`rssm_mpc.envs.ImaginationEnv.imagine`); never a world model's class.
"""

from __future__ import annotations

import warnings
from abc import abstractmethod
from typing import Callable, ClassVar

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.modules.planners import MPCPlannerBase
from torchrl.modules.planners.common import _planning_done_keys

from rssm_mpc import keys
from rssm_mpc.planners.objective import Constraint, Uncertainty, imagined_return

#: Where a planner leaves its shifted plan for the next control step (warm start).
PLAN_KEY = "cem_plan"


def check_positive_int(owner: str, **values) -> None:
    """Raise a ``ValueError`` naming ``owner`` and the setting unless every value is a positive integer."""
    for name, value in values.items():
        if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
            raise ValueError(f"{owner}: {name} must be a positive integer, got {value!r}")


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


class PlannerBase(MPCPlannerBase):
    """Base of the MPC planners: a torchrl ``MPCPlannerBase`` with the shared machinery.

    What it provides to a subclass:

    * the objective, :meth:`evaluate`: the discounted imagined return of
      candidate action sequences (termination weighting, terminal value), on
      the env's fast path ``imagine`` when it has one and ``env.rollout``
      otherwise; differentiable when gradients are on;
    * warm starts: :meth:`initial_plan` (the previous plan, shifted, read from
      ``plan_key``; the fresh plan at an episode start), :meth:`shifted` (the
      next call's warm start), written to ``("next", plan_key)`` by
      :meth:`forward`, and :meth:`primer` for envs whose rollouts should
      carry it;
    * the action space from the spec: :attr:`discrete`, the bounds
      (:meth:`clamp`), the plan's centre, :meth:`discrete_actions`;
    * a numerical guard: where a planning call saw no finite imagined return
      (a diverged or NaN model) or produced a non-finite action, the previous
      plan's action is executed instead (the centre of the action space at an
      episode start), the call is counted in :attr:`fallbacks` and a warning
      is issued once. A planner never returns a non-finite action.

    The interface the MPC agent relies on: :attr:`action_key`,
    :attr:`plan_key`, :attr:`warm_start`, :attr:`planning_horizon`,
    :meth:`primer`, :meth:`forward`, :attr:`imagined_steps` (imagined model
    steps per planning call, the compute a planner spends).

    Subclasses implement :meth:`plan` and declare
    :attr:`supports_discrete`; :attr:`config_aliases` maps the names of
    their ``configs/planner/*.yaml`` settings that differ from the
    constructor's arguments.

    Args:
        env: a batch-unlocked torchrl env to imagine in.
        planning_horizon: length of each candidate sequence.
        reward_key, action_key: the imagined rollout's reward entry and the action entry written.
        gamma: discount of imagined rewards.
        warm_start: start from the shifted previous plan.
        value_module: optional terminal value: called on the last imagined
            ``"next"`` tensordict ``[*batch, N]``, it must write ``value_key``
            (``[*batch, N, 1]``); added with weight ``gamma ** horizon`` to
            candidates not done by then.
        value_key: entry written by ``value_module``.
        plan_key: where the shifted plan is stored for the next call.
        use_fast_path: call ``env.imagine`` when the env has it.
        policy_module: a policy prior (TD-MPC2): a module that reads the env's state entries and writes
            ``action_key``, rolled out in the env to propose ``policy_samples`` of a sampling planner's
            candidates (for example the terminal value's actor,
            :meth:`~rssm_mpc.models.LatentActorCritic.policy_module` with ``deterministic=False``).
        policy_samples: candidates from ``policy_module`` per planning call (0: none; the planner then draws
            exactly what it draws without a prior).
        uncertainty: uncertainty-aware planning (:class:`~rssm_mpc.planners.objective.Uncertainty`, or a
            mapping of its fields): a penalised return ``r - lambda u``, a MOReL halt, an ensemble's
            propagation. Needs an env whose ``imagine`` gives the signal (an
            :class:`~rssm_mpc.envs.ImaginationEnv` over a learned model; ``disagreement`` and
            ``mutual_information`` need an ensemble). ``None``: the plain return.
        constraint: a safety limit on the predicted observations
            (:class:`~rssm_mpc.planners.objective.Constraint`, or a mapping of its fields): candidates are
            scored feasibility first (or penalised by their cost). Needs an env whose ``imagine`` predicts
            observations (an :class:`~rssm_mpc.envs.ImaginationEnv` over one of our models). ``None``: none.
    """

    #: Whether the planner plans over discrete (``OneHot`` / ``Categorical``) action specs.
    supports_discrete: ClassVar[bool] = True
    #: Config setting name -> constructor argument, where they differ.
    config_aliases: ClassVar[dict[str, str]] = {"horizon": "planning_horizon"}

    def __init__(
        self,
        env,
        planning_horizon: int,
        reward_key: NestedKey = (keys.NEXT, keys.REWARD),
        action_key: NestedKey = keys.ACTION,
        *,
        gamma: float = 0.99,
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
        name = type(self).__name__
        check_positive_int(name, planning_horizon=planning_horizon)
        if not isinstance(policy_samples, int) or isinstance(policy_samples, bool) or policy_samples < 0:
            raise ValueError(f"{name}: policy_samples must be a non-negative integer, got {policy_samples!r}")
        if policy_samples > 0 and policy_module is None:
            raise ValueError(f"{name}: policy_samples={policy_samples} needs a policy_module (the policy prior)")
        if not (isinstance(gamma, (int, float)) and not isinstance(gamma, bool) and 0.0 < gamma <= 1.0):
            raise ValueError(f"{name}: gamma must be in (0, 1], got {gamma!r}")
        super().__init__(env=env, action_key=action_key)
        spec = self.action_spec
        self.discrete = spec.domain == "discrete"
        if self.discrete and policy_samples:
            raise ValueError(f"{name}: a policy prior proposes continuous actions; this env's actions are discrete")
        if self.discrete:
            if not type(self).supports_discrete:
                raise ValueError(
                    f"{name} plans over continuous actions only; this env's actions are discrete "
                    f"({type(spec).__name__}): use a planner that supports them (cem, random_shooting, mppi)"
                )
            if not isinstance(spec, (OneHot, Categorical)) or (
                isinstance(spec, Categorical) and spec.shape.numel() > 1
            ):
                raise ValueError(
                    f"{name}: discrete actions must be one OneHot or Categorical choice; got {type(spec).__name__} "
                    f"of shape {tuple(spec.shape)}"
                )
        elif spec.domain != "continuous":
            raise ValueError(f"{name}: unsupported action spec {type(spec).__name__} (domain {spec.domain!r})")
        self.planning_horizon = planning_horizon
        self.reward_key = reward_key
        self.action_key = action_key
        self.gamma = gamma
        self.warm_start = warm_start
        self.value_module = value_module
        self.value_key = value_key
        self.plan_key = plan_key
        self.use_fast_path = use_fast_path and callable(getattr(env, "imagine", None))
        self.policy_module = policy_module
        self.policy_samples = policy_samples if policy_module is not None else 0
        self._next_plan_key = (keys.NEXT, plan_key) if isinstance(plan_key, str) else (keys.NEXT, *plan_key)
        if warm_start:
            self.out_keys = [*self.out_keys, self._next_plan_key]
        self._done_keys = _planning_done_keys(env)
        self.uncertainty, self._halt_threshold = _uncertainty_settings(name, env, uncertainty, self.use_fast_path)
        try:
            self.constraint = Constraint.of(constraint)
        except ValueError as err:
            raise ValueError(f"{name}: {err}") from None
        if self.constraint is not None and self.constraint.action_change is not None and self.discrete:
            raise ValueError(f"{name}: constraint.action_change limits continuous actions; this env's are discrete")
        if (self.constraint is not None and self.constraint.limits_observations
                and not (self.use_fast_path and getattr(env, "predicts_observations", False))):  # fmt: skip
            raise ValueError(
                f"{name}: constraint limits the predicted observations; this env's imagination does not predict "
                "them (an ImaginationEnv over one of rssm_mpc's models does)"
            )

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
        self._plan_shape = (
            (planning_horizon, center.numel()) if self.discrete else (planning_horizon, *self._action_shape)
        )
        self.register_buffer(
            "_discounts", gamma ** torch.arange(planning_horizon, dtype=torch.float32), persistent=False
        )
        self._state_keys = None
        #: The executed action before this call's (``[*batch, dim]``), read from ``previous_action`` under an
        #: action-change limit; ``None`` otherwise.
        self._previous_action: torch.Tensor | None = None
        #: Planning calls (per batch element) that fell back to the previous plan: no finite imagined return,
        #: or a non-finite action.
        self.fallbacks = 0
        self._finite_seen: torch.Tensor | None = None
        self._warned = False
        # MPCPlannerBase moved the module to the env's device before these buffers existed.
        self.to(env.device)

    # ------------------------------------------------------------ interface
    @property
    @abstractmethod
    def imagined_steps(self) -> int:
        """Imagined model steps per planning call and batch element (the planner's compute)."""

    @abstractmethod
    def plan(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """One MPC planning step.

        Returns:
            ``(action [*batch, *action_shape], next_plan [*batch, H, ...])``:
            the action to execute and the plan shifted by one step (the warm
            start of the next call: Gaussian means ``[*batch, H,
            *action_shape]``, or probabilities ``[*batch, H, n]`` for
            discrete actions).
        """

    def primer(self) -> TensorDictPrimer:
        """A transform declaring the warm-start entry in an env's specs (zeros at reset).

        torchrl's rollouts and collectors carry only entries the env's specs
        declare: ``TransformedEnv(env, planner.primer())`` lets the planner,
        used as the policy itself, warm-start from its previous plan.
        """
        return TensorDictPrimer(Composite({self.plan_key: Unbounded(self._plan_shape)}), default_value=0.0)

    def planning(self, tensordict: TensorDictBase) -> torch.Tensor:
        return self.guarded_plan(tensordict)[0]

    def fallback(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``(action, next_plan)`` of the guard: the previous plan's first action and the plan shifted on
        (the centre of the action space where there is none; non-finite entries replaced by the centre).
        A planner whose warm start holds more than the plan overrides it."""
        batch = tensordict.batch_size
        previous = self.initial_plan(tensordict)
        previous = torch.where(torch.isfinite(previous), previous, self._center.to(previous.dtype).expand_as(previous))
        if self.discrete:
            action = self.discrete_actions(previous[..., 0, :].argmax(-1))
        else:
            action = self.clamp(previous[..., 0, :]).reshape(*batch, *self._action_shape)
        return action, self.shifted(previous)

    def guarded_plan(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`plan`, with the previous plan executed where the call saw no finite return or gave a
        non-finite action (counted in :attr:`fallbacks`)."""
        self._finite_seen = None
        try:
            action, next_plan = self.plan(tensordict)
            finite_seen = self._finite_seen
        finally:
            self._finite_seen = None
        batch = tensordict.batch_size
        bad = ~torch.isfinite(action.detach().reshape(*batch, -1)).all(-1) if action.is_floating_point() else None
        if finite_seen is not None:
            bad = ~finite_seen if bad is None else bad | ~finite_seen
        if bad is None or not bool(bad.any()):  # one host sync per planning call
            return action, next_plan
        fallback, shifted = self.fallback(tensordict)
        mask = bad.reshape(*batch, *([1] * (action.ndim - len(batch))))
        action = torch.where(mask, fallback.to(action.dtype), action)
        shifted = shifted.to(next_plan.dtype)
        next_plan = torch.where(bad.reshape(*batch, *([1] * (next_plan.ndim - len(batch)))), shifted, next_plan)
        count = int(bad.sum())
        self.fallbacks += count
        if not self._warned:
            self._warned = True
            warnings.warn(
                f"{type(self).__name__}: {count} of {bad.numel()} planning calls saw no finite imagined return or "
                "gave a non-finite action; executing the previous plan there (counted in planner.fallbacks). "
                "The model or the value may have diverged",
                RuntimeWarning,
                stacklevel=2,
            )
        return action, next_plan

    def forward(
        self, tensordict: TensorDictBase, tensordict_out: TensorDictBase | None = None, **kwargs
    ) -> TensorDictBase:
        if "params" in kwargs or "vmap" in kwargs:
            raise ValueError(f"{type(self).__name__} does not support functional calls")
        limit = self.constraint if self.constraint is not None and self.constraint.action_change else None
        previous = tensordict.get(keys.PREVIOUS_ACTION, None) if limit is not None else None
        if previous is not None:
            self._previous_action = previous.reshape(*tensordict.batch_size, -1)
        try:
            action, next_plan = self.guarded_plan(tensordict)
        finally:
            self._previous_action = None
        if previous is not None:  # the returned action keeps to the change limit whatever the search found
            action = limit.limit_change(action, previous.reshape(action.shape))
        tensordict_out = tensordict if tensordict_out is None else tensordict_out
        tensordict_out.set(self.action_key, self.action_spec.project(action))
        if self.warm_start:
            tensordict_out.set(self._next_plan_key, next_plan)
        return tensordict_out

    # ------------------------------------------------------------ objective
    def evaluate(self, start: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
        """Discounted imagined return ``[*batch, N]`` of ``actions [*batch, N, H, *action_shape]`` from ``start``."""
        if self.use_fast_path:
            extra = {}
            if self.uncertainty.needs_signal:
                extra["confidence"] = (self.uncertainty.signal,)
            if self.constraint is not None and self.constraint.limits_observations:
                extra["observations"] = True
            rollout = self.env.imagine(start, actions, states=self.value_module is not None, **extra)
        else:
            rollout = self.env.rollout(
                max_steps=actions.shape[start.ndim],
                policy=ActionSequence(actions, self.action_key, action_ndim=len(self._action_shape)),
                auto_reset=False,
                tensordict=start.clone(),
                break_when_any_done=False,
            )
        returns = imagined_return(
            rollout, self.gamma, self.reward_key, self._done_keys, self.value_module, self.value_key, self._discounts,
            self.uncertainty, self._halt_threshold,
        )
        finite = torch.isfinite(returns.detach()).any(-1)
        self._finite_seen = finite if self._finite_seen is None else self._finite_seen | finite
        if self.constraint is not None:
            constraint = self.constraint
            cost = returns.new_zeros(returns.shape)
            if constraint.limits_observations:
                observations = rollout.get((keys.NEXT, keys.OBSERVATION))
                cost = cost + constraint.excess(observations).sum(-1)  # summed over the horizon
            if constraint.action_change is not None:
                flat = actions.reshape(*returns.shape, actions.shape[returns.ndim], -1)  # [*batch, N, H, dim]
                previous = self._previous_action
                if previous is not None:
                    previous = previous.reshape(*returns.shape[:-1], 1, -1)
                cost = cost + constraint.change_excess(flat, previous).sum(-1)
            returns = constraint.ranked(returns, cost)
        return returns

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
        return self.feasible(actions.reshape(*actions.shape[: start.ndim + 1], -1).to(self._center.dtype))

    def with_policy_candidates(self, candidates: torch.Tensor, proposed: torch.Tensor | None) -> torch.Tensor:
        """``candidates [*batch, N, H, dim]`` with their last ``policy_samples`` replaced by the prior's proposals."""
        if proposed is None:
            return candidates
        n = proposed.shape[-3]
        return torch.cat([candidates[..., : candidates.shape[-3] - n, :, :], proposed], -3)

    # ------------------------------------------------------------ helpers
    def initial_plan(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``[*batch, H, dim]``: the shifted previous plan (warm start), or the centre at an episode start."""
        batch = tensordict.batch_size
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

    def plan_mean(self, plan: torch.Tensor, batch: tuple[int, ...]) -> torch.Tensor:
        """``[*batch, H, dim]``: the action sequence a warm-start entry ``plan`` (``("next", plan_key)``) holds
        (for a Gaussian planner its mean; a planner whose warm start holds more overrides it)."""
        return plan.reshape(*batch, self.planning_horizon, -1)

    def shifted(self, plan: torch.Tensor) -> torch.Tensor:
        """The next call's warm start: ``plan [*batch, H, dim]`` shifted by one step, the centre appended."""
        batch, dim = plan.shape[:-2], plan.shape[-1]
        shifted = torch.cat([plan[..., 1:, :], self._center.expand(*batch, 1, dim)], -2)
        return shifted if self.discrete else shifted.reshape(*batch, self.planning_horizon, *self._action_shape)

    def start_state(self, tensordict: TensorDictBase, candidates: int) -> TensorDictBase:
        """The entries the env steps from (its state and observation specs), expanded (a view) to ``candidates``."""
        if self._state_keys is None:
            spec_keys = set(self.env.full_state_spec.keys(True, True)) | set(self.env.observation_spec.keys(True, True))
            self._state_keys = sorted(spec_keys, key=str)
        start = tensordict.select(*self._state_keys, strict=False)
        return start.unsqueeze(-1).expand(*tensordict.batch_size, candidates)

    def sampling_settings(
        self, init_std: float | None = None, min_std: float | None = None, min_prob: float | None = None
    ) -> tuple[float | None, float | None, float | None]:
        """Check a sampling planner's settings against the action space; returns them with defaults filled in.

        Continuous actions take ``init_std`` (default 1) and ``min_std``
        (default 0.01); discrete ones ``min_prob`` (default ``0.1 / n``, below
        ``1 / n``). A setting of the other kind is an error, not ignored.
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

    def clamp(self, candidates: torch.Tensor) -> torch.Tensor:
        """Continuous candidates ``[..., dim]`` inside the action bounds (unchanged when unbounded)."""
        if self._low.numel() == 0:
            return candidates
        return torch.maximum(torch.minimum(candidates, self._high), self._low)

    def feasible(self, candidates: torch.Tensor) -> torch.Tensor:
        """Continuous candidate sequences ``[*batch, N, H, dim]`` inside the action bounds and, under an
        action-change limit, moved step by step to within ``action_change`` of the step before (the first step
        of the previously executed action, when known): every sample a planner draws is then feasible."""
        candidates = self.clamp(candidates)
        constraint = self.constraint
        if constraint is None or constraint.action_change is None:
            return candidates
        previous = self._previous_action
        if previous is not None:
            previous = previous.reshape(*candidates.shape[:-3], 1, candidates.shape[-1])
        return constraint.limit_sequence(candidates, previous)

    def as_actions(self, candidates: torch.Tensor) -> torch.Tensor:
        """Flat continuous candidates ``[..., H, dim]`` in the action spec's shape ``[..., H, *action_shape]``."""
        return candidates.reshape(*candidates.shape[:-1], *self._action_shape)

    def discrete_actions(self, index: torch.Tensor) -> torch.Tensor:
        """Action indices ``[...]`` in the action spec's own form (a one-hot, or the index)."""
        spec = self.action_spec
        if isinstance(spec, OneHot):
            return torch.nn.functional.one_hot(index, self._center.numel()).to(spec.dtype)
        return index.reshape(*index.shape, *spec.shape).to(spec.dtype)

    def refit_categorical(self, probs: torch.Tensor, index: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """Per-step probabilities ``[*batch, H, n]`` refitted to the drawn ``index [*batch, N, H]`` weighted by
        ``weights [*batch, N]`` (normalised here), blended with ``probs`` by ``self.momentum`` and floored at
        ``self.min_prob`` by a uniform mix (the distribution never collapses for good)."""
        choices = self._center.numel()
        one_hot = torch.nn.functional.one_hot(index, choices).to(probs.dtype)  # [*B, N, H, n]
        frequencies = (weights[..., None, None] * one_hot).sum(-3) / weights.sum(-1)[..., None, None]
        probs = self.momentum * probs + (1.0 - self.momentum) * frequencies
        return probs * (1.0 - choices * self.min_prob) + self.min_prob

    def sample_discrete(self, probs: torch.Tensor, candidates: int) -> torch.Tensor:
        """Inverse-CDF draws ``[*batch, N, H]`` of action indices from per-step probabilities ``[*batch, H, n]``."""
        u = torch.rand(*probs.shape[:-2], candidates, probs.shape[-2], 1, device=probs.device)
        return (probs.cumsum(-1).unsqueeze(-3) < u).sum(-1).clamp_(max=probs.shape[-1] - 1)


def _uncertainty_settings(name: str, env, uncertainty, fast_path: bool) -> tuple[Uncertainty, float | None]:
    """The checked uncertainty options and the resolved halt threshold; sets an ensemble's propagation."""
    try:
        options = Uncertainty.of(uncertainty)
    except ValueError as err:
        raise ValueError(f"{name}: {err}") from None
    offered = frozenset(getattr(env, "confidence_signals", frozenset()))
    if options.needs_signal and (not fast_path or options.signal not in offered):
        have = ", ".join(sorted(offered)) or "none"
        raise ValueError(
            f"{name}: uncertainty.penalty / uncertainty.halt_threshold read the {options.signal!r} signal, which "
            f"this env's imagination does not give (signals it gives: {have}); disagreement and mutual_information "
            "need an ensemble (model=rssm_ensemble), prior_entropy a learned model"
        )
    if options.propagation is not None:
        setter = getattr(env, "set_propagation", None)
        if setter is None:
            raise ValueError(f"{name}: uncertainty.propagation needs an imagination env over an ensemble")
        try:
            setter(options.propagation)
        except ValueError as err:
            raise ValueError(f"{name}: uncertainty.propagation: {err}") from None
    threshold = options.halt_threshold
    if threshold == "calibrated":
        calibrated = dict(getattr(env, "calibration", {}) or {})
        if options.signal not in calibrated:
            raise ValueError(
                f"{name}: uncertainty.halt_threshold=calibrated, but the model has no calibrated {options.signal!r} "
                f"threshold (calibrated: {', '.join(sorted(calibrated)) or 'none'}); calibrate it on held-out data "
                "(rssm_mpc.diagnostics.calibrate_confidence) or give a number"
            )
        threshold = calibrated[options.signal]
    return options, (None if threshold is None else float(threshold))
