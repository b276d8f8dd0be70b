"""Compound error: how a world model's open-loop predictions drift with the horizon.

For every held-out episode the posterior filters the real observations; from
many start points ``t0`` (every ``stride`` steps after ``warmup``) the prior is
rolled open-loop under the real actions, and the prediction of ``o_{t0+k}`` is
compared with the real one. The error *at horizon k* is the error of that
k-th prediction, not an average over the window ``1..k`` (which hides growth;
it is reported separately as ``window_mean_errors``).
"""

from __future__ import annotations

import math
import warnings
from typing import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase

from rssm_mpc import keys

#: A horizon is trusted while its error stays within this multiple of the 1-step error.
TRUST_FACTOR = 3.0


def _episode_tensors(episode) -> tuple[torch.Tensor, torch.Tensor]:
    if isinstance(episode, TensorDictBase):
        return episode.get(keys.OBSERVATION).float(), episode.get(keys.ACTION).float()
    obs = torch.as_tensor(np.asarray(episode["observations"]), dtype=torch.float32)
    act = torch.as_tensor(np.asarray(episode["actions"]), dtype=torch.float32)
    return obs, act.unsqueeze(-1) if act.dim() == 1 else act


def growth_rate(horizons: Sequence[int], errors: Sequence[float]) -> float:
    """Per-step multiplicative growth ``exp(slope)`` of a log-linear fit (NaN under 3 points)."""
    if len(horizons) < 3:
        return float("nan")
    slope = np.polyfit(np.asarray(horizons, float), np.log(np.asarray(errors, float) + 1e-12), 1)[0]
    return float(np.exp(slope))


def recommended_horizon(errors: dict[int, float], factor: float = TRUST_FACTOR) -> int:
    """The last horizon before the error first exceeds ``factor`` × the 1-step error.

    A NaN or infinite error counts as exceeding (it is never trusted).
    """
    horizons = sorted(errors)
    if not horizons:
        raise ValueError("recommended_horizon: no errors given")
    limit = factor * errors[horizons[0]]
    for h in horizons:
        if not errors[h] <= limit or not math.isfinite(errors[h]):
            return max(horizons[0], h - 1)
    return horizons[-1]


def error_bounds(single_step: float, growth: float, horizons: Sequence[int]) -> dict[str, dict[int, float]]:
    """The reference recipe's two curves of the H-step error from the 1-step error ``eps_1`` and growth ``L``.

    ``independent``: errors that add up independently, ``sqrt(H) eps_1``;
    ``lipschitz``: the worst case of Lipschitz dynamics, ``eps_1 (L^H - 1) / (L - 1)``
    (``eps_1 H`` at ``L = 1``), which saturates at ``eps_1 / (1 - L)`` when ``L < 1``.
    """
    def lipschitz(h):
        if abs(growth - 1.0) < 1e-12:
            return single_step * h
        return single_step * (growth**h - 1.0) / (growth - 1.0)

    return {
        "independent": {h: single_step * math.sqrt(h) for h in horizons},
        "lipschitz": {h: lipschitz(h) for h in horizons},
    }


def lipschitz_horizon(single_step: float, growth: float, factor: float = TRUST_FACTOR, limit: int = 10_000) -> int:
    """The longest horizon whose Lipschitz bound ``eps_1 (L^H - 1)/(L - 1)`` stays within ``factor * eps_1``.

    The recipe's Exercise 44.3.1: ``L = 1.25``, ``eps_1 = 0.04`` bounds the 6-step error by 0.450 and
    trusts 2 steps (``lipschitz_horizon(0.04, 1.25) == 2``). ``limit`` when the bound never crosses
    (``L < 1`` with ``1 / (1 - L) <= factor``).
    """
    if single_step < 0 or growth <= 0 or factor < 1:
        raise ValueError(
            f"lipschitz_horizon: need single_step >= 0, growth > 0, factor >= 1; got {single_step}, {growth}, {factor}"
        )
    for h in range(1, limit + 1):
        if error_bounds(1.0, growth, [h])["lipschitz"][h] > factor:
            return max(1, h - 1)
    return limit


