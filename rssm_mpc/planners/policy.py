"""The policy prior alone: the terminal value's actor executed as the agent, with no imagined candidates.

The reference point of every planner that uses the actor (iCEM's and MPPI's proposals, the terminal value):
what planning adds is the return it gains over this one.
"""

from __future__ import annotations

from contextlib import contextmanager

import torch
from tensordict import TensorDictBase

from rssm_mpc.planners.base import PlannerBase


class PolicyPlanner(PlannerBase):
    """Execute ``policy_module``'s action at the current latent state: zero imagined steps per control step.

    Args:
        env: the imagination env (its action spec bounds the action; nothing is imagined in it).
        planning_horizon: kept for the planner interface (the warm start's length); 1 is enough.
        policy_module: reads the latent state entries, writes ``action_key`` (the terminal value's actor,
            :meth:`~rssm_mpc.models.LatentActorCritic.policy_module`). Required.
        deterministic: execute the actor's mean (its ``deterministic`` mode, for a module that has one, as the
            package's actors do); ``False``: a sample of it.
        num_candidates: the sampling planners' setting, accepted so that settings shared by every planner (a
            preset's) apply; unused, as the actor proposes the one action (so is ``policy_samples``).
        options: the shared options (:class:`~rssm_mpc.planners.options.PlannerOptions`).

    Examples:
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.envs import PendulumEnv
        >>> env = PendulumEnv()
        >>> actor = TensorDictModule(lambda th: th.sin().clamp(-2, 2), in_keys=["th"], out_keys=["action"])
        >>> planner = PolicyPlanner(env, 1, policy_module=actor)
        >>> planner(env.reset(env.gen_params(batch_size=[3])))["action"].shape
        torch.Size([3, 1])
    """

    supports_discrete = False
    fixed = ("warm_start", "uncertainty")  # it imagines nothing

    def __init__(self, env, planning_horizon: int = 1, *, deterministic: bool = True, num_candidates: int = 1,
                 **options):  # fmt: skip
        if options.get("policy_module") is None:
            raise ValueError(
                "PolicyPlanner: needs a policy_module (the terminal value's actor); planner=policy plans with the "
                "run's learned actor (a learned model, continuous actions)"
            )
        options.update(warm_start=False, policy_samples=0)  # the actor proposes the one action, nothing is drawn
        super().__init__(env, planning_horizon, **options)
        self.policy_module = options["policy_module"]  # the base keeps a prior only with policy_samples
        self.deterministic = bool(deterministic)

    @property
    def imagined_steps(self) -> int:
        return 0

    @contextmanager
    def _mode(self):
        act = getattr(self.policy_module, "module", None)
        kept = getattr(act, "deterministic", None)
        if kept is None:
            yield
            return
        act.deterministic = self.deterministic
        try:
            yield
        finally:
            act.deterministic = kept

    @torch.no_grad()
    def plan(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        batch = tensordict.batch_size
        start = self.start_state(tensordict, 1)[..., 0]
        with self._mode():
            out = self.policy_module(start.clone())
        action = self.feasible(out.get(self.action_key).reshape(*batch, 1, 1, -1).to(self.space.center.dtype))
        return action[..., 0, 0, :].reshape(*batch, *self.space.shape), self.shifted(self.initial_plan(tensordict))
