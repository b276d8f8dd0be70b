"""The policy prior alone: the terminal value's actor executed as the agent, with no imagined candidates.

The reference point of every planner that uses the actor (iCEM's and MPPI's proposals, the terminal value):
what planning adds is the return it gains over this one.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Callable

import torch
from tensordict import NestedKey, TensorDictBase

from rssm_mpc import keys
from rssm_mpc.planners.base import PLAN_KEY, PlannerBase


class PolicyPlanner(PlannerBase):
    """Execute ``policy_module``'s action at the current latent state: zero imagined steps per control step.

    Args:
        env: the imagination env (its action spec bounds the action; nothing is imagined in it).
        planning_horizon: kept for the planner interface (the warm start's length); 1 is enough.
        policy_module: reads the latent state entries, writes ``action_key`` (the terminal value's actor,
            :meth:`~rssm_mpc.models.LatentActorCritic.policy_module`). Required.
        deterministic: execute the actor's mean (its ``deterministic`` mode, for a module that has one, as the
            package's actors do); ``False``: a sample of it.
        policy_samples, num_candidates: the sampling planners' settings, accepted so that settings shared by every
            planner (a preset's) apply; unused, as the actor proposes the one action.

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

    def __init__(
        self,
        env,
        planning_horizon: int = 1,
        reward_key: NestedKey = (keys.NEXT, keys.REWARD),
        action_key: NestedKey = keys.ACTION,
        *,
        policy_module: Callable[[TensorDictBase], TensorDictBase] | None = None,
        deterministic: bool = True,
        policy_samples: int = 1,
        num_candidates: int = 1,
        gamma: float = 0.99,
        value_module: Callable[[TensorDictBase], TensorDictBase] | None = None,
        value_key: NestedKey = keys.VALUE,
        plan_key: NestedKey = PLAN_KEY,
        use_fast_path: bool = True,
        uncertainty=None,
        constraint=None,
    ):
        if policy_module is None:
            raise ValueError(
                "PolicyPlanner: needs a policy_module (the terminal value's actor); planner=policy plans with the "
                "run's learned actor (a learned model, continuous actions)"
            )
        super().__init__(
            env, planning_horizon, reward_key, action_key, gamma=gamma, warm_start=False,
            value_module=value_module, value_key=value_key, plan_key=plan_key, use_fast_path=use_fast_path,
            policy_module=policy_module, policy_samples=0, uncertainty=uncertainty, constraint=constraint,
        )  # fmt: skip
        self.policy_module = policy_module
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
        action = self.feasible(out.get(self.action_key).reshape(*batch, 1, 1, -1).to(self._center.dtype))
        return action[..., 0, 0, :].reshape(*batch, *self._action_shape), self.shifted(self.initial_plan(tensordict))