def spearman(x: torch.Tensor, y: torch.Tensor) -> float:
    """Spearman rank correlation of two 1-D tensors (average ranks for ties); NaN under 3 points or no spread."""
    x, y = x.double().flatten(), y.double().flatten()
    if x.numel() < 3:
        return float("nan")

    def ranks(v):
        order = v.argsort()
        r = torch.empty_like(v)
        r[order] = torch.arange(v.numel(), dtype=v.dtype)
        # Ties get their average rank.
        values, inverse = torch.unique(v, return_inverse=True)
        if values.numel() < v.numel():
            sums = torch.zeros(values.numel(), dtype=v.dtype).index_add_(0, inverse, r)
            counts = torch.zeros(values.numel(), dtype=v.dtype).index_add_(0, inverse, torch.ones_like(r))
            r = (sums / counts)[inverse]
        return r - r.mean()

    a, b = ranks(x), ranks(y)
    denominator = a.norm() * b.norm()
    return float((a * b).sum() / denominator) if denominator > 0 else float("nan")


def spearman_interval(
    x: torch.Tensor, y: torch.Tensor, groups: torch.Tensor, level: float = 0.9, draws: int = 200, seed: int = 0
) -> tuple[float, float]:
    """A ``level`` interval of :func:`spearman` ``(x, y)`` from a bootstrap of ``groups`` (e.g. episodes).

    Predictions from one episode share its energy and its errors, so the pairs are not independent: each
    draw resamples the groups (with replacement, every pair of a drawn group in), and the interval is the
    draws' central ``level`` quantiles. Its own generator (``seed``) leaves the caller's random stream alone.
    NaN under two groups.
    """
    x, y, groups = x.flatten(), y.flatten(), groups.flatten()
    if not 0.0 < level < 1.0 or draws < 2:
        raise ValueError(f"spearman_interval: need 0 < level < 1 and draws >= 2, got {level}, {draws}")
    labels, members = torch.unique(groups, return_inverse=True)
    if labels.numel() < 2:
        return float("nan"), float("nan")
    rows = [torch.nonzero(members == g).flatten() for g in range(labels.numel())]
    generator = torch.Generator().manual_seed(seed)
    values = []
    for _ in range(draws):
        picked = torch.randint(labels.numel(), (labels.numel(),), generator=generator)
        index = torch.cat([rows[int(g)] for g in picked]).to(x.device)
        values.append(spearman(x[index], y[index]))
    values = torch.tensor(values, dtype=torch.float64)
    values = values[~values.isnan()]
    if values.numel() == 0:
        return float("nan"), float("nan")
    low, high = torch.quantile(values, torch.tensor([(1 - level) / 2, (1 + level) / 2], dtype=torch.float64))
    return float(low), float(high)


def _binned(signal: torch.Tensor, error: torch.Tensor, bins: int = 10) -> dict[str, list[float]]:
    """Mean signal and mean error in ``bins`` quantile bins of the signal (for the error-against-signal plot)."""
    order = signal.flatten().argsort()
    parts = [part for part in order.chunk(bins) if part.numel()]
    return {
        "signal": [float(signal.flatten()[p].mean()) for p in parts],
        "error": [float(error.flatten()[p].mean()) for p in parts],
    }


