"""The options every planner shares, declared once: keys, discount, warm start, terminal value, fast path, policy
prior, uncertainty and constraint. A planner's constructor takes them as keyword arguments (``**options``) and
declares only its own settings."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Callable

from tensordict import NestedKey, TensorDictBase

from rssm_mpc import keys

#: Where a planner leaves its shifted plan for the next control step (its warm start).
WARM_START_KEY = "warm_start_plan"


@dataclass
class PlannerOptions:
    """What every planner of :mod:`rssm_mpc.planners` accepts beside its own settings.

    Attributes:
        reward_key: the imagined rollout's reward entry.
        action_key: the action entry the planner writes.
        gamma: discount of imagined rewards, in ``(0, 1]``.
        warm_start: start from the previous plan, shifted by one step (read from ``plan_key``).
        value_module: a terminal value: called on the last imagined ``"next"`` tensordict ``[*batch, N]``, it
            writes ``value_key`` (``[*batch, N, 1]``), added with weight ``gamma ** horizon`` to candidates not
            done by then.
        value_key: the entry ``value_module`` writes.
        plan_key: where the shifted plan is left (``("next", plan_key)``) for the next call.
        use_fast_path: call the env's batched ``imagine`` when it has one (else ``env.rollout``).
        policy_module: a policy prior (TD-MPC2): reads the env's state entries, writes ``action_key``; rolled
            out in the env it proposes ``policy_samples`` of a sampling planner's candidates.
        policy_samples: candidates from ``policy_module`` per planning call (0: none).
        uncertainty: uncertainty-aware planning (:class:`~rssm_mpc.planners.objective.Uncertainty` or a
            mapping of its fields; ``None``: the plain return).
        constraint: safety limits (:class:`~rssm_mpc.planners.objective.Constraint` or a mapping of its
            fields; ``None``: none).
    """

    reward_key: NestedKey = (keys.NEXT, keys.REWARD)
    action_key: NestedKey = keys.ACTION
    gamma: float = 0.99
    warm_start: bool = True
    value_module: Callable[[TensorDictBase], TensorDictBase] | None = None
    value_key: NestedKey = keys.VALUE
    plan_key: NestedKey = WARM_START_KEY
    use_fast_path: bool = True
    policy_module: Callable[[TensorDictBase], TensorDictBase] | None = None
    policy_samples: int = 0
    uncertainty: Any = None
    constraint: Any = None

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The options' names, as constructor keyword arguments."""
        return tuple(f.name for f in fields(cls))

    @classmethod
    def of(cls, owner: str, options: dict) -> "PlannerOptions":
        """The options from keyword arguments; a ``TypeError`` naming ``owner`` for an unknown one."""
        unknown = sorted(set(options) - set(cls.names()))
        if unknown:
            raise TypeError(
                f"{owner}: unexpected keyword argument(s) {', '.join(unknown)}; the options every planner takes: "
                f"{', '.join(cls.names())}"
            )
        made = cls(**options)
        name, value = "gamma", made.gamma
        if not (isinstance(value, (int, float)) and not isinstance(value, bool) and 0.0 < value <= 1.0):
            raise ValueError(f"{owner}: {name} must be in (0, 1], got {value!r}")
        samples = made.policy_samples
        if not isinstance(samples, int) or isinstance(samples, bool) or samples < 0:
            raise ValueError(f"{owner}: policy_samples must be a non-negative integer, got {samples!r}")
        if samples > 0 and made.policy_module is None:
            raise ValueError(f"{owner}: policy_samples={samples} needs a policy_module (the policy prior)")
        return made


def check_positive_int(owner: str, **values) -> None:
    """Raise a ``ValueError`` naming ``owner`` and the setting unless every value is a positive integer."""
    for name, value in values.items():
        if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
            raise ValueError(f"{owner}: {name} must be a positive integer, got {value!r}")
