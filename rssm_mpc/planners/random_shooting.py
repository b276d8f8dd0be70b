"""Random shooting: one round of sampled action sequences, the best one executed."""

from __future__ import annotations

from typing import Callable

import torch
from tensordict import NestedKey, TensorDictBase

from rssm_mpc import keys
from rssm_mpc.planners.base import PLAN_KEY, PlannerBase, check_positive_int
from rssm_mpc.planners.objective import rankable


class RandomShootingPlanner(PlannerBase):
    """Sample ``num_candidates`` sequences once, score them in imagination, execute the best one's first action.

    No refinement and no warm start: the baseline every iterative planner
    must beat. Continuous actions are drawn from a Gaussian around the
    action range's centre (std ``init_std``, default 1) and clamped to the
    bounds; discrete actions uniformly. Draw for draw the samples of one
    :class:`~rssm_mpc.planners.CEMPlanner` iteration with ``top_k=1``,
    ``return_best=True`` and no warm start.

    Args:
        env: a batch-unlocked torchrl env to imagine in.
        planning_horizon: length of each sequence.
        num_candidates: sequences sampled.
        reward_key, action_key: the imagined reward entry and the action entry written.
        gamma: discount of imagined rewards.
        init_std: std of the continuous sampling Gaussian (action units).
        value_module, value_key: optional terminal value (see :class:`PlannerBase`).
        plan_key: where the (centre) plan is left for the next call, as every planner does.
        use_fast_path: call ``env.imagine`` when the env has it.
        policy_module, policy_samples: a policy prior proposing that many of the sequences (continuous actions;
            see :class:`~rssm_mpc.planners.PlannerBase`).

    Examples:
        >>> from torchrl.envs import PendulumEnv
        >>> env = PendulumEnv()
        >>> planner = RandomShootingPlanner(env, planning_horizon=5, num_candidates=50)
        >>> planner(env.reset(env.gen_params(batch_size=[2])))["action"].shape
        torch.Size([2, 1])
    """

    def __init__(
        self,
        env,
        planning_horizon: int,
        num_candidates: int,
        reward_key: NestedKey = (keys.NEXT, keys.REWARD),
        action_key: NestedKey = keys.ACTION,
        *,
        gamma: float = 0.99,
        init_std: float | None = None,
        value_module: Callable[[TensorDictBase], TensorDictBase] | None = None,
        value_key: NestedKey = keys.VALUE,
        plan_key: NestedKey = PLAN_KEY,
        use_fast_path: bool = True,
        policy_module: Callable[[TensorDictBase], TensorDictBase] | None = None,
        policy_samples: int = 0,
        uncertainty=None,
        constraint=None,
    ):
        check_positive_int("RandomShootingPlanner", num_candidates=num_candidates)
        if policy_samples >= num_candidates:
            raise ValueError(
                f"RandomShootingPlanner: policy_samples={policy_samples} must be below num_candidates={num_candidates}"
            )
        super().__init__(
            env, planning_horizon, reward_key, action_key, gamma=gamma, warm_start=False,
            value_module=value_module, value_key=value_key, plan_key=plan_key, use_fast_path=use_fast_path,
            policy_module=policy_module, policy_samples=policy_samples, uncertainty=uncertainty, constraint=constraint,
        )  # fmt: skip
        self.num_candidates = num_candidates
        self.init_std = self.sampling_settings(init_std)[0]

    @property
    def imagined_steps(self) -> int:
        return (self.num_candidates + self.policy_samples) * self.planning_horizon

    @torch.no_grad()
    def plan(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        batch = tensordict.batch_size
        n, horizon = self.num_candidates, self.planning_horizon
        centre = self.initial_plan(tensordict)  # [*B, H, dim]
        start = self.start_state(tensordict, n)
        if self.discrete:
            index = self.sample_discrete(centre, n)  # [*B, N, H]
            returns = rankable(self.evaluate(start, self.discrete_actions(index)))
            best = returns.topk(1, dim=-1).indices  # [*B, 1]
            first = index.gather(-2, best[..., None].expand(*batch, 1, horizon))[..., 0, 0]
            return self.discrete_actions(first), self.shifted(centre)
        noise = torch.randn(*batch, n, horizon, centre.shape[-1], device=centre.device, dtype=centre.dtype)
        candidates = self.feasible(centre.unsqueeze(-3) + self.init_std * noise)
        candidates = self.with_policy_candidates(candidates, self.policy_candidates(start))
        returns = rankable(self.evaluate(start, self.as_actions(candidates)))
        best = returns.topk(1, dim=-1).indices  # [*B, 1]
        plan = candidates.gather(-3, best[..., None, None].expand(*batch, 1, *candidates.shape[-2:]))[..., 0, :, :]
        return plan[..., 0, :].reshape(*batch, *self._action_shape), self.shifted(centre)