def _open_loop_starts(model, trajectories, max_horizon, warmup, stride, sample, device, owner):
    """The start points of open-loop predictions in each trajectory long enough: the episodes used, how many
    were skipped, and ``(h, s, actions, targets, origins, filtered)`` (the filtered states at the starts, the
    actions and true observations of the ``max_horizon`` steps after each, the observation at each start, and
    the filter's posterior probabilities at those steps, where the model gives them)."""
    episodes = [_episode_tensors(t) for t in trajectories]
    if not episodes:
        raise ValueError(f"{owner}: no trajectories given")
    needed = warmup + max_horizon + 1
    used = [(o, a) for o, a in episodes if o.shape[0] >= needed]
    skipped = len(episodes) - len(used)
    if skipped:
        warnings.warn(
            f"{owner}: skipped {skipped} of {len(episodes)} trajectories shorter "
            f"than warmup + max_horizon + 1 = {needed} steps",
            stacklevel=3,
        )
    if not used:
        raise ValueError(f"{owner}: every trajectory is shorter than warmup + max_horizon + 1 = {needed} steps")
    starts_h, starts_s, actions, targets, origins, filtered = [], [], [], [], [], []
    for obs, act in used:
        obs, act = obs.to(device), act.to(device)
        post = model.observe(obs[None], act[None], sample=sample)
        t0 = torch.arange(warmup, obs.shape[0] - max_horizon, stride, device=device)
        window = t0[:, None] + torch.arange(max_horizon, device=device)
        starts_h.append(post["det_states"][0, t0])
        starts_s.append(post["stoch_states"][0, t0])
        actions.append(act[window])
        targets.append(obs[window + 1])
        origins.append(obs[t0])
        if "posterior_probs" in post:
            filtered.append(post["posterior_probs"][0, window + 1])
    tensors = [torch.cat(x) for x in (starts_h, starts_s, actions, targets, origins)]
    return used, skipped, (*tensors, filtered if len(filtered) == len(used) else [])


#: The levels at which :func:`calibrate_errors` records the k-step error quantiles.
ERROR_LEVELS = tuple(round(0.01 * i, 2) for i in range(1, 100))


@torch.no_grad()
def calibrate_errors(model, trajectories: Sequence, max_horizon: int = 15, warmup: int = 5, stride: int = 5,
                     sample: bool = True) -> dict:  # fmt: skip
    """The model's own k-step errors on held-out episodes, per observation dimension: for each level of
    :data:`ERROR_LEVELS` and each horizon ``k = 1..max_horizon``, that quantile over the start points of
    ``|predicted - true|`` (environment units), as :func:`diagnose_compound_error` predicts them.

    Returns:
        ``{"levels": [...], "quantiles": [len(levels)][max_horizon][obs_dim], "samples": M}``: what a
        planner's tightened constraint reads (``constraint.tighten``).
    """
    device = getattr(model, "device", "cpu")
    _, _, (h, s, actions, targets, _, _) = _open_loop_starts(
        model, trajectories, max_horizon, warmup, stride, sample, device, "calibrate_errors")
    preds = model.imagine(h, s, actions, sample=sample)["obs_preds"]
    errors = (preds - targets).abs().double()  # [M, H, D]
    levels = torch.tensor(ERROR_LEVELS, dtype=torch.float64, device=errors.device)
    quantiles = torch.quantile(errors, levels, dim=0)  # [L, H, D]
    return {"levels": list(ERROR_LEVELS), "quantiles": quantiles.float().cpu().tolist(),
            "samples": int(errors.shape[0])}  # fmt: skip


