"""A planner's view of the action spec: continuous or discrete, the bounds, the plan's centre and shape."""

from __future__ import annotations

import torch
from torchrl.data import Bounded, Categorical, OneHot


class ActionSpace(torch.nn.Module):
    """What a planner needs of its env's action spec, checked once (buffers follow the planner's device).

    Attributes:
        discrete: a ``OneHot`` or ``Categorical`` choice (else continuous, ``Bounded`` or ``Unbounded``).
        shape: one action's shape in the spec.
        low, high: the flat bounds (empty when unbounded or discrete).
        center: the plan's centre per step: the bounds' middle (zeros when unbounded), or the uniform
            distribution over a discrete step's choices.
    """

    def __init__(self, spec, owner: str, supports_discrete: bool = True, alternatives: str = ""):
        super().__init__()
        self.spec = spec
        self.discrete = spec.domain == "discrete"
        if self.discrete:
            if not supports_discrete:
                raise ValueError(
                    f"{owner} plans over continuous actions only; this env's actions are discrete "
                    f"({type(spec).__name__}): use a planner that supports them ({alternatives or 'supports_discrete'})"
                )
            if not isinstance(spec, (OneHot, Categorical)) or (
                isinstance(spec, Categorical) and spec.shape.numel() > 1
            ):
                raise ValueError(
                    f"{owner}: discrete actions must be one OneHot or Categorical choice; got {type(spec).__name__} "
                    f"of shape {tuple(spec.shape)}"
                )
        elif spec.domain != "continuous":
            raise ValueError(f"{owner}: unsupported action spec {type(spec).__name__} (domain {spec.domain!r})")
        self.shape = tuple(spec.shape)
        bounded = isinstance(spec, Bounded)
        low, high = (spec.space.low.reshape(-1), spec.space.high.reshape(-1)) if bounded else (None, None)
        self.register_buffer("low", low if low is not None else torch.empty(0), persistent=False)
        self.register_buffer("high", high if high is not None else torch.empty(0), persistent=False)
        if self.discrete:
            center = torch.full((int(spec.space.n),), 1.0 / int(spec.space.n))
        elif low is not None:
            center = (low + high) / 2
        else:
            center = torch.zeros(int(torch.tensor(self.shape).prod()))
        self.register_buffer("center", center, persistent=False)

    def plan_shape(self, horizon: int) -> tuple[int, ...]:
        """What a plan holds: ``[H, *shape]`` Gaussian means, or ``[H, n]`` probabilities for discrete actions."""
        return (horizon, self.center.numel()) if self.discrete else (horizon, *self.shape)

    def clamp(self, candidates: torch.Tensor) -> torch.Tensor:
        """Continuous candidates ``[..., dim]`` inside the action bounds (unchanged when unbounded)."""
        if self.low.numel() == 0:
            return candidates
        return torch.maximum(torch.minimum(candidates, self.high), self.low)

    def as_actions(self, candidates: torch.Tensor) -> torch.Tensor:
        """Flat continuous candidates ``[..., H, dim]`` in the action spec's shape ``[..., H, *shape]``."""
        return candidates.reshape(*candidates.shape[:-1], *self.shape)

    def discrete_actions(self, index: torch.Tensor) -> torch.Tensor:
        """Action indices ``[...]`` in the action spec's own form (a one-hot, or the index)."""
        if isinstance(self.spec, OneHot):
            return torch.nn.functional.one_hot(index, self.center.numel()).to(self.spec.dtype)
        return index.reshape(*index.shape, *self.spec.shape).to(self.spec.dtype)
