"""Monte-Carlo ensemble forecasts: the distribution of future observations, not one guess.

For chaotic or poorly known dynamics one open-loop prediction says little; the
reference recipe's advice is an ensemble forecast: many rollouts, and their
mean, variance and quantiles per step. Here the rollouts are every member of
the world model (one for a single RSSM, ``E`` for an ensemble) times
``samples`` latent draws: each draw filters the history through the posterior
and imagines the future through the prior, sampling both (``latent_draws="both"``);
``"posterior"`` samples the filter only and imagines each draw's state forward
with the prior's mode, and ``"prior"`` filters with the posterior's mode and
samples the prior only. Those two are for studies of where the spread comes
from: the model was trained on sampled latents, and their forecasts err several
times more than the default's (docs/uncertainty.md).

The rollouts' spread is not a calibrated probability (the members are few and
trained on the same data; the latent noise is the model's, not the world's):
:func:`calibrate_forecast` fits, on held-out episodes, per horizon, observation
dimension and level, the factor by which the rollouts' standard deviation must
be widened or narrowed to hold the truth at the level's rate (split conformal
prediction with normalised residuals, Angelopoulos & Bates 2021), and
``forecast(..., calibration=)`` and ``forecast_coverage(..., calibration=)``
use it. Check it on other episodes than those it was fitted on: the rate holds
for episodes like the calibration set, not for states it never saw.
"""

from __future__ import annotations

import math
import warnings
from typing import Sequence

import torch

from rssm_mpc.diagnostics.compound_error import _episode_tensors, spearman, spearman_interval

#: The quantiles a forecast reports by default (the 50% and 90% central intervals and the median).
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
#: Which latents a forecast's draws sample (the others take their mode): see the module's docstring.
LATENT_DRAWS = ("both", "posterior", "prior")


def _check_fit(calibration: dict | None, latent_draws: str, where: str) -> None:
    """A calibration scales the spread of the draws it was fitted on: refuse it for other draws."""
    fitted = (calibration or {}).get("latent_draws", "both")  # fits before the setting drew both
    if calibration is not None and fitted != latent_draws:
        raise ValueError(f"{where}: the calibration was fitted with latent_draws={fitted!r}, not {latent_draws!r}")


def _check_draws(latent_draws: str, where: str) -> tuple[bool, bool]:
    """``(sample the posterior, sample the prior)`` of a ``latent_draws`` setting."""
    if latent_draws not in LATENT_DRAWS:
        raise ValueError(f"{where}: latent_draws must be one of {', '.join(LATENT_DRAWS)}, got {latent_draws!r}")
    return latent_draws in ("both", "posterior"), latent_draws in ("both", "prior")


@torch.no_grad()
def _particles(model, obs: torch.Tensor, actions: torch.Tensor, starts: torch.Tensor, horizon: int, samples: int,
               latent_draws: str = "both"):  # fmt: skip
    """Predicted observations ``[members * samples, len(starts), horizon, obs_dim]`` from each start ``t0``
    (history ``obs[: t0 + 1]`` filtered, then ``actions[t0 : t0 + horizon]`` imagined), and the same draws'
    decoded filtered states at the starts ``[members * samples, len(starts), obs_dim]`` (their estimate of
    ``obs[t0]``, which is known: :func:`filter_residual`)."""
    posterior, prior = _check_draws(latent_draws, "forecast")
    window = starts[:, None] + torch.arange(horizon, device=obs.device)
    future = actions[window]  # [S, H, act]
    preds, nowcasts = [], []
    for member in model.members():
        post = member.observe(obs.expand(samples, *obs.shape), actions.expand(samples, *actions.shape),
                              sample=posterior)  # fmt: skip
        h, s = post["det_states"][:, starts], post["stoch_states"][:, starts]  # [P, S, *]
        out = member.imagine(h, s, future.expand(samples, *future.shape), sample=prior)
        preds.append(out["obs_preds"])
        nowcasts.append(member.decode(h, s))
    return torch.cat(preds), torch.cat(nowcasts)


