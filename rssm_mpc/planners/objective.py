"""The imagined-return objective every planner ranks its candidates by."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.modules.planners.common import _mask_post_done_reward, _planning_done_keys

from rssm_mpc import keys

#: ``constraint.tighten``'s values: no margin, the calibrated k-step error quantile, or its geometric bound.
TIGHTENING = (None, "calibrated", "growth")
#: The confidence signals a world model's imagination may carry (:attr:`LatentDynamicsModel.confidence_signals`).
SIGNALS = ("disagreement", "mutual_information", "prior_entropy")


def _from_mapping(cls, value, name: str):
    """``cls(**value)`` for a mapping of ``cls``'s fields; an error naming the setting ``name`` otherwise."""
    fields = ", ".join(cls.__dataclass_fields__)
    if not isinstance(value, dict):
        raise ValueError(f"{name} must be a mapping of {fields}, got {value!r}")
    unknown = sorted(set(value) - set(cls.__dataclass_fields__))
    if unknown:
        raise ValueError(f"{name}: unknown setting(s) {', '.join(unknown)}; allowed: {fields}")
    return cls(**value)


@dataclass(frozen=True)
class Uncertainty:
    """Uncertainty-aware planning: how the objective treats what the model is unsure of.

    Attributes:
        penalty: ``lambda`` of the penalised return ``sum_k gamma^k (r_k - lambda u_k)`` (MOPO; ``u_k``
            the ``signal`` of imagined step ``k``). 0: the plain return (no signal is computed, the
            planner draws what it draws without this option); negative: an exploration bonus
            (targeted data collection).
        signal: the confidence entry read: ``disagreement`` (an ensemble's), ``mutual_information``
            (an ensemble's), ``prior_entropy`` (any learned model's).
        halt_threshold: MOReL's halt: from the first step whose signal exceeds it, a trajectory earns
            ``halt_reward`` per step, and with a terminal value the absorbing state's
            ``halt_reward / (1 - gamma)`` in place of the value. ``None``: no halt; ``"calibrated"``:
            the model's calibrated threshold for the signal (saved with its checkpoint).
        halt_reward: reward per halted step; ``None``: the lowest reward imagined in the same call.
        propagation: an ensemble's propagation while planning (``all`` | ``ts_inf`` | ``ts1``; ``None``:
            the model's own). The planner sets it on the model when it is built, and it stays set.
    """

    penalty: float = 0.0
    signal: str = "disagreement"
    halt_threshold: float | str | None = None
    halt_reward: float | None = None
    propagation: str | None = None

    def __post_init__(self):
        if self.signal not in SIGNALS:
            raise ValueError(f"uncertainty.signal must be one of {', '.join(SIGNALS)}, got {self.signal!r}")
        if not isinstance(self.penalty, (int, float)) or isinstance(self.penalty, bool):
            raise ValueError(f"uncertainty.penalty must be a number, got {self.penalty!r}")
        if (
            self.halt_threshold is not None
            and self.halt_threshold != "calibrated"
            and (
                not isinstance(self.halt_threshold, (int, float))
                or isinstance(self.halt_threshold, bool)
                or self.halt_threshold < 0
            )
        ):
            raise ValueError(
                f"uncertainty.halt_threshold must be null, 'calibrated' or a number >= 0, got {self.halt_threshold!r}"
            )
        if self.halt_reward is not None and not isinstance(self.halt_reward, (int, float)):
            raise ValueError(f"uncertainty.halt_reward must be null or a number, got {self.halt_reward!r}")

    @property
    def needs_signal(self) -> bool:
        return self.penalty != 0 or self.halt_threshold is not None

    @classmethod
    def of(cls, value) -> "Uncertainty":
        """An :class:`Uncertainty` from ``None`` (the plain objective), a mapping of its fields, or itself."""
        if value is None:
            return cls()
        return value if isinstance(value, cls) else _from_mapping(cls, value, "uncertainty")