@torch.no_grad()
def diagnose_compound_error(
    model,
    trajectories: Sequence,
    max_horizon: int = 15,
    warmup: int = 5,
    stride: int = 5,
    scale: torch.Tensor | None = None,
    sample: bool = True,
    device: torch.device | str | None = None,
) -> dict:
    """Open-loop prediction error against rollout horizon.

    Args:
        model: a world model with ``observe`` and ``imagine`` (an
            :class:`~rssm_mpc.models.RSSM`).
        trajectories: held-out episodes: tensordicts (``observation``,
            ``action``) or dicts with ``"observations"`` and ``"actions"``.
        max_horizon: longest open-loop rollout.
        warmup: real steps filtered before the first start point.
        stride: steps between start points within an episode.
        scale: per-dimension scale for the normalised errors (default: the
            std of the given observations).
        sample: sample the posterior while filtering and the prior during the
            rollout (as in training and as the planner's imagination does), or
            take their modes.
        device: where to run (default: the model's device).

    Returns:
        ``mean_errors`` (normalised error at step k: per observation
        dimension, the RMSE over start points divided by that dimension's
        scale, averaged over dimensions; a dict keyed by horizon),
        ``std_errors`` (std over start points of each start's normalised
        RMS error), ``growth_rate``,
        ``recommended_max_horizon``, ``single_step_rmse`` (the reference
        recipe's keys, on the normalised error); the same in environment units
        as ``mean_errors_raw`` / ``std_errors_raw`` / ``single_step_rmse_raw``;
        ``window_mean_errors`` (the recipe's metric: RMSE over steps 1..k);
        ``baseline_mean_errors`` (predicting "no change" from the start);
        ``samples_per_horizon``, ``episodes_used``, ``episodes_skipped``;
        ``confidence``: per confidence signal of the imagined steps, and for a
        learned model ``filter_residual`` (the error of the observation decoded
        from the filtered state at the start, in the same normalised units: known
        when the prediction starts, the same for every k), ``spearman`` ``{k:
        rank correlation with the prediction's error}``, ``spearman_pooled``,
        ``median`` and ``binned`` (the error by the signal's deciles).
    """
    if max_horizon < 1 or warmup < 0 or stride < 1:
        raise ValueError(
            f"diagnose_compound_error: need max_horizon >= 1, warmup >= 0, stride >= 1; "
            f"got {max_horizon}, {warmup}, {stride}"
        )
    device = device if device is not None else getattr(model, "device", "cpu")
    used, skipped, (h, s, actions, targets, origins, filtered) = _open_loop_starts(
        model, trajectories, max_horizon, warmup, stride, sample, device, "diagnose_compound_error")
    all_obs = torch.cat([o for o, _ in used])
    scale = all_obs.std(0).clamp(min=1e-6) if scale is None else torch.as_tensor(scale, dtype=torch.float32)
    scale = scale.to(device)
    signals = sorted(getattr(model, "confidence_signals", ()))
    # The filter's own error on the observation at each start (known there): a learned model's estimate of the
    # present, which every prediction from that start inherits.
    residual = None
    if getattr(model, "learned", False):
        residual = filter_residual(model, model.decode(h, s)[None], origins, scale)  # [M], in the errors' units
    imagined = model.imagine(h, s, actions, sample=sample, **({"confidence": True} if signals else {}))
    preds = imagined["obs_preds"]

    def errors(pred):
        """Per horizon: pooled error [H] and per-start error [M, H]."""
        diff = (pred - targets) / scale  # [M, H, D]
        pooled = diff.pow(2).mean(0).sqrt().mean(-1)  # per-dimension RMSE / std, averaged
        per_start = diff.pow(2).mean(-1).sqrt()
        raw = pred - targets
        return pooled, per_start, raw.pow(2).mean((0, 2)).sqrt(), raw.pow(2).mean(-1).sqrt()

    norm, norm_each, raw, raw_each = errors(preds)
    base, _, _, _ = errors(origins[:, None].expand_as(targets))
    # The reference recipe's metric: RMSE over the whole window 1..k.
    sq = ((preds - targets) / scale).pow(2).mean(0)  # [H, D]
    counts = torch.arange(1, max_horizon + 1, device=device)[:, None]
    window = (sq.cumsum(0) / counts).sqrt().mean(-1)

    horizons = list(range(1, max_horizon + 1))

    def by_h(x):
        return {k: float(x[k - 1]) for k in horizons}

    mean_errors, std_errors = by_h(norm), by_h(norm_each.std(0, unbiased=False))
    growth = growth_rate(horizons, [mean_errors[k] for k in horizons])
    named = [(name, imagined[name][..., 0]) for name in signals]  # [M, H] each
    if residual is not None:
        named.append(("filter_residual", residual[:, None].expand_as(norm_each)))
    mean_raw, std_raw = by_h(raw), by_h(raw_each.std(0, unbiased=False))
    window_mean, base_mean = by_h(window), by_h(base)
    latent = latent_divergence(model, imagined, filtered, by_h) if filtered else None
    return {
        "mean_errors": mean_errors,
        "std_errors": std_errors,
        "growth_rate": growth,
        "recommended_max_horizon": recommended_horizon(mean_errors),
        "single_step_rmse": mean_errors[1],
        "mean_errors_raw": mean_raw,
        "std_errors_raw": std_raw,
        "single_step_rmse_raw": mean_raw[1],
        "window_mean_errors": window_mean,
        "baseline_mean_errors": base_mean,
        "samples_per_horizon": int(norm_each.shape[0]),
        "episodes_used": len(used),
        "episodes_skipped": skipped,
        # Frames: one scale per pixel, all the same; their number and value, not 12,288 copies.
        "normalisation_scale": scale.cpu().tolist() if scale.numel() <= 1024 else
        {"dims": int(scale.numel()), "min": float(scale.min()), "max": float(scale.max())},
        "max_horizon": max_horizon,
        "warmup": warmup,
        "stride": stride,
        "reference_curves": error_bounds(mean_errors[1], growth, horizons),
        "confidence": {name: _ranking(signal, norm_each, horizons) for name, signal in named},
        "latent": latent,
    }