def analog_features(model, nowcast: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
    """What a forecast's expected error looks up its analogs by (:func:`calibrate_forecast`): the observation
    just filtered and the filter's misreading of it, ``[*batch, 2 * obs_dim]`` (standardised units).

    ``nowcast`` ``[R, *batch, obs_dim]`` the observation decoded from ``R`` draws of the filtered state, ``obs``
    ``[*batch, obs_dim]`` (as :func:`filter_residual`, whose value is the RMS of the second half)."""
    normalize = getattr(model, "normalize_observation", lambda x: x)
    seen = normalize(obs)
    return torch.cat([seen, normalize(nowcast).mean(0) - seen], -1)


def _residual_of(features: torch.Tensor) -> torch.Tensor:
    """:func:`filter_residual` from :func:`analog_features` (the RMS of their second half)."""
    return features[..., features.shape[-1] // 2 :].pow(2).mean(-1).sqrt()


def _start_points(model, trajectories: Sequence, horizon: int, warmup: int, stride: int, samples: int,
                  latent_draws: str = "both"):  # fmt: skip
    """Per episode long enough: the particles ``[R, S, H, D]`` from its start points, the truth ``[S, H, D]``,
    the filter's residual at the start points ``[S]`` and their :func:`analog_features` ``[S, 2 D]``."""
    found = False
    for obs, act in (_episode_tensors(t) for t in trajectories):
        if obs.shape[0] < warmup + horizon + 1:
            continue
        found = True
        obs, act = obs.to(model.device), act.to(model.device)
        starts = torch.arange(warmup, obs.shape[0] - horizon, stride, device=model.device)
        particles, nowcast = _particles(model, obs, act, starts, horizon, samples, latent_draws)
        truth = obs[starts[:, None] + torch.arange(1, horizon + 1, device=model.device)]
        features = analog_features(model, nowcast, obs[starts])
        yield particles, truth, _residual_of(features), features
    if not found:
        raise ValueError(f"forecast: every trajectory is shorter than warmup + horizon + 1 = {warmup + horizon + 1}")


def _spread(particles: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The rollouts' mean and standard deviation over dim 0 (floored, so that one rollout still has a scale)."""
    std = particles.std(0, unbiased=False) if particles.shape[0] > 1 else torch.zeros_like(particles[0])
    return particles.mean(0), std.clamp_min(1e-6)


def spread_skill_reference(
    particles: torch.Tensor, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """A forecast whose truth is one of its own rollouts: its spread and its error, ``[*starts, H]`` each.

    ``particles`` ``[R, *starts, H, D]`` (standardised units, ``R >= 2``). For each start one rollout, drawn
    with ``generator``, stands in for the truth and the other ``R - 1`` are the forecast; returned are their
    spread (standard deviation, RMS over ``D``) and their mean's error. The Spearman correlation between the
    two is how well these spreads would rank the errors were the forecast calibrated (the truth exchangeable
    with the rollouts: the "perfect ensemble" of weather forecasting's spread-skill studies). Where the spreads
    vary little from start to start it is low: a calibrated forecast cannot rank errors its spreads do not
    tell apart. A real forecast can exceed it (its errors follow its spread more closely than a calibrated
    forecast's draws would) or fall short of it (its spread varies for reasons its errors do not).
    """
    rollouts = particles.shape[0]
    if rollouts < 2:
        raise ValueError("spread_skill_reference: needs at least two rollouts")
    pick = torch.randint(rollouts, particles.shape[1:-2], generator=generator, device=particles.device)
    held = (torch.arange(rollouts, device=particles.device).view(-1, *[1] * pick.dim()) == pick)[..., None, None]
    held = held.expand_as(particles)
    truth = torch.where(held, particles, torch.zeros_like(particles)).sum(0)
    others = torch.where(held, torch.zeros_like(particles), particles)
    mean = others.sum(0) / (rollouts - 1)
    spread = (torch.where(held, torch.zeros_like(particles), particles - mean).pow(2).sum(0) / (rollouts - 1)).mean(-1)
    spread = spread.sqrt()
    return spread, (mean - truth).pow(2).mean(-1).sqrt()


def _decile_ratio(values: torch.Tensor) -> dict[int, float]:
    """``{k: 90th / 10th percentile}`` of ``values [S, H]`` over the start points: how much they vary."""
    q = torch.quantile(values.double(), torch.tensor([0.1, 0.9], dtype=torch.float64, device=values.device), dim=0)
    return {k + 1: float(q[1, k] / q[0, k]) if float(q[0, k]) > 0 else math.inf for k in range(values.shape[1])}


def _intervals(particles: torch.Tensor, levels: Sequence[float], calibration: dict | None) -> dict:
    """``{level: (low, high)}`` central intervals over the rollouts (dim 0): the raw quantiles, or with a
    :func:`calibrate_forecast` result the calibrated ``mean +- factor * std``."""
    if calibration is None:
        edges = [(1.0 - c) / 2 for c in levels] + [(1.0 + c) / 2 for c in levels]
        q = torch.quantile(particles, torch.tensor(edges, dtype=particles.dtype, device=particles.device), dim=0)
        return {c: (q[i], q[len(levels) + i]) for i, c in enumerate(levels)}
    mean, std = _spread(particles)
    factors = torch.as_tensor(calibration["factors"], dtype=particles.dtype, device=particles.device)  # [L, H, D]
    horizon = mean.shape[-2]
    if horizon > factors.shape[1] or mean.shape[-1] != factors.shape[2]:
        raise ValueError(
            f"forecast calibration: fitted for {factors.shape[1]} steps of {factors.shape[2]} observation "
            f"dimensions; this forecast has {horizon} steps of {mean.shape[-1]}"
        )
    out = {}
    for c in levels:
        if c not in calibration["levels"]:
            raise ValueError(f"forecast calibration: level {c} was not fitted (fitted: {calibration['levels']})")
        half = factors[calibration["levels"].index(c), :horizon] * std
        out[c] = (mean - half, mean + half)
    return out


@torch.no_grad()
def calibrate_forecast(
    model,
    trajectories: Sequence,
    horizon: int = 15,
    warmup: int = 5,
    stride: int = 5,
    samples: int = 32,
    levels: Sequence[float] = (0.5, 0.9),
    latent_draws: str = "both",
    analogs: int = 10,
) -> dict:
    """Fit the forecast's interval widths on held-out episodes (split conformal, normalised residuals).

    From every start point of every episode (as :func:`forecast_coverage`) the score of a true observation is
    ``|y - mean| / std`` over the rollouts; a level ``c``'s factor, per horizon ``k`` and dimension ``d``, is
    the ``ceil((n + 1) c)``-th smallest of the ``n`` scores (the largest when that rank exceeds ``n``), so that
    ``mean +- factor * std`` holds the truth of a new exchangeable start point with probability at least ``c``.

    Returns:
        a JSON-serialisable dict: ``levels``, ``factors`` ``[len(levels)][horizon][obs_dim]``, ``starts`` (the
        start points fitted on), ``samples``, ``horizon``, ``latent_draws``, and ``expected_error``: the
        weights of each step's expected error from the filter's residual and the forecast's spread
        (:func:`expected_error`, fitted on the same start points); pass it as ``calibration=`` to
        :func:`forecast` and :func:`forecast_coverage` (with the same ``samples`` and ``latent_draws``).
        With ``analogs`` (the number of neighbours; ``0``: none) also ``analogs``: the fitted start points'
        :func:`analog_features` and errors, and per step the weights by which the expected error also reads
        the errors of the ``analogs`` fitted start points most like a new one (:func:`expected_error`). They
        need start points from at least two episodes (each fitted point's analogs come from the other
        episodes, as a new episode's would); ``stride=1`` gives them the most.
    """
    if not isinstance(analogs, int) or isinstance(analogs, bool) or analogs < 0:
        raise ValueError(f"calibrate_forecast: analogs must be an integer >= 0, got {analogs!r}")
    levels = [float(c) for c in levels]
    if any(not 0.0 < c < 1.0 for c in levels):
        raise ValueError(f"calibrate_forecast: levels must lie in (0, 1), got {levels}")
    _check_draws(latent_draws, "calibrate_forecast")
    scores, residuals, spreads, errors, features, episodes = [], [], [], [], [], []
    normalize = getattr(model, "normalize_observation", lambda x: x)
    for particles, truth, residual, feature in _start_points(model, trajectories, horizon, warmup, stride, samples,
                                                             latent_draws):  # fmt: skip
        mean, std = _spread(particles)
        scores.append((truth - mean).abs() / std)
        spread, error = _spread_and_error(normalize(particles), normalize(truth))
        residuals.append(residual), spreads.append(spread), errors.append(error), features.append(feature)
        episodes.append(torch.full(residual.shape, len(episodes), device=residual.device))
    scores = torch.cat(scores)
    if not bool(torch.isfinite(scores).all()):
        raise FloatingPointError("calibrate_forecast: the model's forecasts are not finite on these episodes")
    scores = scores.sort(0).values  # [n, H, D]
    n = scores.shape[0]
    factors = []
    for c in levels:
        rank = math.ceil((n + 1) * c - 1e-9)  # the tolerance keeps (n + 1) c = 27.000000000000004 at 27
        if rank > n:
            warnings.warn(
                f"calibrate_forecast: {n} start points are too few for a {c:.0%} interval with its guarantee "
                f"(it needs at least {math.ceil(c / (1 - c) - 1e-9)}); using the largest score",
                stacklevel=2,
            )
            rank = n
        factors.append(scores[rank - 1])
    factors = torch.stack(factors)
    residual, spread, error = torch.cat(residuals), torch.cat(spreads), torch.cat(errors)
    fit = {"levels": levels, "factors": factors.cpu().tolist(), "starts": n, "samples": samples, "horizon": horizon,
           "latent_draws": latent_draws, "expected_error": _fit_expected_error(residual, spread, error)}  # fmt: skip
    if analogs:
        found = _fit_analogs(fit, residual, spread, error, torch.cat(features), torch.cat(episodes), analogs)
        if found is not None:
            fit["analogs"] = found
    return fit


def _spread_and_error(z: torch.Tensor, truth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """From standardised particles ``[R, S, H, D]`` and truth ``[S, H, D]``: each start point's spread and its
    mean's error ``[S, H]`` (RMS over the observation dimensions)."""
    mean, std = _spread(z)
    return std.pow(2).mean(-1).sqrt(), (mean - truth).pow(2).mean(-1).sqrt()


#: The mixing weights tried by the expected error's fit (:func:`calibrate_forecast`).
_MIXES = 101


def _fit_expected_error(residual: torch.Tensor, spread: torch.Tensor, error: torch.Tensor) -> dict:
    """Per horizon ``k``, the weights ``a_k, b_k >= 0`` of ``expected error = sqrt(a_k r^2 + b_k s_k^2)`` (``r``
    the filter's residual at the start, ``s_k`` the forecast's spread at step ``k``: the error already there
    when the forecast starts and the one it predicts it adds, in quadrature), fitted by least squares on the
    logarithms of the errors (a ratio error, so that the many small errors count as much as the few large
    ones): the mix ``w = a r~^2 / (a r~^2 + b s~^2)`` (``~``: divided by the median) over a grid of ``_MIXES``
    values in [0, 1], the scale in closed form for each. ``residual_share``: each step's ``w``, the residual's
    share of the squared expected error at the median residual and spread."""
    residual, spread, error = residual.double(), spread.double(), error.double().clamp_min(1e-12)
    r_med = residual.median().clamp_min(1e-12)
    mixes = torch.linspace(0.0, 1.0, _MIXES, dtype=torch.float64, device=residual.device)[:, None]  # [W, 1]
    a, b, shares = [], [], []
    for k in range(spread.shape[1]):
        s_med = spread[:, k].median().clamp_min(1e-12)
        r2, s2 = (residual / r_med).pow(2), (spread[:, k] / s_med).pow(2)  # [n]
        log_model = 0.5 * (mixes * r2 + (1 - mixes) * s2).clamp_min(1e-24).log()  # [W, n]
        offset = (error[:, k].log() - log_model).mean(1, keepdim=True)  # the best log scale per mix
        loss = (error[:, k].log() - log_model - offset).pow(2).mean(1)
        best = int(loss.argmin())
        scale2 = float(torch.exp(2 * offset[best, 0]))
        w = float(mixes[best, 0])
        shares.append(w)
        a.append(scale2 * w / float(r_med) ** 2)
        b.append(scale2 * (1 - w) / float(s_med) ** 2)
    return {"residual_weight": a, "spread_weight": b, "residual_share": shares}


def _analog_log_error(analogs: dict, features: torch.Tensor, groups: torch.Tensor | None = None) -> torch.Tensor:
    """The mean log error ``[*batch, H]`` of the ``analogs["neighbours"]`` fitted start points nearest to each of
    ``features`` ``[*batch, 2 D]`` (Euclidean; the residual half divided by its fitted spread). With ``groups``
    (the queries are the fitted points themselves: ``[n]`` episode ids) a point's own episode is left out."""
    dtype, device = torch.float64, features.device
    scale = torch.as_tensor(analogs["scale"], dtype=dtype, device=device)
    library = torch.as_tensor(analogs["features"], dtype=dtype, device=device) / scale
    log_error = torch.as_tensor(analogs["log_error"], dtype=dtype, device=device)  # [n, H]
    queries = features.reshape(-1, features.shape[-1]).to(dtype) / scale
    out = []
    for i in range(0, queries.shape[0], 1024):  # chunks keep the distance matrix small
        dist = torch.cdist(queries[i : i + 1024], library)
        if groups is not None:
            same = groups[i : i + 1024, None] == torch.as_tensor(analogs["episode"], device=device)[None]
            dist = dist.masked_fill(same, math.inf)
        near = dist.topk(analogs["neighbours"], dim=1, largest=False).indices
        out.append(log_error[near].mean(1))
    return torch.cat(out).reshape(*features.shape[:-1], log_error.shape[1])


def _fit_analogs(fit: dict, residual, spread, error, features, episodes, neighbours: int) -> dict | None:
    """The analogs' part of the expected error (:func:`calibrate_forecast`'s ``analogs``), or ``None`` (with a
    warning) where the fitted start points are too few for it."""
    others = [int((episodes != e).sum()) for e in episodes.unique()]
    if len(others) < 2 or min(others) < neighbours:
        warnings.warn(
            f"calibrate_forecast: start points of {len(others)} episode(s) are too few for analogs={neighbours} "
            "(each fitted point's analogs come from the other episodes); the expected error reads no analogs",
            stacklevel=4,  # the caller of calibrate_forecast (through torch.no_grad's wrapper)
        )
        return None
    d = features.shape[-1] // 2
    scale = torch.cat([torch.ones(d, dtype=torch.float64, device=features.device),
                       features[:, d:].double().std(0).clamp_min(1e-6)])  # fmt: skip
    log_error = error.double().clamp_min(1e-12).log()
    analogs = {"neighbours": neighbours, "scale": scale.cpu().tolist(), "features": features.cpu().tolist(),
               "log_error": log_error.cpu().tolist(), "episode": episodes.cpu().tolist()}  # fmt: skip
    # Each fitted point's analogs from the other episodes (as a new episode's would be), then per step
    # log error = c0 + c1 log(the residual-and-spread estimate) + c2 (the analogs' mean log error), least squares.
    looked_up = _analog_log_error(analogs, features, episodes)
    log_q = _quadrature(fit, residual.double(), spread.double()).clamp_min(1e-12).log()
    weights = []
    for k in range(error.shape[1]):
        design = torch.stack([torch.ones_like(log_q[:, k]), log_q[:, k], looked_up[:, k]], 1)
        weights.append(torch.linalg.lstsq(design, log_error[:, k : k + 1]).solution[:, 0].cpu().tolist())
    analogs["weights"] = weights
    return analogs


def _quadrature(calibration: dict, residual: torch.Tensor, spread: torch.Tensor) -> torch.Tensor:
    """``sqrt(a_k r^2 + b_k s_k^2)`` ``[*batch, H]`` with the fit's weights."""
    weights = calibration.get("expected_error")
    if weights is None:
        raise ValueError("forecast calibration: this fit holds no expected-error weights (fit it again with "
                         "calibrate_forecast)")  # fmt: skip
    horizon = spread.shape[-1]
    a = torch.as_tensor(weights["residual_weight"][:horizon], dtype=spread.dtype, device=spread.device)
    b = torch.as_tensor(weights["spread_weight"][:horizon], dtype=spread.dtype, device=spread.device)
    if a.shape[0] < horizon:
        raise ValueError(f"forecast calibration: expected-error weights fitted for {a.shape[0]} steps, not {horizon}")
    return (a * residual[..., None].pow(2) + b * spread.pow(2)).sqrt()


def expected_error(
    calibration: dict, residual: torch.Tensor, spread: torch.Tensor, features: torch.Tensor | None = None
) -> torch.Tensor:
    """The forecast's expected error per step (standardised units, RMS over the observation dimensions), with
    the weights a :func:`calibrate_forecast` result fitted on held-out episodes.

    ``residual`` ``[*batch]`` (:func:`filter_residual`), ``spread`` ``[*batch, H]`` (the rollouts' standard
    deviation, standardised, RMS over the dimensions). Without analogs in the fit it is ``q_k = sqrt(a_k r^2 +
    b_k s_k^2)``: the error already there when the forecast starts and the one its spread says it adds. With
    them (the default fit) it is ``exp(c0 + c1 log q_k + c2 m_k)``, ``m_k`` the mean log error at step ``k`` of
    the fitted start points nearest to this one by ``features`` ``[*batch, 2 D]`` (:func:`analog_features`:
    where the state is and how the filter misread it; needed then): the analog ensemble of weather
    forecasting (Delle Monache et al. 2013), which finds where this model errs more or less than its spread
    says. Returns ``[*batch, H]``. A fit from before this estimate existed holds no weights: refit it."""
    quadrature = _quadrature(calibration, residual, spread)
    analogs = calibration.get("analogs")
    if analogs is None:
        return quadrature
    if features is None:
        raise ValueError("expected_error: this fit reads analogs; pass the start points' features "
                         "(rssm_mpc.diagnostics.analog_features)")  # fmt: skip
    horizon = spread.shape[-1]
    c = torch.as_tensor(analogs["weights"][:horizon], dtype=torch.float64, device=spread.device)  # [H, 3]
    looked_up = _analog_log_error(analogs, features)[..., :horizon]
    log_q = quadrature.double().clamp_min(1e-12).log()
    return (c[:, 0] + c[:, 1] * log_q + c[:, 2] * looked_up).exp().to(spread.dtype)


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
    calibration: dict | None = None,
    levels: Sequence[float] = (0.5, 0.9),
    latent_draws: str = "both",
) -> dict:
    """Forecast the observations that follow a history under a planned action sequence.

    Args:
        model: a learned world model (an :class:`~rssm_mpc.models.RSSM` or
            :class:`~rssm_mpc.models.RSSMEnsemble`).
        observations: ``[T, obs_dim]`` the observed history ``o_0 .. o_{T-1}``.
        actions: ``[T - 1, action_dim]`` the actions taken between them.
        future_actions: ``[H, action_dim]`` the actions to forecast under, from ``o_{T-1}`` on.
        samples: latent draws per member.
        latent_draws: which latents the draws sample, ``"both"`` | ``"posterior"`` | ``"prior"`` (the
            others take their mode; module docstring).
        quantiles: the quantile levels reported.
        calibration: a :func:`calibrate_forecast` result: the central ``intervals`` are then the calibrated
            ``mean +- factor * std`` (else the raw quantiles of the rollouts).
        levels: the central intervals reported.

    Returns:
        ``mean``, ``variance`` ``[H, obs_dim]`` and ``quantiles`` ``[len(quantiles), H, obs_dim]`` of
        ``o_T .. o_{T+H-1}`` over the ``members * samples`` rollouts, ``levels`` (the quantile levels),
        ``intervals`` (``{level: (low, high)}``, ``[H, obs_dim]`` each), ``calibrated`` (whether they are),
        ``rollouts`` (their number), ``particles`` ``[members * samples, H, obs_dim]``, ``spread`` ``[H]``
        (the rollouts' standard deviation, standardised, RMS over the dimensions), ``filter_residual`` (a
        float: :func:`filter_residual` at ``o_{T-1}``), ``analog_features`` ``[2 * obs_dim]``
        (:func:`analog_features` at ``o_{T-1}``) and, with a calibration, ``expected_error`` ``[H]``
        (:func:`expected_error`: what the mean is expected to err by, standardised units).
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
    _check_fit(calibration, latent_draws, "forecast")
    particles, nowcast = _particles(model, history, sequence, start, future.shape[0], samples, latent_draws)
    particles = particles[:, 0]
    out = _summary(particles, quantiles)
    intervals = _intervals(particles, [float(c) for c in levels], calibration)
    normalize = getattr(model, "normalize_observation", lambda x: x)
    spread = _spread(normalize(particles))[1].pow(2).mean(-1).sqrt()  # [H]
    features = analog_features(model, nowcast[:, 0], observations[-1])
    residual = _residual_of(features)
    extra = {}
    if calibration is not None and "expected_error" in calibration:  # fits from before it have no weights
        extra["expected_error"] = expected_error(calibration, residual, spread, features)
    return {**out, "levels": list(quantiles), "intervals": intervals, "calibrated": calibration is not None,
            "rollouts": int(particles.shape[0]), "particles": particles, "spread": spread,
            "filter_residual": float(residual), "analog_features": features, **extra}  # fmt: skip


@torch.no_grad()
def forecast_coverage(
    model,
    trajectories: Sequence,
    horizon: int = 15,
    warmup: int = 5,
    stride: int = 5,
    samples: int = 32,
    levels: Sequence[float] = (0.5, 0.9),
    calibration: dict | None = None,
    latent_draws: str = "both",
    points: bool = False,
) -> dict:
    """How often the forecast's central intervals contain the truth, per horizon, on held-out episodes.

    From every start point (every ``stride`` steps after ``warmup``) of every episode the next
    ``horizon`` observations are forecast under the real actions; a level ``c``'s interval runs from the
    ``(1 - c) / 2`` to the ``(1 + c) / 2`` quantile of the rollouts, or, with ``calibration`` (a
    :func:`calibrate_forecast` result, fitted on *other* episodes), is the calibrated one. Calibrated
    forecasts contain the truth at rate ``c``. ``latent_draws`` as :func:`forecast`.

    Returns:
        ``coverage``: ``{level: {k: rate}}`` (over start points and observation dimensions),
        ``width``: ``{level: {k: mean interval width}}`` (environment units, averaged over dimensions),
        ``ranking``: ``{k: Spearman}`` between each start point's forecast spread and its forecast mean's
        error (both in the model's standardised units, RMS over the observation dimensions: does a wider
        forecast err more?), ``ranking_interval``: ``{k: (low, high)}``, its 90% interval from a
        bootstrap of the episodes (:func:`~rssm_mpc.diagnostics.spearman_interval`: the start points of
        one episode are not independent; NaN for one episode), ``ranking_if_calibrated``: the same were
        the truth one of the forecast's own rollouts (:func:`spread_skill_reference`: how well these
        spreads would rank the errors of a calibrated forecast), ``spread`` and ``error``: ``{k: median}``
        of the spread and the error,
        ``spread_range`` and ``error_range``: ``{k: ratio}`` of their 90th to their 10th percentiles,
        ``ranking_between_members`` and ``ranking_within_members``: ``{k: Spearman}`` against the same error
        of the spread's two parts (the law of total variance): ``between``, the members' disagreement (the
        spread of the members' own mean forecasts over their ``samples`` draws: the epistemic part), NaN for
        one member; ``within``, the members' mean spread of their own draws (the latent randomness each
        member predicts), NaN for one draw; each with its ``_interval`` as ``ranking_interval``.
        ``ranking_filter_residual`` (and ``_interval``): the same for :func:`filter_residual` at the start
        point (known when the forecast starts), ``filter_residual`` its median; with a calibration that holds
        them, ``ranking_expected_error`` (and ``_interval``) for :func:`expected_error` and
        ``expected_error_ratio``: ``{k: median of error / expected error}`` (1 where its scale holds).
        ``starts``, ``rollouts``, ``calibrated``; with ``points``, ``points``: ``spread`` and ``error``
        ``[starts, horizon]``, ``episode`` and ``filter_residual`` ``[starts]`` and ``analog_features``
        ``[starts, 2 * obs_dim]`` tensors, each start point's own (to rank one forecast's errors by another's
        spread, or by another fit's expected error: the same start points in the same order for the same
        episodes).
    """
    _check_draws(latent_draws, "forecast_coverage")
    _check_fit(calibration, latent_draws, "forecast_coverage")
    levels = [float(c) for c in levels]
    inside = {c: [] for c in levels}
    widths = {c: [] for c in levels}
    spreads, errors, references, between, within, episode, residuals, features = [], [], [], [], [], [], [], []
    members = len(model.members())
    normalize = getattr(model, "normalize_observation", lambda x: x)
    rollouts = 0
    picks = torch.Generator(device=model.device).manual_seed(0)  # the reference's draws leave the caller's alone
    for particles, truth, residual, feature in _start_points(model, trajectories, horizon, warmup, stride, samples,
                                                             latent_draws):  # fmt: skip
        rollouts = particles.shape[0]
        features.append(feature)
        for c, (low, high) in _intervals(particles, levels, calibration).items():
            inside[c].append(((truth >= low) & (truth <= high)).float())
            widths[c].append((high - low).mean(-1))
        z = normalize(particles)
        spread, error = _spread_and_error(z, normalize(truth))
        spreads.append(spread)  # [S, H]
        episode.append(torch.full(truth.shape[:1], len(episode)))
        errors.append(error)
        residuals.append(residual)  # [S]
        if rollouts > 1:
            references.append(torch.stack(spread_skill_reference(z, picks)))  # [2, S, H]
        per_member = z.reshape(members, rollouts // members, *z.shape[1:])  # the rollouts are member-major
        between.append(per_member.mean(1).var(0, unbiased=False).mean(-1).sqrt())
        within.append(per_member.var(1, unbiased=False).mean(0).mean(-1).sqrt())
    coverage, width = {}, {}
    for c in levels:
        hit = torch.cat(inside[c])  # [S, H, D]
        coverage[c] = {k + 1: float(hit[:, k].mean()) for k in range(horizon)}
        w = torch.cat(widths[c])
        width[c] = {k + 1: float(w[:, k].mean()) for k in range(horizon)}
    starts = int(torch.cat(inside[levels[0]]).shape[0])
    spread, error = torch.cat(spreads), torch.cat(errors)
    ranking = {k + 1: spearman(spread[:, k], error[:, k]) for k in range(horizon)}
    episode = torch.cat(episode)
    interval = {k + 1: spearman_interval(spread[:, k], error[:, k], episode) for k in range(horizon)}
    own = torch.cat(references, 1) if references else None  # one rollout has no spread
    if_calibrated = {k + 1: spearman(own[0, :, k], own[1, :, k]) if references else math.nan for k in range(horizon)}
    parts = {}
    for name, values, defined in (("between", between, members > 1), ("within", within, rollouts > members)):
        values = torch.cat(values)
        parts[f"ranking_{name}_members"] = {
            k + 1: spearman(values[:, k], error[:, k]) if defined else math.nan for k in range(horizon)
        }
        parts[f"ranking_{name}_members_interval"] = {
            k + 1: spearman_interval(values[:, k], error[:, k], episode) if defined else (math.nan, math.nan)
            for k in range(horizon)
        }
    residual, features = torch.cat(residuals), torch.cat(features)
    for name, signal in (("filter_residual", residual[:, None].expand_as(error)),
                         ("expected_error", expected_error(calibration, residual, spread, features)
                          if calibration is not None and "expected_error" in calibration else None)):  # fmt: skip
        if signal is None:
            continue
        parts[f"ranking_{name}"] = {k + 1: spearman(signal[:, k], error[:, k]) for k in range(horizon)}
        parts[f"ranking_{name}_interval"] = {
            k + 1: spearman_interval(signal[:, k], error[:, k], episode) for k in range(horizon)
        }
        if name == "expected_error":
            ratio = error / signal.clamp_min(1e-12)
            parts["expected_error_ratio"] = {k + 1: float(ratio[:, k].median()) for k in range(horizon)}
    parts["filter_residual"] = float(residual.median())
    return {"coverage": coverage, "width": width, "ranking": ranking, "ranking_interval": interval,
            "ranking_if_calibrated": if_calibrated,
            "spread": {k + 1: float(spread[:, k].median()) for k in range(horizon)},
            "error": {k + 1: float(error[:, k].median()) for k in range(horizon)},
            "spread_range": _decile_ratio(spread), "error_range": _decile_ratio(error), **parts,
            "starts": starts, "rollouts": rollouts, "calibrated": calibration is not None,
            **({"points": {"spread": spread, "error": error, "episode": episode, "filter_residual": residual,
                           "analog_features": features}} if points else {})}  # fmt: skip