@dataclass(frozen=True)
class Constraint:
    """Safety limits: on an observation, ``|observation[index]| <= limit`` at every step, and/or on the
    actions, ``|a_t - a_{t-1}| <= action_change`` (every action dimension) between consecutive steps.

    Known to the planner as a cost in imagination (the predicted observations' excess over the limit and the
    candidate actions' excess over the change limit, from the last executed action on, summed over the
    horizon) and counted on the real env as violations (steps beyond a limit). Pendulum's angular speed is
    ``index=2``. A change limit involves no prediction: beside the cost, the planner moves the action it
    returns within ``action_change`` of the previous one (:meth:`limit_change`), so executed actions keep to it.

    Attributes:
        index: the observation dimension limited (``None``: no observation limit).
        limit: the largest allowed magnitude of ``observation[index]``.
        mode: how a planner treats the cost: ``feasibility`` (feasibility first, OmniSafe's constrained CEM:
            candidates that respect the limits in imagination rank above every one that does not, which rank
            by their cost) or ``penalty`` (the return minus ``weight`` times the cost).
        weight: the penalty's weight (``mode=penalty``).
        action_change: the largest allowed change of any action dimension between consecutive steps
            (``None``: no limit), in the action's units.
        tighten: keep the observation limit in imagination with a margin of the model's own expected error
            at each imagined step (robust MPC with a learned error bound): ``calibrated`` (the
            ``confidence`` quantile of the held-out k-step errors of ``observation[index]``, so the margin
            grows with k as the model's error does), ``growth`` (the one-step quantile times the fitted
            growth per step: the reference recipe's geometric bound) or ``None`` (no margin). Read from the
            model's calibration (:func:`rssm_mpc.diagnostics.calibrate_errors`).
        confidence: the quantile of the errors the margin is, in (0, 1).
    """

    index: int | None = None
    limit: float | None = None
    mode: str = "feasibility"
    weight: float = 10.0
    action_change: float | None = None
    tighten: str | None = None
    confidence: float = 0.9

    def __post_init__(self):
        if (self.index is None) != (self.limit is None):
            raise ValueError("constraint: set both constraint.index and constraint.limit (or neither)")
        if self.index is None and self.action_change is None:
            raise ValueError("constraint: set constraint.index and constraint.limit, or constraint.action_change")
        if self.index is not None:
            if not isinstance(self.index, int) or isinstance(self.index, bool) or self.index < 0:
                raise ValueError(
                    f"constraint.index must be an observation dimension (an integer >= 0), got {self.index!r}"
                )
            if not isinstance(self.limit, (int, float)) or isinstance(self.limit, bool) or self.limit <= 0:
                raise ValueError(f"constraint.limit must be a number > 0, got {self.limit!r}")
        if self.action_change is not None and (
            not isinstance(self.action_change, (int, float)) or isinstance(self.action_change, bool)
            or self.action_change <= 0
        ):  # fmt: skip
            raise ValueError(f"constraint.action_change must be null or a number > 0, got {self.action_change!r}")
        if self.mode not in ("feasibility", "penalty"):
            raise ValueError(f"constraint.mode must be feasibility or penalty, got {self.mode!r}")
        if not isinstance(self.weight, (int, float)) or self.weight < 0:
            raise ValueError(f"constraint.weight must be a number >= 0, got {self.weight!r}")
        if self.tighten not in TIGHTENING:
            raise ValueError(f"constraint.tighten={self.tighten!r}; allowed: null, {', '.join(TIGHTENING[1:])}")
        if self.tighten is not None and self.index is None:
            raise ValueError("constraint.tighten tightens the observation limit: set constraint.index and .limit")
        if not isinstance(self.confidence, (int, float)) or isinstance(self.confidence, bool) or not (
            0.0 < self.confidence < 1.0
        ):  # fmt: skip
            raise ValueError(f"constraint.confidence must be a number in (0, 1), got {self.confidence!r}")

    @property
    def limits_observations(self) -> bool:
        return self.index is not None

    @classmethod
    def of(cls, value) -> "Constraint | None":
        """A :class:`Constraint` from ``None`` (none), a mapping of its fields (``index``, ``limit`` and
        ``action_change`` all null: none), or itself."""
        if value is None or isinstance(value, cls):
            return value
        if isinstance(value, dict) and all(value.get(name) is None for name in ("index", "limit", "action_change")):
            return None
        return _from_mapping(cls, value, "constraint")

    def excess(self, observations: torch.Tensor, margin: torch.Tensor | None = None) -> torch.Tensor:
        """``[...]`` how far each observation ``[..., obs_dim]`` lies beyond the limit (0 within it, or
        without an observation limit); with ``margin`` (broadcast against the result, for imagined sequences
        ``[H]``: one per step) beyond the limit less the margin."""
        if self.index is None:
            return observations.new_zeros(observations.shape[:-1])
        magnitude = observations[..., self.index].abs()
        if margin is not None:
            magnitude = magnitude + margin.to(magnitude.dtype)
        return (magnitude - self.limit).clamp_min(0.0)

    def violated(self, observations: torch.Tensor) -> torch.Tensor:
        """``[...]`` bool: the observation lies beyond the limit."""
        if self.index is None:
            return torch.zeros(observations.shape[:-1], dtype=torch.bool, device=observations.device)
        return observations[..., self.index].abs() > self.limit

    def change_excess(self, actions: torch.Tensor, previous: torch.Tensor | None = None) -> torch.Tensor:
        """``[..., H]`` how far each step of action sequences ``[..., H, dim]`` changes by more than
        ``action_change`` (summed over dimensions), the first step against ``previous`` ``[..., dim]`` (which
        broadcasts; ``None`` or non-finite entries: no previous action, the first step is free)."""
        zeros = actions.new_zeros(actions.shape[:-1])
        if self.action_change is None:
            return zeros
        excess = zeros.clone()
        excess[..., 1:] = ((actions[..., 1:, :] - actions[..., :-1, :]).abs() - self.action_change).clamp_min(0).sum(-1)
        if previous is not None:
            previous = previous.to(actions.dtype)
            first = ((actions[..., 0, :] - previous).abs() - self.action_change).clamp_min(0)
            excess[..., 0] = torch.where(torch.isfinite(first), first, torch.zeros_like(first)).sum(-1)
        return excess

    def change_violated(self, actions: torch.Tensor, previous: torch.Tensor) -> torch.Tensor:
        """``[...]`` bool: ``actions [..., dim]`` change some dimension by more than ``action_change`` (with a
        small tolerance for rounding) from ``previous`` (non-finite: never)."""
        if self.action_change is None:
            return torch.zeros(actions.shape[:-1], dtype=torch.bool, device=actions.device)
        change = (actions - previous.to(actions.dtype)).abs()
        return ((change > self.action_change * (1 + 1e-5) + 1e-6) & torch.isfinite(change)).any(-1)

    def limit_change(self, action: torch.Tensor, previous: torch.Tensor | None) -> torch.Tensor:
        """``action [..., dim]`` moved within ``action_change`` of ``previous`` (unchanged where ``previous`` is
        ``None`` or not finite, or without a change limit)."""
        if self.action_change is None or previous is None:
            return action
        previous = previous.to(action.dtype)
        limited = torch.minimum(torch.maximum(action, previous - self.action_change), previous + self.action_change)
        return torch.where(torch.isfinite(previous), limited, action)

    def describe(self) -> str:
        """``|observation[2]| <= 6, |a_t - a_(t-1)| <= 0.5``: the limits set."""
        parts = []
        if self.limits_observations:
            tightened = "" if self.tighten is None else f" (in imagination less a margin: {self.tighten}, " \
                f"{self.confidence:.0%} of the model's k-step errors)"
            parts.append(f"|observation[{self.index}]| <= {self.limit:g}{tightened}")
        if self.action_change is not None:
            parts.append(f"|a_t - a_(t-1)| <= {self.action_change:g}")
        return ", ".join(parts)

    def limit_sequence(self, actions: torch.Tensor, previous: torch.Tensor | None = None) -> torch.Tensor:
        """Action sequences ``[..., H, dim]`` moved step by step within ``action_change`` of the step before,
        the first step of ``previous`` ``[..., dim]`` (broadcast; ``None`` or non-finite: the first step is free)."""
        if self.action_change is None:
            return actions
        steps = []
        for k in range(actions.shape[-2]):
            previous = self.limit_change(actions[..., k, :], previous)
            steps.append(previous)
        return torch.stack(steps, -2)

    def ranked(self, returns: torch.Tensor, cost: torch.Tensor) -> torch.Tensor:
        """The planner's score of candidates ``[*batch, N]`` with imagined ``returns`` and ``cost``."""
        if self.mode == "penalty":
            return returns - self.weight * cost
        feasible = cost <= 0
        finite = torch.where(torch.isfinite(returns), returns, torch.zeros_like(returns))
        floor = finite.detach().amin(-1, keepdim=True) - 1.0  # below every feasible candidate's return
        return torch.where(feasible, returns, floor - cost)


