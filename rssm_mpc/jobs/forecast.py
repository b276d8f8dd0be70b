"""``scripts/forecast.py``'s job: a Monte-Carlo forecast of a saved model, its fan chart and its coverage."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from rssm_mpc import keys
from rssm_mpc.data import load_dataset, split_episodes
from rssm_mpc.diagnostics import calibrate_forecast, forecast, forecast_coverage
from rssm_mpc.diagnostics.forecast import LATENT_DRAWS
from rssm_mpc.jobs.build import resolve_device, seed_everything, set_threads
from rssm_mpc.jobs.checks import positive_int
from rssm_mpc.jobs.diagnose import check_data_fits_model
from rssm_mpc.jobs.rundir import heldout_data_of_run, refuse_existing, resolve_checkpoints, write_json
from rssm_mpc.models import load_checkpoint
from rssm_mpc.plotting import plot_forecast


def run_forecast(cfg: DictConfig, run_dir: Path) -> dict:
    """Forecast ``horizon`` steps of episode ``episode`` from step ``start``; write ``forecast.json`` and
    ``forecast.png``; with ``coverage``, the 50% and 90% intervals' coverage per horizon on every episode.

    Calibrated intervals (:func:`~rssm_mpc.diagnostics.calibrate_forecast`): with ``calibrate`` (and
    ``coverage``) they are fitted on the even-numbered episodes and their coverage, beside the raw one, is
    measured on the odd-numbered ones; the fit is written to ``forecast.json`` (``calibration``). With
    ``calibration=<a forecast.json>`` that fit is used instead (the fan chart's intervals too) and coverage is
    measured on every episode: the check on other data (another held-out set, other states)."""
    for name in ("horizon", "samples", "coverage_horizon", "stride", "fit_stride"):
        positive_int(cfg, name)
    if cfg.latent_draws not in LATENT_DRAWS:
        raise ValueError(f"latent_draws={cfg.latent_draws!r}: allowed {', '.join(LATENT_DRAWS)}")
    positive_int(cfg, "warmup", allow_zero=True)
    positive_int(cfg, "start", allow_zero=True)
    device = resolve_device(cfg.device)
    ckpt_path, _ = resolve_checkpoints(cfg.checkpoint, None)
    data_path = heldout_data_of_run(ckpt_path.parent) if cfg.data == "auto" else Path(cfg.data).expanduser()
    run_dir = Path(run_dir)
    refuse_existing(run_dir, ("forecast.json",))
    fitted = _read_calibration(Path(cfg.calibration).expanduser(), cfg) if cfg.calibration is not None else None
    fit = cfg.calibrate and cfg.coverage and fitted is None
    set_threads(cfg.threads)
    seed_everything(cfg.seed)
    model, meta = load_checkpoint(ckpt_path, device)
    if not getattr(model, "learned", False):
        raise ValueError(f"checkpoint={ckpt_path}: a known-dynamics model has nothing to forecast with uncertainty")
    data, provenance = load_dataset(data_path)
    check_data_fits_model(model, meta, data, provenance, data_path)
    episodes = split_episodes(data)
    if not 0 <= cfg.episode < len(episodes):
        raise ValueError(f"episode={cfg.episode}: the data holds episodes 0..{len(episodes) - 1}")
    episode = episodes[cfg.episode]
    steps = episode.shape[0]
    if cfg.start + cfg.horizon >= steps:
        raise ValueError(
            f"start={cfg.start} + horizon={cfg.horizon} must stay inside episode {cfg.episode} ({steps} steps): "
            f"start + horizon <= {steps - 1}"
        )
    obs, act = episode.get(keys.OBSERVATION).float(), episode.get(keys.ACTION).float().reshape(steps, -1)
    settings = dict(horizon=cfg.coverage_horizon, warmup=cfg.warmup, stride=cfg.stride, samples=cfg.samples,
                    latent_draws=cfg.latent_draws)  # fmt: skip
    checked = episodes
    if fit:
        if len(episodes) < 2:
            raise ValueError(
                f"calibrate=true fits on half of the episodes and checks on the other half; {data_path} holds "
                f"{len(episodes)} (calibrate=false, or more held-out episodes)"
            )
        # Fitted for the fan chart's horizon too, on the even-numbered episodes; checked on the others.
        fitted = calibrate_forecast(model, episodes[0::2], **{**settings, "stride": cfg.fit_stride,
                                                               "horizon": max(cfg.horizon, cfg.coverage_horizon)})
        fitted["checkpoint"] = str(ckpt_path.resolve())
        checked = episodes[1::2]
    if fitted is not None and max(cfg.horizon, cfg.coverage_horizon if cfg.coverage else 0) > fitted["horizon"]:
        raise ValueError(
            f"horizon={cfg.horizon}, coverage_horizon={cfg.coverage_horizon}: the calibration {cfg.calibration} "
            f"was fitted for {fitted['horizon']} steps; forecast at most that many"
        )
    result = forecast(model, obs[: cfg.start + 1], act[: cfg.start], act[cfg.start : cfg.start + cfg.horizon],
                      samples=cfg.samples, calibration=fitted, latent_draws=cfg.latent_draws)  # fmt: skip
    truth = obs[cfg.start + 1 : cfg.start + cfg.horizon + 1]
    run_dir.mkdir(parents=True, exist_ok=True)
    history = obs[max(0, cfg.start - 20) : cfg.start + 1]
    title = f"{meta.get('run_name', ckpt_path.parent.name)}: episode {cfg.episode}, from step {cfg.start}"
    plot_forecast(result, run_dir / "forecast.png", truth=truth.cpu(), history=history.cpu(), title=title)
    inside = {level: float(((truth >= lo) & (truth <= hi)).float().mean()) for level, (lo, hi) in
              result["intervals"].items()}  # fmt: skip
    out = {
        "checkpoint": str(ckpt_path),
        "data": str(data_path),
        "episode": cfg.episode,
        "start": cfg.start,
        "rollouts": result["rollouts"],
        "levels": result["levels"],
        "mean": result["mean"].cpu().tolist(),
        "variance": result["variance"].cpu().tolist(),
        "quantiles": result["quantiles"].cpu().tolist(),
        "truth": truth.cpu().tolist(),
        "intervals": {level: [lo.cpu().tolist(), hi.cpu().tolist()] for level, (lo, hi) in result["intervals"].items()},
        "calibrated": result["calibrated"],
        "spread": result["spread"].cpu().tolist(),
        "filter_residual": result["filter_residual"],
        "analog_features": result["analog_features"].cpu().tolist(),
        **({"expected_error": result["expected_error"].cpu().tolist()} if "expected_error" in result else {}),
        "truth_inside_interval": inside,
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    print(f"forecast of {cfg.horizon} steps from step {cfg.start} of episode {cfg.episode} "
          f"({result['rollouts']} rollouts): truth inside the 50% interval {inside[0.5]:.0%}, "
          f"the 90% interval {inside[0.9]:.0%}")  # fmt: skip
    if fit:
        out["calibration"] = fitted
    if cfg.coverage:
        coverage = forecast_coverage(model, checked, **settings)
        out["coverage"] = coverage
        if fitted is not None:
            out["calibrated_coverage"] = forecast_coverage(model, checked, calibration=fitted, **settings)
        where = "the odd-numbered" if fit else "all"
        print(f"coverage on {coverage['starts']} start points of {where} {len(checked)} episodes "
              f"({coverage['rollouts']} rollouts each), raw" + (" | calibrated" if fitted is not None else "") + ":")
        for k in sorted(coverage["coverage"][0.5]):
            line = (f"  k={k:>2}: 50% interval {coverage['coverage'][0.5][k]:.1%}, "
                    f"90% interval {coverage['coverage'][0.9][k]:.1%}")  # fmt: skip
            if fitted is not None:
                c = out["calibrated_coverage"]["coverage"]
                line += f" | 50% {c[0.5][k]:.1%}, 90% {c[0.9][k]:.1%}"
            print(line)
        ks = [k for k in (1, 2, 5, 10, 15) if k in coverage["ranking"]]
        print("  does a wider forecast err more? Spearman(spread, error of the mean), 90% interval over the "
              "episodes: " + _ranked(coverage, "ranking", ks))  # fmt: skip
        print("  the same, were the truth one of the rollouts (a calibrated forecast): "
              + ", ".join(f"k={k} {coverage['ranking_if_calibrated'][k]:.2f}" for k in ks))  # fmt: skip
        print("  by the filter's residual at the start (its error on the observation it has just read): "
              + ", ".join(f"k={k} {coverage['ranking_filter_residual'][k]:.2f}" for k in ks))  # fmt: skip
        calibrated = out.get("calibrated_coverage") or {}
        if "ranking_expected_error" in calibrated:
            parts = "the residual and the spread" + (" and its analogs' errors" if "analogs" in fitted else "")
            print(f"  by the expected error ({parts}, as fitted): "
                  + _ranked(calibrated, "ranking_expected_error", ks) + "; median error / expected error "
                  + ", ".join(f"k={k} {calibrated['expected_error_ratio'][k]:.2f}" for k in ks))  # fmt: skip
        if len(model.members()) > 1:
            print("  by the members' disagreement alone (the spread of their mean forecasts): "
                  + ", ".join(f"k={k} {coverage['ranking_between_members'][k]:.2f}" for k in ks))  # fmt: skip
            print("  by the members' own draws' spread alone: "
                  + ", ".join(f"k={k} {coverage['ranking_within_members'][k]:.2f}" for k in ks))  # fmt: skip
    write_json(run_dir / "forecast.json", out)
    print(f"run directory: {run_dir}")
    return out


def _ranked(coverage: dict, key: str, ks) -> str:
    """``k=1 0.36 [0.16, 0.46], ...``: a ranking per horizon with its interval (``key + "_interval"``)."""
    interval = coverage[key + "_interval"]
    return ", ".join(f"k={k} {coverage[key][k]:.2f} [{interval[k][0]:.2f}, {interval[k][1]:.2f}]" for k in ks)


def _read_calibration(path: Path, cfg: DictConfig) -> dict:
    """The fitted calibration of an earlier forecast run (its ``forecast.json``, or the folder holding it),
    checked against this run's checkpoint and rollouts (the factors scale the spread of that model's
    ``members x samples`` rollouts)."""
    import json

    if path.is_dir():
        path = path / "forecast.json"
    if not path.is_file():
        raise ValueError(f"calibration={path}: no such file (give a forecast run's forecast.json)")
    fitted = json.loads(path.read_text()).get("calibration")
    if not fitted:
        raise ValueError(f"calibration={path}: it holds no fitted calibration (run the forecast with calibrate=true)")
    fitted["levels"] = [float(c) for c in fitted["levels"]]
    if fitted.get("samples") != cfg.samples:
        raise ValueError(
            f"calibration={path} was fitted with samples={fitted.get('samples')}; this run has "
            f"samples={cfg.samples}: use the same (the factors scale that many rollouts' spread)"
        )
    if fitted.get("latent_draws", "both") != cfg.latent_draws:
        raise ValueError(
            f"calibration={path} was fitted with latent_draws={fitted.get('latent_draws', 'both')}; this run has "
            f"latent_draws={cfg.latent_draws}: use the same (the factors scale those draws' spread)"
        )
    checkpoint, _ = resolve_checkpoints(cfg.checkpoint, None)
    if fitted.get("checkpoint") not in (None, str(checkpoint.resolve())):
        raise ValueError(f"calibration={path} was fitted for {fitted['checkpoint']}, not checkpoint={checkpoint}: "
                         "a calibration holds for the model it was fitted on")  # fmt: skip
    return fitted
