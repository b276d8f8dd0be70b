"""The one imagination rollout every user of a world model shares.

Planning (:meth:`~rssm_mpc.models.LatentDynamicsModel.imagine`), the
actor-critic that learns the terminal value, and latent overshooting all roll
a model's prior forward from latent states; they differ only in where the
actions come from (a given sequence, or a policy of the current state) and in
what they keep. :func:`latent_rollout` is that loop, written once, with
gradients wherever the caller has them on.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable

import torch

if TYPE_CHECKING:
    from rssm_mpc.models.base import LatentDynamicsModel

#: A policy of the latent state: ``(h [*B, det], s [*B, stoch]) -> action [*B, action_dim]``.
LatentPolicy = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def latent_rollout(
    model: "LatentDynamicsModel",
    h: torch.Tensor,
    s: torch.Tensor,
    horizon: int,
    actions: torch.Tensor | None = None,
    policy: LatentPolicy | None = None,
    sample: bool = True,
    rewards: bool = True,
    priors: bool = False,
    last_transition: bool = True,
) -> dict[str, torch.Tensor]:
    """Roll ``model``'s prior open-loop for ``horizon`` steps from ``(h, s)``.

    Step ``k`` reads the state ``z_k = (h_k, s_k)`` and the action ``a_k``
    (``actions[..., k, :]``, or ``policy(h_k, s_k)``), predicts the reward
    ``r_k`` (and, for a model that predicts it, the termination logit) of
    that action, then steps ``h_{k+1} = sequence_step(h_k, s_k, a_k)`` and
    draws ``s_{k+1}`` from ``prior(h_{k+1})``.

    Args:
        model: any :class:`~rssm_mpc.models.LatentDynamicsModel`.
        h, s: ``[*B, det]``, ``[*B, stoch]`` start states (or any batch shape
            that broadcasts to the actions').
        horizon: steps ``H``.
        actions: ``[*B, H, action_dim]``; or ``None`` with a ``policy``.
        policy: ``(h, s) -> action``, called at every step (its gradients
            flow through the model's dynamics: Dreamer's actor update).
        sample: sample the prior (True) or take its mode.
        rewards: predict the rewards (and termination logits).
        priors: also return the prior's logits at each landing step.
        last_transition: take the transition after the last action (needed
            for the last state; a planner without a terminal value skips it).

    Returns:
        ``reward_preds`` ``[*B, H, 1]`` (with ``rewards``),
        ``termination_logits`` ``[*B, H, 1]`` (models that predict it),
        ``det_states`` / ``stoch_states`` ``[*B, H, *]``: ``z_1 .. z_H`` (only
        ``z_1 .. z_{H-1}`` without ``last_transition``), ``prior_logits``
        ``[*B, H, C, K]`` (with ``priors``) and ``actions`` ``[*B, H,
        action_dim]`` (with a ``policy``).
    """
    if (actions is None) == (policy is None):
        raise ValueError("latent_rollout: give exactly one of actions and policy")
    if actions is not None:
        batch = actions.shape[:-2]
        h, s = h.expand(*batch, h.shape[-1]), s.expand(*batch, s.shape[-1])
    termination = rewards and model.predicts_termination
    out: dict[str, list[torch.Tensor]] = {"reward_preds": [], "termination_logits": [], "det_states": [],
                                          "stoch_states": [], "prior_logits": [], "actions": []}  # fmt: skip
    for k in range(horizon):
        a = actions[..., k, :] if actions is not None else policy(h, s)
        if policy is not None:
            out["actions"].append(a)
        if rewards:
            out["reward_preds"].append(model.reward(h, s, a))
        if termination:
            out["termination_logits"].append(model.termination_logit(h, s, a))
        if not last_transition and k == horizon - 1:
            break
        h = model.sequence_step(h, s, a)
        prior = model.prior(h, sample)
        s = prior.sample
        out["det_states"].append(h)
        out["stoch_states"].append(s)
        if priors:
            out["prior_logits"].append(prior.logits)
    time_dim = {"prior_logits": -3}
    return {key: torch.stack(values, time_dim.get(key, -2)) for key, values in out.items() if values}
