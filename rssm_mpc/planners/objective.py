"""The imagined-return objective every planner ranks its candidates by."""

from __future__ import annotations

from typing import Callable, Sequence

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.modules.planners.common import _mask_post_done_reward

from rssm_mpc import keys


def imagined_return(
    rollout: TensorDictBase,
    gamma: float,
    reward_key: NestedKey = (keys.NEXT, keys.REWARD),
    done_keys: Sequence[NestedKey] = (),
    value_module: Callable[[TensorDictBase], TensorDictBase] | None = None,
    value_key: NestedKey = keys.VALUE,
    discounts: torch.Tensor | None = None,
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
    if discounts is None:
        discounts = gamma ** torch.arange(horizon, dtype=rewards.dtype, device=rewards.device)
    returns = (rewards * discounts[:horizon]).sum(-1)
    if value_module is not None:
        final = rollout[..., -1].get(keys.NEXT)
        value = value_module(final).get(value_key).reshape(returns.shape)
        if alive is not None:
            value = value * alive
        returns = returns + gamma**horizon * value
    return returns


def rankable(returns: torch.Tensor) -> torch.Tensor:
    """``returns`` with NaN and infinities replaced by ``-inf``: a diverged rollout never ranks as an elite.

    (A tiny negative stand-in, as some libraries use, ranks near the top when
    every reward is negative.)
    """
    return torch.where(torch.isfinite(returns), returns, torch.full_like(returns, -torch.inf))
