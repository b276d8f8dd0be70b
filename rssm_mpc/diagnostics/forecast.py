"""Monte-Carlo ensemble forecasts: the distribution of future observations, not one guess.

For chaotic or poorly known dynamics one open-loop prediction says little; the
reference recipe's advice is an ensemble forecast: many rollouts, and their
mean, variance and quantiles per step. Here the rollouts are every member of
the world model (one for a single RSSM, ``E`` for an ensemble) times
``samples`` latent draws: each draw filters the history through the posterior
and imagines the future through the prior, sampling both.
"""

from __future__ import annotations

from typing import Sequence

import torch

from rssm_mpc.diagnostics.compound_error import _episode_tensors

#: The quantiles a forecast reports by default (the 50% and 90% central intervals and the median).
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)


@torch.no_grad()
def _particles(model, obs: torch.Tensor, actions: torch.Tensor, starts: torch.Tensor, horizon: int, samples: int):
    """Predicted observations ``[members * samples, len(starts), horizon, obs_dim]`` from each start ``t0``
    (history ``obs[: t0 + 1]`` filtered, then ``actions[t0 : t0 + horizon]`` imagined)."""
    window = starts[:, None] + torch.arange(horizon, device=obs.device)
    future = actions[window]  # [S, H, act]
    preds = []
    for member in model.members():
        post = member.observe(obs.expand(samples, *obs.shape), actions.expand(samples, *actions.shape))
        h, s = post["det_states"][:, starts], post["stoch_states"][:, starts]  # [P, S, *]
        out = member.imagine(h, s, future.expand(samples, *future.shape), sample=True)
        preds.append(out["obs_preds"])
    return torch.cat(preds)


def _summary(particles: torch.Tensor, quantiles: Sequence[float]) -> dict[str, torch.Tensor]:
    q = torch.tensor(list(quantiles), dtype=particles.dtype, device=particles.device)
    return {
        "mean": particles.mean(0),
        "variance": particles.var(0, unbiased=particles.shape[0] > 1),
        "quantiles": torch.quantile(particles, q, dim=0),
    }


@torch.no_grad()
def forecast(
    model,
    observations: torch.Tensor,
    actions: torch.Tensor,
    future_actions: torch.Tensor,
    samples: int = 32,
    quantiles: Sequence[float] = QUANTILES,
) -> dict:
    """Forecast the observations that follow a history under a planned action sequence.

    Args:
        model: a learned world model (an :class:`~rssm_mpc.models.RSSM` or
            :class:`~rssm_mpc.models.RSSMEnsemble`).
        observations: ``[T, obs_dim]`` the observed history ``o_0 .. o_{T-1}``.
        actions: ``[T - 1, action_dim]`` the actions taken between them.
        future_actions: ``[H, action_dim]`` the actions to forecast under, from ``o_{T-1}`` on.
        samples: latent draws per member.
        quantiles: the quantile levels reported.

    Returns:
        ``mean``, ``variance`` ``[H, obs_dim]`` and ``quantiles`` ``[len(quantiles), H, obs_dim]`` of
        ``o_T .. o_{T+H-1}`` over the ``members * samples`` rollouts, ``levels`` (the quantile levels),
        ``rollouts`` (their number) and ``particles`` ``[members * samples, H, obs_dim]``.
    """
    if samples < 1:
        raise ValueError(f"forecast: samples must be >= 1, got {samples}")
    observations = torch.as_tensor(observations, dtype=torch.float32, device=model.device)
    actions = torch.as_tensor(actions, dtype=torch.float32, device=model.device).reshape(observations.shape[0] - 1, -1)
    future = torch.as_tensor(future_actions, dtype=torch.float32, device=model.device)
    future = future.reshape(future.shape[0], -1)
    if future.shape[0] < 1:
        raise ValueError("forecast: future_actions must hold at least one step")
    # One action sequence: the history's actions, then the future's (the last history step's action is the first).
    sequence = torch.cat([actions, future])
    start = torch.tensor([observations.shape[0] - 1], device=model.device)
    history = torch.cat([observations, observations[-1:].expand(future.shape[0], -1)])  # filtered up to start only
    particles = _particles(model, history, sequence, start, future.shape[0], samples)[:, 0]
    out = _summary(particles, quantiles)
    return {**out, "levels": list(quantiles), "rollouts": int(particles.shape[0]), "particles": particles}


@torch.no_grad()
def forecast_coverage(
    model,
    trajectories: Sequence,
    horizon: int = 15,
    warmup: int = 5,
    stride: int = 5,
    samples: int = 32,
    levels: Sequence[float] = (0.5, 0.9),
) -> dict:
    """How often the forecast's central intervals contain the truth, per horizon, on held-out episodes.

    From every start point (every ``stride`` steps after ``warmup``) of every episode the next
    ``horizon`` observations are forecast under the real actions; a level ``c``'s interval runs from the
    ``(1 - c) / 2`` to the ``(1 + c) / 2`` quantile of the rollouts. Calibrated forecasts contain the truth
    at rate ``c``.

    Returns:
        ``coverage``: ``{level: {k: rate}}`` (over start points and observation dimensions),
        ``width``: ``{level: {k: mean interval width}}`` (environment units, averaged over dimensions),
        ``starts``, ``rollouts``.
    """
    lows = [(1.0 - c) / 2 for c in levels]
    highs = [(1.0 + c) / 2 for c in levels]
    inside = {c: [] for c in levels}
    widths = {c: [] for c in levels}
    rollouts = 0
    for obs, act in (_episode_tensors(t) for t in trajectories):
        if obs.shape[0] < warmup + horizon + 1:
            continue
        obs, act = obs.to(model.device), act.to(model.device)
        starts = torch.arange(warmup, obs.shape[0] - horizon, stride, device=model.device)
        particles = _particles(model, obs, act, starts, horizon, samples)  # [R, S, H, D]
        rollouts = particles.shape[0]
        truth = obs[starts[:, None] + torch.arange(1, horizon + 1, device=model.device)]  # [S, H, D]
        q = torch.quantile(particles, torch.tensor(lows + highs, device=model.device), dim=0)
        for i, c in enumerate(levels):
            low, high = q[i], q[len(levels) + i]
            inside[c].append(((truth >= low) & (truth <= high)).float())
            widths[c].append((high - low).mean(-1))
    if not inside[levels[0]]:
        raise ValueError(f"forecast_coverage: every trajectory is shorter than warmup + horizon + 1 = "
                         f"{warmup + horizon + 1}")  # fmt: skip
    coverage, width = {}, {}
    for c in levels:
        hit = torch.cat(inside[c])  # [S, H, D]
        coverage[c] = {k + 1: float(hit[:, k].mean()) for k in range(horizon)}
        w = torch.cat(widths[c])
        width[c] = {k + 1: float(w[:, k].mean()) for k in range(horizon)}
    starts = int(torch.cat(inside[levels[0]]).shape[0])
    return {"coverage": coverage, "width": width, "starts": starts, "rollouts": rollouts}
