"""Learning a policy and its value in imagination (Dreamer-style), for the planner's terminal value."""

from __future__ import annotations

import math
import time
from typing import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from rssm_mpc import keys
from rssm_mpc.models.rollout import latent_rollout
from rssm_mpc.models.value import LatentActorCritic


@torch.no_grad()
def posterior_states(model, episodes: Sequence[TensorDictBase]) -> tuple[torch.Tensor, torch.Tensor]:
    """Filter every episode once: ``(h, s)`` of every real step, ``[frames, det]`` and ``[frames, stoch]``."""
    hs, ss = [], []
    by_length: dict[int, list[TensorDictBase]] = {}
    for ep in episodes:
        by_length.setdefault(ep.shape[0], []).append(ep)
    for group in by_length.values():
        obs = torch.stack([ep.get(keys.OBSERVATION) for ep in group]).float().to(model.device)
        act = torch.stack([ep.get(keys.ACTION) for ep in group]).float().to(model.device)
        post = model.observe(obs, act, sample=False)
        hs.append(post["det_states"].reshape(-1, post["det_states"].shape[-1]))
        ss.append(post["stoch_states"].reshape(-1, post["stoch_states"].shape[-1]))
    return torch.cat(hs), torch.cat(ss)


def lambda_returns(rewards: torch.Tensor, values: torch.Tensor, gamma: float, lam: float) -> torch.Tensor:
    """TD(λ) returns. ``rewards [N, H]``, ``values [N, H+1]`` (V of z_0..z_H) -> ``[N, H]``."""
    horizon = rewards.shape[1]
    out = []
    last = values[:, -1]
    for k in reversed(range(horizon)):
        last = rewards[:, k] + gamma * ((1 - lam) * values[:, k + 1] + lam * last)
        out.append(last)
    return torch.stack(out[::-1], 1)


def _update(model, actor_critic, h, s, horizon, discounts, gamma, lam, entropy_weight, grad_clip, target_tau,
            actor_opt, critic_opt) -> dict[str, torch.Tensor]:  # fmt: skip
    """One update of the actor (through the model's imagined dynamics) and of the critic, from starts ``h, s``;
    returns its scalars (on the device: no host sync)."""
    log_stds = []

    def policy(h, s):
        action, log_std = actor_critic.act(h, s)
        log_stds.append(log_std)
        return action

    rollout = latent_rollout(model, h, s, horizon, policy=policy)
    h_all = torch.cat([h[:, None], rollout["det_states"]], 1)  # [N, H+1, *]
    s_all = torch.cat([s[:, None], rollout["stoch_states"]], 1)
    rewards = rollout["reward_preds"][..., 0]
    target_values = actor_critic.value(h_all, s_all, target=True)[..., 0]
    returns = lambda_returns(rewards, target_values, gamma, lam)  # [N, H]
    scale = actor_critic.value_scale
    entropy = torch.stack(log_stds, 1)
    actor_loss = -((returns * discounts).mean() + entropy_weight * scale * (entropy * discounts).mean()) / scale
    actor_opt.zero_grad(set_to_none=True)
    actor_loss.backward()
    torch.nn.utils.clip_grad_norm_(actor_critic.actor.parameters(), grad_clip)
    actor_opt.step()

    prediction = actor_critic.critic(torch.cat([h_all[:, :-1], s_all[:, :-1]], -1).detach())[..., 0]
    critic_loss = ((prediction - returns.detach() / scale).pow(2) * discounts).mean()
    critic_opt.zero_grad(set_to_none=True)
    critic_loss.backward()
    torch.nn.utils.clip_grad_norm_(actor_critic.critic.parameters(), grad_clip)
    critic_opt.step()
    actor_critic.update_target(target_tau)

    values = {
        "actor_loss": actor_loss.detach(),
        "critic_loss": critic_loss.detach(),
        "imagined_return": returns[:, 0].detach().mean(),
        "value": (prediction[:, 0].detach() * scale).mean(),
    }
    return values


def _record(sums: dict, update: int, count: int) -> dict[str, float]:
    """The mean of ``count`` updates' scalars, ending at ``update``; a non-finite one stops training, named."""
    record = {k: float(v) / count for k, v in sums.items()}
    diverged = sorted(k for k, v in record.items() if not math.isfinite(v))
    if diverged:
        raise FloatingPointError(
            f"actor-critic training diverged by update {update}: {', '.join(diverged)} not finite "
            f"(mean over updates {update - count + 1}-{update}). Lower value.actor_lr or "
            "value.critic_lr, or check the world model (its one-step error and imagined rewards)"
        )
    record["update"] = update
    return record