def constraint_margin(errors: dict, constraint: Constraint, horizon: int) -> torch.Tensor:
    """The margin ``[horizon]`` (observation units) a tightened constraint keeps at imagined steps 1..H.

    ``errors``: a :func:`~rssm_mpc.diagnostics.calibrate_errors` result. ``calibrated``: the
    ``constraint.confidence`` quantile of the k-step errors of ``observation[index]`` (interpolated between the
    recorded levels; beyond the calibrated horizon the last one). ``growth``: the one-step quantile times
    ``g^(k-1)``, ``g`` the growth per step of the calibrated quantiles (a least-squares fit of their logarithm).
    """
    levels = torch.tensor(errors["levels"], dtype=torch.float64)
    table = torch.tensor(errors["quantiles"], dtype=torch.float64)[..., constraint.index]  # [L, K]
    q = min(max(float(constraint.confidence), float(levels[0])), float(levels[-1]))
    hi = int(torch.searchsorted(levels, torch.tensor(q, dtype=torch.float64)).clamp(1, len(levels) - 1))
    w = (q - levels[hi - 1]) / (levels[hi] - levels[hi - 1])
    curve = (1 - w) * table[hi - 1] + w * table[hi]  # [K]: the quantile at each calibrated horizon
    steps = torch.arange(1, horizon + 1, dtype=torch.float64)
    if constraint.tighten == "growth":
        logs = curve.clamp_min(1e-12).log()
        k = torch.arange(len(curve), dtype=torch.float64)
        slope = ((k - k.mean()) * (logs - logs.mean())).sum() / ((k - k.mean()) ** 2).sum().clamp_min(1e-12)
        margin = curve[0] * slope.exp() ** (steps - 1)
    else:
        margin = curve[(steps.long() - 1).clamp(max=len(curve) - 1)]
    return margin.float()


