"""What every planner of this package shares: the objective, the warm start, the action space, the guard.

A planner is its search: subclass :class:`PlannerBase` (or, for a sampling planner,
:class:`~rssm_mpc.planners.sampling.SamplingPlanner`), implement :meth:`PlannerBase.plan`, and add
``configs/planner/<name>.yaml`` whose ``_target_`` names the class. The options every planner takes are declared
once, in :class:`~rssm_mpc.planners.options.PlannerOptions`; the score, in
:class:`~rssm_mpc.planners.objective.Objective`. Planners know torchrl's env interface and, for their fast path,
one documented protocol (an env method ``imagine(tensordict, actions, states) -> [*B, H] rollout``, see
:meth:`rssm_mpc.envs.ImaginationEnv.imagine`); never a world model's class.
"""

from __future__ import annotations

import inspect
from abc import abstractmethod
from typing import ClassVar

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.modules.planners import MPCPlannerBase

from rssm_mpc import keys
from rssm_mpc.planners.actions import ActionSpace
from rssm_mpc.planners.guard import NumericalGuard
from rssm_mpc.planners.objective import ActionSequence, Objective
from rssm_mpc.planners.options import WARM_START_KEY, PlannerOptions, check_positive_int

#: The warm-start entry's former name, kept as an alias of :data:`WARM_START_KEY`.
PLAN_KEY = WARM_START_KEY

__all__ = ["PLAN_KEY", "WARM_START_KEY", "ActionSequence", "PlannerBase", "check_positive_int",
           "episode_start_mask"]  # fmt: skip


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


def _discrete_planners() -> str:
    """The planner classes that plan over discrete actions (for an error message)."""
    found, todo = set(), list(PlannerBase.__subclasses__())
    while todo:
        cls = todo.pop()
        todo += cls.__subclasses__()
        layer = cls.__module__.endswith((".base", ".sampling"))  # the layers, not planners
        if cls.supports_discrete and not inspect.isabstract(cls) and not layer:
            found.add(cls.__name__)
    return ", ".join(sorted(found))