def _ranking(signal: torch.Tensor, error: torch.Tensor, horizons: Sequence[int]) -> dict:
    """How well a confidence ``signal`` ``[M, H]`` ranks the predictions by their true ``error`` ``[M, H]``."""
    return {
        "spearman": {k: spearman(signal[:, k - 1], error[:, k - 1]) for k in horizons},
        "spearman_pooled": spearman(signal, error),
        "median": {k: float(signal[:, k - 1].median()) for k in horizons},
        "binned": _binned(signal, error),
    }


def latent_divergence(model, imagined: dict, filtered: list, by_h) -> dict | None:
    """The open-loop error in latent space: ``KL(posterior_{t0+k} || prior_k)`` in nats (summed over the
    categoricals), the filtered state's distribution (which saw ``o_{t0+k}``) against the one imagined ``k``
    steps from ``t0`` without it; its mean and std over start points per ``k``, growth rate and recommended
    horizon (the rule of the observation errors). ``None`` for a model whose imagined states have another
    shape than its filter's (an ensemble's members) or that has no categorical prior."""
    states = imagined.get("det_states")
    if states is None or not hasattr(model, "prior"):
        return None
    posterior = torch.cat(filtered)  # [M, H, C, K]
    prior = model.prior(states, sample=False).probs
    if prior.shape != posterior.shape:
        return None
    kl = (posterior * (posterior.clamp_min(1e-12).log() - prior.clamp_min(1e-12).log())).sum((-1, -2))  # [M, H]
    means = by_h(kl.mean(0))
    horizons = sorted(means)
    return {"kl": means, "kl_std": by_h(kl.std(0, unbiased=False)),
            "growth_rate": growth_rate(horizons, [means[k] for k in horizons]),
            "recommended_max_horizon": recommended_horizon(means)}  # fmt: skip


def filter_residual(
    model, nowcast: torch.Tensor, obs: torch.Tensor, scale: torch.Tensor | None = None
) -> torch.Tensor:
    """How far the model's filtered state is from the observation it has just filtered: the RMS over the
    observation dimensions of ``mean(nowcast) - obs``, in the model's standardised units (or divided by
    ``scale`` ``[obs_dim]``, as the compound-error diagnostic's errors are).

    ``nowcast`` ``[R, *batch, obs_dim]``: the observation decoded from ``R`` draws of the filtered state
    (any number of members and latent draws; ``R = 1`` for one); ``obs`` ``[*batch, obs_dim]``. Returns
    ``[*batch]``. The observation is known when the forecast (or the plan) starts, so this needs no future:
    a filter that misreads the present starts every prediction from the wrong state, and on in-distribution
    data it is what most of a short forecast's error comes from (docs/uncertainty.md).
    """
    if scale is not None:
        return ((nowcast.mean(0) - obs) / scale).pow(2).mean(-1).sqrt()
    normalize = getattr(model, "normalize_observation", lambda x: x)
    return (normalize(nowcast).mean(0) - normalize(obs)).pow(2).mean(-1).sqrt()