def train_actor_critic(
    model,
    actor_critic: LatentActorCritic,
    start_h: torch.Tensor,
    start_s: torch.Tensor,
    updates: int = 1000,
    horizon: int = 15,
    batch_size: int = 256,
    gamma: float = 0.99,
    lam: float = 0.95,
    actor_lr: float = 3e-4,
    critic_lr: float = 3e-4,
    entropy_weight: float = 1e-3,
    target_tau: float = 0.05,
    grad_clip: float = 100.0,
    logger=None,
    log_every: int = 50,
    progress: bool = True,
    log_prefix: str = "value",
    *,
    start_update: int = 0,
    history: Sequence[dict[str, float]] = (),
    optimizer_states: dict | None = None,
    on_record: Callable[[int, list[dict[str, float]], dict], None] | None = None,
) -> list[dict[str, float]]:
    """Actor-critic in the (frozen) world model's imagination.

    From latent states of real steps, the actor is rolled out ``horizon``
    steps in the model; the critic regresses TD(λ) returns (bootstrapped
    from a slow target critic); the actor maximises them by backpropagating
    through the model's dynamics (Dreamer), with a small entropy bonus.

    Args:
        model: the trained world model (its weights are not changed).
        actor_critic: the networks to train.
        start_h, start_s: ``[M, *]`` latent states to start from
            (:func:`posterior_states` of the training data).
        updates, horizon, batch_size: optimisation budget.
        gamma, lam: discount and λ of the returns.
        actor_lr, critic_lr, entropy_weight, target_tau, grad_clip: optimiser settings.
        logger: a torchrl logger (or ``None``); scalars are logged as ``<log_prefix>/<name>``.
        start_update: updates already done (a resumed run continues with update ``start_update + 1``;
            a multiple of ``log_every``, where a record was written), with the ``history`` of records so
            far and the ``optimizer_states`` (``{"actor": ..., "critic": ...}``) given to ``on_record``.
        on_record: called as ``on_record(update, history, optimizer_states)`` after each record (where a
            job saves its resumable state).

    Raises:
        FloatingPointError: a loss, the imagined return or the value was not finite (checked every
            ``log_every`` updates, named).

    Returns:
        A record every ``log_every`` updates: ``update``, ``actor_loss``,
        ``critic_loss``, ``imagined_return`` (mean λ-return at the start),
        ``value`` (mean critic value).
    """
    if updates <= 0 or horizon <= 0 or batch_size <= 0:
        raise ValueError(
            f"value.updates, value.horizon and value.batch_size must be positive, "
            f"got {updates}, {horizon}, {batch_size}"
        )
    frozen = [p for p in model.parameters() if p.requires_grad]
    for p in frozen:
        p.requires_grad_(False)
    if not 0 <= start_update <= updates or (start_update % log_every and start_update != updates):
        raise ValueError(
            f"start_update must be a multiple of log_every={log_every} in [0, {updates}], got {start_update}"
        )
    actor_opt = torch.optim.Adam(actor_critic.actor.parameters(), lr=actor_lr)
    critic_opt = torch.optim.Adam(actor_critic.critic.parameters(), lr=critic_lr)
    if optimizer_states is not None:
        actor_opt.load_state_dict(optimizer_states["actor"])
        critic_opt.load_state_dict(optimizer_states["critic"])
    discounts = gamma ** torch.arange(horizon, device=start_h.device, dtype=torch.float32)
    history = list(history)
    sums: dict[str, float] = {}
    start_time = time.perf_counter()
    try:
        desc = log_prefix.replace("value", "actor-critic", 1)
        for update in tqdm(range(start_update + 1, updates + 1), desc=desc, disable=not progress, unit="upd"):
            idx = torch.randint(0, start_h.shape[0], (batch_size,), device=start_h.device)
            values = _update(model, actor_critic, start_h[idx], start_s[idx], horizon, discounts, gamma, lam,
                             entropy_weight, grad_clip, target_tau, actor_opt, critic_opt)  # fmt: skip
            for k, v in values.items():
                sums[k] = sums.get(k, 0.0) + v
            if update % log_every == 0 or update == updates:
                count = log_every if update % log_every == 0 else update % log_every
                record = _record(sums, update, count)
                record["elapsed_s"] = time.perf_counter() - start_time
                history.append(record)
                sums = {}
                if logger is not None:
                    for k, v in record.items():
                        if k != "update":
                            logger.log_scalar(f"{log_prefix}/{k}", v, step=update)
                if on_record is not None:
                    on_record(update, history, {"actor": actor_opt.state_dict(), "critic": critic_opt.state_dict()})
    finally:
        for p in frozen:
            p.requires_grad_(True)
    actor_critic.eval()
    return history