class PlannerBase(NumericalGuard, MPCPlannerBase):
    """Base of the MPC planners: a torchrl ``MPCPlannerBase`` with what every planner shares.

    Its parts: :attr:`options` (:class:`~rssm_mpc.planners.options.PlannerOptions`), :attr:`objective` (the
    score, :class:`~rssm_mpc.planners.objective.Objective`, through :meth:`evaluate`), :attr:`space` (the action
    spec, :class:`~rssm_mpc.planners.actions.ActionSpace`; :meth:`feasible` adds the change limit), the warm
    start (:meth:`initial_plan`, :meth:`shifted`, written to ``("next", plan_key)``; :meth:`primer` declares it),
    and a numerical guard: where a call saw no finite imagined return or gave a non-finite action, the previous
    plan's action is executed (the centre at an episode start), counted in :attr:`fallbacks`, warned once.

    A subclass implements :meth:`plan` and :attr:`imagined_steps` and declares :attr:`supports_discrete` and
    :attr:`sweepable`. The MPC agent relies on :attr:`action_key`, :attr:`plan_key`, :attr:`warm_start`,
    :attr:`planning_horizon`, :meth:`primer`, :meth:`forward` and :attr:`imagined_steps`.

    Args:
        env: a batch-unlocked torchrl env to imagine in.
        planning_horizon: length of each candidate sequence.
        options: the shared options, as keyword arguments.
    """

    #: Whether the planner plans over discrete (``OneHot`` / ``Categorical``) action specs.
    supports_discrete: ClassVar[bool] = True
    #: Config setting name -> constructor argument, where they differ.
    config_aliases: ClassVar[dict[str, str]] = {"horizon": "planning_horizon", "iterations": "optim_steps"}
    #: The config settings a sweep of this planner may vary (the lab's columns), beside the horizon.
    sweepable: ClassVar[tuple[str, ...]] = ()
    #: Arguments of a base's constructor this planner sets itself (not accepted).
    fixed: ClassVar[tuple[str, ...]] = ()

    def __init__(self, env, planning_horizon: int, **options):
        name = type(self).__name__
        check_positive_int(name, planning_horizon=planning_horizon)
        opts = PlannerOptions.of(name, options)
        super().__init__(env=env, action_key=opts.action_key)
        self.options = opts
        self.planning_horizon = planning_horizon
        self.space = ActionSpace(self.action_spec, name, type(self).supports_discrete, _discrete_planners())
        if opts.policy_samples and self.space.discrete:
            raise ValueError(f"{name}: a policy prior proposes continuous actions; this env's actions are discrete")
        self.discrete = self.space.discrete
        #: What the plan (and its warm start) holds: ``[H, *action_shape]`` means or ``[H, n]`` probabilities.
        self._plan_shape = self.space.plan_shape(planning_horizon)
        self.reward_key, self.action_key, self.warm_start = opts.reward_key, opts.action_key, opts.warm_start
        self.plan_key = opts.plan_key
        self.policy_module = opts.policy_module
        self.policy_samples = opts.policy_samples if opts.policy_module is not None else 0
        self._next_plan_key = (keys.NEXT, *([opts.plan_key] if isinstance(opts.plan_key, str) else opts.plan_key))
        if opts.warm_start:
            self.out_keys = [*self.out_keys, self._next_plan_key]
        self.objective = Objective(
            env, planning_horizon, len(self.space.shape), name, gamma=opts.gamma, reward_key=opts.reward_key,
            action_key=opts.action_key, value_module=opts.value_module, value_key=opts.value_key,
            use_fast_path=opts.use_fast_path, uncertainty=opts.uncertainty, constraint=opts.constraint,
        )  # fmt: skip
        self.constraint = self.objective.constraint
        if self.constraint is not None and self.constraint.action_change is not None and self.discrete:
            raise ValueError(f"{name}: constraint.action_change limits continuous actions; this env's are discrete")
        self._state_keys = None
        #: The executed action before this call's (``[*batch, dim]``), read from ``previous_action`` under an
        #: action-change limit; ``None`` otherwise.
        self._previous_action: torch.Tensor | None = None
        #: Planning calls (per batch element) that fell back to the previous plan.
        self.fallbacks = 0
        self._warned = False
        self.to(env.device)  # MPCPlannerBase moved the module to the env's device before these buffers existed

    # ------------------------------------------------------------ interface
    @property
    @abstractmethod
    def imagined_steps(self) -> int:
        """Imagined model steps per planning call and batch element (the planner's compute)."""

    @abstractmethod
    def plan(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """One MPC planning step.

        Returns:
            ``(action [*batch, *action_shape], next_plan [*batch, H, ...])``: the action to execute and the
            plan shifted by one step (the next call's warm start: Gaussian means ``[*batch, H, *action_shape]``,
            or probabilities ``[*batch, H, n]`` for discrete actions).
        """

    @classmethod
    def arguments(cls) -> set[str]:
        """The keyword arguments the constructor accepts: its own and its bases' (following ``**options``) and
        the shared :class:`~rssm_mpc.planners.options.PlannerOptions`."""
        names: set[str] = set(PlannerOptions.names())
        for klass in cls.__mro__:
            if klass is object or "__init__" not in vars(klass):
                continue
            params = inspect.signature(klass.__init__).parameters
            names |= {n for n, p in params.items() if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)} - {"self"}
            if klass is PlannerBase or not any(p.kind == p.VAR_KEYWORD for p in params.values()):
                break
        return names - set(cls.fixed)

    def primer(self) -> TensorDictPrimer:
        """A transform declaring the warm-start entry in an env's specs (zeros at reset).

        torchrl's rollouts and collectors carry only entries the env's specs declare:
        ``TransformedEnv(env, planner.primer())`` lets the planner, used as the policy itself, warm-start from
        its previous plan.
        """
        return TensorDictPrimer(Composite({self.plan_key: Unbounded(self._plan_shape)}), default_value=0.0)

    def planning(self, tensordict: TensorDictBase) -> torch.Tensor:
        return self.guarded_plan(tensordict)[0]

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

    def evaluate(self, start: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
        """The objective's score ``[*batch, N]`` of ``actions [*batch, N, H, *action_shape]`` from ``start``."""
        return self.objective(start, actions, self._previous_action)

    def initial_plan(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``[*batch, H, dim]``: the shifted previous plan (warm start), or the centre at an episode start."""
        batch = tensordict.batch_size
        dim = self.space.center.numel()
        fresh = self.space.center.expand(*batch, self.planning_horizon, dim).clone()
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
        shifted = torch.cat([plan[..., 1:, :], self.space.center.expand(*batch, 1, dim)], -2)
        return shifted if self.discrete else shifted.reshape(*batch, self.planning_horizon, *self.space.shape)

    def start_state(self, tensordict: TensorDictBase, candidates: int) -> TensorDictBase:
        """The entries the env steps from (its state and observation specs), expanded (a view) to ``candidates``."""
        if self._state_keys is None:
            spec_keys = set(self.env.full_state_spec.keys(True, True)) | set(self.env.observation_spec.keys(True, True))
            self._state_keys = sorted(spec_keys, key=str)
        start = tensordict.select(*self._state_keys, strict=False)
        return start.unsqueeze(-1).expand(*tensordict.batch_size, candidates)

    def feasible(self, candidates: torch.Tensor) -> torch.Tensor:
        """Continuous candidate sequences ``[*batch, N, H, dim]`` inside the action bounds and, under an
        action-change limit, moved step by step to within ``action_change`` of the step before (the first step
        of the previously executed action, when known): every sample a planner draws is then feasible."""
        candidates = self.space.clamp(candidates)
        constraint = self.constraint
        if constraint is None or constraint.action_change is None:
            return candidates
        previous = self._previous_action
        if previous is not None:
            previous = previous.reshape(*candidates.shape[:-3], 1, candidates.shape[-1])
        return constraint.limit_sequence(candidates, previous)