@torch.no_grad()
def confidence_values(
    model, trajectories: Sequence, horizon: int = 1, warmup: int = 5, sample: bool = True
) -> dict[str, torch.Tensor]:
    """Each confidence signal of ``model`` over ``horizon``-step open-loop predictions from every step
    (after ``warmup``) of ``trajectories``, and the predictions' errors (:data:`ONE_STEP_ERROR`: RMS over the
    observation dimensions, in the model's standardised units): ``{name: [starts, horizon]}``."""
    signals = sorted(getattr(model, "confidence_signals", ()))
    if not signals:
        raise ValueError(f"{type(model).__name__} gives no confidence signal to calibrate")
    device = getattr(model, "device", "cpu")
    values = {name: [] for name in signals}
    for obs, act in (_episode_tensors(t) for t in trajectories):
        if obs.shape[0] < warmup + horizon + 1:
            continue
        obs, act = obs.to(device), act.to(device)
        post = model.observe(obs[None], act[None], sample=sample)
        t0 = torch.arange(warmup, obs.shape[0] - horizon, device=device)
        window = t0[:, None] + torch.arange(horizon, device=device)
        out = model.imagine(post["det_states"][0, t0], post["stoch_states"][0, t0], act[window], sample=sample,
                            confidence=True)  # fmt: skip
        for name in signals:
            values[name].append(out[name][..., 0])
        # The prediction's own error (standardised units, RMS over the dimensions): what "predicted within its
        # confidence" is measured against once the outcome is seen.
        diff = model.normalize_observation(out["obs_preds"]) - model.normalize_observation(obs[window + 1])
        values.setdefault(ONE_STEP_ERROR, []).append(diff.pow(2).mean(-1).sqrt())
    if not values[signals[0]]:
        raise ValueError(
            f"confidence_values: every trajectory is shorter than warmup + horizon + 1 = {warmup + horizon + 1}"
        )
    return {name: torch.cat(v) for name, v in values.items()}


#: The calibration entry of the one-step prediction error (standardised RMS), beside the confidence signals.
ONE_STEP_ERROR = "one_step_error"


def calibrate_confidence(
    model, trajectories: Sequence, quantile: float = 0.99, horizon: int = 1, warmup: int = 5, sample: bool = True
) -> dict[str, float]:
    """Set ``model.calibration``: per confidence signal, its ``quantile`` over held-out in-distribution
    predictions (:func:`confidence_values`, steps ``1..horizon``), and the same quantile of the predictions'
    errors (:data:`ONE_STEP_ERROR`); a prediction is *confident* while every calibrated signal stays within
    its threshold, and was *right* when its error, once seen, stays within the error's. Returns the thresholds
    (saved with the checkpoint)."""
    if not 0.0 < quantile <= 1.0:
        raise ValueError(f"calibrate_confidence: quantile must be in (0, 1], got {quantile!r}")
    values = confidence_values(model, trajectories, horizon, warmup, sample)
    thresholds = {name: float(torch.quantile(v.flatten().double(), quantile)) for name, v in values.items()}
    model.calibration = thresholds
    return thresholds


def summarize_profile(profile: dict, horizons: Sequence[int] = (1, 5, 10, 15)) -> str:
    """A few human-readable lines about a :func:`diagnose_compound_error` result."""
    lines = [
        f"compound error over {profile['samples_per_horizon']} start points "
        f"({profile['episodes_used']} episodes, {profile['episodes_skipped']} skipped)",
        f"  growth rate {profile['growth_rate']:.3f}x/step, recommended max horizon "
        f"{profile['recommended_max_horizon']}, 1-step normalised RMSE {profile['single_step_rmse']:.4f}",
    ]
    for k in horizons:
        if k in profile["mean_errors"]:
            lines.append(
                f"  h={k:>2}: normalised RMSE {profile['mean_errors'][k]:.4f} ± {profile['std_errors'][k]:.4f} "
                f"(no-change baseline {profile['baseline_mean_errors'][k]:.4f}), "
                f"raw {profile['mean_errors_raw'][k]:.4f}"
            )
    for name, entry in sorted((profile.get("confidence") or {}).items()):
        ks = [k for k in horizons if k in entry["spearman"]]
        ranks = ", ".join(f"k={k} {entry['spearman'][k]:.2f}" for k in ks)
        lines.append(f"  {name}: Spearman rank correlation with the prediction's error {ranks}")
    latent = profile.get("latent")
    if latent:
        kl = latent["kl"]
        shown = ", ".join(f"k={k} {kl[k]:.2f}" for k in horizons if k in kl)
        lines.append(f"  latent KL(posterior || open-loop prior), nats: {shown}; growth rate "
                     f"{latent['growth_rate']:.3f}x/step, recommended max horizon {latent['recommended_max_horizon']}")
    return "\n".join(lines)
