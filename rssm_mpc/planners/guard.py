"""The planners' numerical guard: a planning call never executes a non-finite action."""

from __future__ import annotations

import warnings

import torch
from tensordict import TensorDictBase


class NumericalGuard:
    """Where a planning call saw no finite imagined return (a diverged or NaN model or value) or produced a
    non-finite action, execute the previous plan's action instead (the centre of the action space at an episode
    start), count it in ``fallbacks`` and warn once.

    A mixin of :class:`~rssm_mpc.planners.PlannerBase`: it reads the planner's ``plan``, ``objective``
    (``finite_seen``), ``space``, ``initial_plan`` and ``shifted``, and keeps ``fallbacks`` and ``_warned``.
    """

    def fallback(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``(action, next_plan)`` of the guard: the previous plan's first action and the plan shifted on
        (the centre of the action space where there is none; non-finite entries replaced by the centre).
        A planner whose warm start holds more than the plan overrides it."""
        batch = tensordict.batch_size
        previous = self.initial_plan(tensordict)
        center = self.space.center.to(previous.dtype).expand_as(previous)
        previous = torch.where(torch.isfinite(previous), previous, center)
        if self.discrete:
            action = self.space.discrete_actions(previous[..., 0, :].argmax(-1))
        else:
            action = self.space.clamp(previous[..., 0, :]).reshape(*batch, *self.space.shape)
        return action, self.shifted(previous)

    def guarded_plan(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`plan`, with the previous plan executed where the call saw no finite return or gave a
        non-finite action (counted in :attr:`fallbacks`)."""
        self.objective.reset()
        try:
            action, next_plan = self.plan(tensordict)
            finite_seen = self.objective.finite_seen
        finally:
            self.objective.reset()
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
            warnings.warn(f"{type(self).__name__}: {count} of {bad.numel()} planning calls saw no finite imagined "
                          "return or gave a non-finite action; executing the previous plan there (counted in "
                          "planner.fallbacks). The model or the value may have diverged", RuntimeWarning, stacklevel=2)
        return action, next_plan