def penalised_rewards(
    rewards: torch.Tensor, signal: torch.Tensor, uncertainty: Uncertainty, threshold: float | None, gamma: float
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """Rewards ``[*batch, H]`` under the uncertainty options, with the halted mask and the halted value.

    Returns:
        ``(rewards, halted, halt_value)``: ``halted`` ``[*batch]`` (trajectories that halted within the
        horizon) and ``halt_value`` (the absorbing state's value) when a halt is set, else ``None``.
    """
    if uncertainty.penalty != 0:
        rewards = rewards - uncertainty.penalty * signal
    if threshold is None:
        return rewards, None, None
    over = signal > threshold
    after = torch.cumsum(over.to(torch.int32), -1) > 0  # the halting step and every step after it
    floor = uncertainty.halt_reward
    if floor is None:
        floor = rewards.detach().min()
    floor = torch.as_tensor(floor, dtype=rewards.dtype, device=rewards.device)
    rewards = torch.where(after, floor, rewards)
    halt_value = floor / (1.0 - gamma) if gamma < 1.0 else torch.zeros_like(floor)
    return rewards, after[..., -1], halt_value


def imagined_return(
    rollout: TensorDictBase,
    gamma: float,
    reward_key: NestedKey = (keys.NEXT, keys.REWARD),
    done_keys: Sequence[NestedKey] = (),
    value_module: Callable[[TensorDictBase], TensorDictBase] | None = None,
    value_key: NestedKey = keys.VALUE,
    discounts: torch.Tensor | None = None,
    uncertainty: Uncertainty | None = None,
    halt_threshold: float | None = None,
) -> torch.Tensor:
    """Discounted return ``[*batch]`` of each imagined trajectory of a ``[*batch, H]`` rollout.

    ``sum_k gamma^k r_k``, plus ``gamma^H V(z_H)`` with a ``value_module``. Rewards after a
    predicted end of the episode do not count: when the rollout carries a
    world model's ``("next", "termination_logit")`` each reward is weighted by
    the predicted probability that the episode is still running when it is
    earned (a hard mask would call a 40% risk safe and a 60% one fatal), and
    the value by the probability of surviving the horizon; otherwise rewards
    after the first ``done`` flag are masked, and a done trajectory gets no
    value. Differentiable: a gradient-based planner ascends it.

    Args:
        rollout: ``[*batch, H]`` imagined steps (``env.rollout``'s layout, or an
            imagination env's ``imagine``).
        gamma: the discount.
        reward_key: the reward entry.
        done_keys: done entries to mask by (those absent from the rollout are skipped).
        value_module: terminal value: called on the last ``"next"`` tensordict
            ``[*batch]``, it writes ``value_key`` (``[*batch, 1]``).
        value_key: the value entry.
        discounts: ``gamma ** arange(H)``, if the caller keeps it (saves building it each call).
        uncertainty: the uncertainty options (:class:`Uncertainty`): a penalised return and a halt read
            the rollout's ``("next", uncertainty.signal)`` entry.
        halt_threshold: the resolved halt threshold (a number; the planner resolves ``"calibrated"``).
    """
    horizon = rollout.shape[-1]
    time_dim = rollout.ndim - 1
    rewards = rollout.get(reward_key).reshape(*rollout.shape, -1).sum(-1)  # [*batch, H]
    logit_key = (keys.NEXT, keys.TERMINATION_LOGIT)
    present = set(rollout.keys(True))
    done_keys = [key for key in done_keys if key in present]
    if logit_key in present:
        survival = torch.cumprod(1.0 - torch.sigmoid(rollout.get(logit_key).reshape(rewards.shape)), dim=-1)
        reached = torch.cat([torch.ones_like(survival[..., :1]), survival[..., :-1]], -1)
        rewards, alive = rewards * reached, survival[..., -1]
    elif done_keys:
        rewards = _mask_post_done_reward(rollout, reward_key, done_keys, time_dim=time_dim)
        rewards = rewards.reshape(*rollout.shape, -1).sum(-1)
        done = torch.stack([rollout.get(key).reshape(*rollout.shape, -1).any(-1) for key in done_keys]).any(0).any(-1)
        alive = (~done).to(rewards.dtype)
    else:
        alive = None
    halted = halt_value = None
    if uncertainty is not None and uncertainty.needs_signal:
        signal = rollout.get((keys.NEXT, uncertainty.signal)).reshape(rewards.shape).to(rewards.dtype)
        rewards, halted, halt_value = penalised_rewards(rewards, signal, uncertainty, halt_threshold, gamma)
    if discounts is None:
        discounts = gamma ** torch.arange(horizon, dtype=rewards.dtype, device=rewards.device)
    returns = (rewards * discounts[:horizon]).sum(-1)
    if value_module is not None:
        final = rollout[..., -1].get(keys.NEXT)
        value = value_module(final).get(value_key).reshape(returns.shape)
        if alive is not None:
            value = value * alive
        if halted is not None:
            value = torch.where(halted, halt_value.to(value.dtype), value)
        returns = returns + gamma**horizon * value
    return returns


def rankable(returns: torch.Tensor) -> torch.Tensor:
    """``returns`` with NaN and infinities replaced by ``-inf``: a diverged rollout never ranks as an elite.

    (A tiny negative stand-in, as some libraries use, ranks near the top when
    every reward is negative.)
    """
    return torch.where(torch.isfinite(returns), returns, torch.full_like(returns, -torch.inf))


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


class Objective(torch.nn.Module):
    """The score a planner maximises: the imagined return of candidate action sequences from a start state.

    The discounted imagined return (:func:`imagined_return`: termination weighting, terminal value, the
    uncertainty options), on the env's fast path ``imagine`` when it has one and ``env.rollout`` otherwise,
    then, under a :class:`Constraint`, ranked feasibility first (or penalised by the cost). Differentiable when
    gradients are on. Knows nothing of how the candidates are searched: every planner, sampling or gradient,
    scores with it. :attr:`finite_seen` records, per batch element, whether any candidate scored since
    :meth:`reset` had a finite return (the planner's numerical guard reads it).

    Args:
        env: the env to imagine in (held, not owned: the planner owns it).
        horizon: the candidates' length (the discounts are built for it).
        action_ndim: dimensions of one action (``len(action_spec.shape)``).
        owner: the planner's name, for error messages.
        gamma, reward_key, value_module, value_key, use_fast_path, uncertainty, constraint, action_key: see
            :class:`~rssm_mpc.planners.options.PlannerOptions`.
    """

    def __init__(self, env, horizon: int, action_ndim: int, owner: str, *, gamma: float, reward_key: NestedKey,
                 action_key: NestedKey, value_module=None, value_key: NestedKey = keys.VALUE,
                 use_fast_path: bool = True, uncertainty=None, constraint=None):  # fmt: skip
        super().__init__()
        object.__setattr__(self, "env", env)  # not a submodule: the planner owns the env
        self.gamma, self.reward_key, self.action_key = gamma, reward_key, action_key
        self.value_module, self.value_key, self.action_ndim = value_module, value_key, action_ndim
        self.use_fast_path = use_fast_path and callable(getattr(env, "imagine", None))
        self.done_keys = _planning_done_keys(env)
        self.uncertainty, self.halt_threshold = uncertainty_settings(owner, env, uncertainty, self.use_fast_path)
        try:
            self.constraint = Constraint.of(constraint)
        except ValueError as err:
            raise ValueError(f"{owner}: {err}") from None
        if (self.constraint is not None and self.constraint.limits_observations
                and not (self.use_fast_path and getattr(env, "predicts_observations", False))):  # fmt: skip
            raise ValueError(
                f"{owner}: constraint limits the predicted observations; this env's imagination does not predict "
                "them (an ImaginationEnv over one of rssm_mpc's models does)"
            )
        #: A tightened constraint's margin at each imagined step (``None``: none).
        self.margin = None
        if self.constraint is not None and self.constraint.tighten is not None:
            errors = getattr(env, "error_calibration", None)
            if not errors:
                raise ValueError(
                    f"{owner}: constraint.tighten={self.constraint.tighten} reads the model's k-step errors "
                    "calibrated on held-out episodes, and this model has none (a learned model gets them when "
                    "it is trained: rssm_mpc.diagnostics.calibrate_errors)"
                )
            self.margin = constraint_margin(errors, self.constraint, horizon)
        self.register_buffer("discounts", gamma ** torch.arange(horizon, dtype=torch.float32), persistent=False)
        self.finite_seen: torch.Tensor | None = None

    def reset(self) -> None:
        """Forget :attr:`finite_seen` (at the start of a planning call)."""
        self.finite_seen = None

    def rollout(self, start: TensorDictBase, actions: torch.Tensor) -> TensorDictBase:
        """The imagined ``[*batch, N, H]`` rollout of ``actions`` from ``start``, with what the options read."""
        if self.use_fast_path:
            extra = {}
            if self.uncertainty.needs_signal:
                extra["confidence"] = (self.uncertainty.signal,)
            if self.constraint is not None and self.constraint.limits_observations:
                extra["observations"] = True
            return self.env.imagine(start, actions, states=self.value_module is not None, **extra)
        return self.env.rollout(
            max_steps=actions.shape[start.ndim],
            policy=ActionSequence(actions, self.action_key, action_ndim=self.action_ndim),
            auto_reset=False,
            tensordict=start.clone(),
            break_when_any_done=False,
        )

    def forward(self, start: TensorDictBase, actions: torch.Tensor, previous_action: torch.Tensor | None = None):
        """The score ``[*batch, N]`` of ``actions [*batch, N, H, *action_shape]`` from ``start`` ``[*batch, N]``;
        ``previous_action`` ``[*batch, dim]``: the executed action before (an action-change limit's first step)."""
        rollout = self.rollout(start, actions)
        returns = imagined_return(
            rollout, self.gamma, self.reward_key, self.done_keys, self.value_module, self.value_key, self.discounts,
            self.uncertainty, self.halt_threshold,
        )  # fmt: skip
        finite = torch.isfinite(returns.detach()).any(-1)
        self.finite_seen = finite if self.finite_seen is None else self.finite_seen | finite
        constraint = self.constraint
        if constraint is None:
            return returns
        cost = returns.new_zeros(returns.shape)
        if constraint.limits_observations:
            observations = rollout.get((keys.NEXT, keys.OBSERVATION))
            margin = None if self.margin is None else self.margin.to(observations.device)
            cost = cost + constraint.excess(observations, margin).sum(-1)  # over the horizon
        if constraint.action_change is not None:
            flat = actions.reshape(*returns.shape, actions.shape[returns.ndim], -1)  # [*batch, N, H, dim]
            if previous_action is not None:
                previous_action = previous_action.reshape(*returns.shape[:-1], 1, -1)
            cost = cost + constraint.change_excess(flat, previous_action).sum(-1)
        return constraint.ranked(returns, cost)


def uncertainty_settings(owner: str, env, uncertainty, fast_path: bool) -> tuple[Uncertainty, float | None]:
    """The checked uncertainty options and the resolved halt threshold; sets an ensemble's propagation."""
    try:
        options = Uncertainty.of(uncertainty)
    except ValueError as err:
        raise ValueError(f"{owner}: {err}") from None
    offered = frozenset(getattr(env, "confidence_signals", frozenset()))
    if options.needs_signal and (not fast_path or options.signal not in offered):
        have = ", ".join(sorted(offered)) or "none"
        raise ValueError(
            f"{owner}: uncertainty.penalty / uncertainty.halt_threshold read the {options.signal!r} signal, which "
            f"this env's imagination does not give (signals it gives: {have}); disagreement and mutual_information "
            "need an ensemble (model=rssm_ensemble), prior_entropy a learned model"
        )
    if options.propagation is not None:
        setter = getattr(env, "set_propagation", None)
        if setter is None:
            raise ValueError(f"{owner}: uncertainty.propagation needs an imagination env over an ensemble")
        try:
            setter(options.propagation)
        except ValueError as err:
            raise ValueError(f"{owner}: uncertainty.propagation: {err}") from None
    threshold = options.halt_threshold
    if threshold == "calibrated":
        calibrated = dict(getattr(env, "calibration", {}) or {})
        if options.signal not in calibrated:
            raise ValueError(
                f"{owner}: uncertainty.halt_threshold=calibrated, but the model has no calibrated {options.signal!r} "
                f"threshold (calibrated: {', '.join(sorted(calibrated)) or 'none'}); calibrate it on held-out data "
                "(rssm_mpc.diagnostics.calibrate_confidence) or give a number"
            )
        threshold = calibrated[options.signal]
    return options, (None if threshold is None else float(threshold))
