"""The compound-error diagnostic as a torchrl Trainer hook."""

from __future__ import annotations

from typing import Any, Sequence

from torchrl.trainers import TrainerHookBase

from rssm_mpc.diagnostics.compound_error import diagnose_compound_error


def profile_scalars(profile: dict, prefix: str = "compound_error") -> dict[str, float]:
    """The scalars worth logging from a :func:`diagnose_compound_error` result."""
    out = {f"{prefix}/rmse_h{k}": v for k, v in profile["mean_errors"].items()}
    out[f"{prefix}/growth_rate"] = profile["growth_rate"]
    out[f"{prefix}/recommended_max_horizon"] = float(profile["recommended_max_horizon"])
    out[f"{prefix}/single_step_rmse"] = profile["single_step_rmse"]
    return out


class CompoundErrorHook(TrainerHookBase):
    """Runs :func:`diagnose_compound_error` at every ``interval``-th call and returns its scalars to log.

    Register it on a torchrl :class:`~torchrl.trainers.Trainer`
    (``hook.register(trainer)``): it becomes a ``post_steps_log`` op, whose
    returned dict the trainer hands to its logger (``compound_error/rmse_h1``
    ... ``rmse_h<max_horizon>``, ``growth_rate``, ``recommended_max_horizon``,
    ``single_step_rmse``). It can also be called directly, ``hook()``.

    Args:
        model: the world model being trained.
        trajectories: held-out episodes (see :func:`diagnose_compound_error`).
        interval: run every this many calls (1: every call).
        prefix: name prefix of the logged scalars.
        **diagnose_kwargs: ``max_horizon``, ``warmup``, ``stride``, ``scale``, ``sample``.
    """

    def __init__(
        self, model, trajectories: Sequence, interval: int = 1, prefix: str = "compound_error", **diagnose_kwargs: Any
    ):
        if interval <= 0:
            raise ValueError(f"CompoundErrorHook: interval must be a positive integer, got {interval!r}")
        self.model = model
        self.trajectories = list(trajectories)
        self.interval = interval
        self.prefix = prefix
        self.diagnose_kwargs = diagnose_kwargs
        self.calls = 0
        self.last_profile: dict | None = None

    def __call__(self, *args, **kwargs) -> dict[str, float] | None:
        self.calls += 1
        if self.calls % self.interval:
            return None
        was_training = self.model.training
        self.model.eval()
        try:
            self.last_profile = diagnose_compound_error(self.model, self.trajectories, **self.diagnose_kwargs)
        finally:
            self.model.train(was_training)
        return profile_scalars(self.last_profile, self.prefix)

    def register(self, trainer, name: str = "compound_error") -> None:
        trainer.register_op("post_steps_log", self)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        return {"calls": self.calls}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.calls = state_dict["calls"]
