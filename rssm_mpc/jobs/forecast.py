"""``scripts/forecast.py``'s job: a Monte-Carlo forecast of a saved model, its fan chart and its coverage."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from omegaconf import DictConfig, OmegaConf

from rssm_mpc import keys
from rssm_mpc.data import load_dataset
from rssm_mpc.diagnostics import calibrate_forecast, forecast, forecast_coverage
from rssm_mpc.jobs.build import seed_everything, set_threads
from rssm_mpc.jobs.checks import check_forecast_config, check_forecast_fits
from rssm_mpc.jobs.rundir import refuse_existing, write_json
from rssm_mpc.models import load_checkpoint
from rssm_mpc.plotting import plot_forecast


def run_forecast(cfg: DictConfig, run_dir: Path, record: Callable[[Path], None] | None = None) -> dict:
    """Forecast ``horizon`` steps of episode ``episode`` from step ``start``; write ``forecast.json`` and
    ``forecast.png``; with ``coverage``, the 50% and 90% intervals' coverage per horizon on every episode.

    Calibrated intervals (:func:`~rssm_mpc.diagnostics.calibrate_forecast`): with ``calibrate`` (and
    ``coverage``) they are fitted on the even-numbered episodes and their coverage, beside the raw one, is
    measured on the odd-numbered ones; the fit is written to ``forecast.json`` (``calibration``). With
    ``calibration=<a forecast.json>`` that fit is used instead (the fan chart's intervals too) and coverage is
    measured on every episode: the check on other data (another held-out set, other states).

    ``record`` writes the job's record into ``run_dir`` (:meth:`~rssm_mpc.jobs.hydra_job.HydraJob.write_record`),
    called once every check has passed, before the forecast."""
    facts = check_forecast_config(cfg)
    ckpt_path, data_path, fitted, fit = facts["checkpoint"], facts["data"], facts["calibration"], facts["fit"]
    run_dir = Path(run_dir)
    refuse_existing(run_dir, ("forecast.json",))
    set_threads(cfg.threads)
    seed_everything(cfg.seed)
    model, meta = load_checkpoint(ckpt_path, facts["device"])
    data, provenance = load_dataset(data_path)
    episodes = check_forecast_fits(cfg, facts, model, meta, data, provenance)
    episode = episodes[cfg.episode]
    steps = episode.shape[0]
    if record is not None:
        record(run_dir)
    obs, act = episode.get(keys.OBSERVATION).float(), episode.get(keys.ACTION).float().reshape(steps, -1)
    settings = dict(horizon=cfg.coverage_horizon, warmup=cfg.warmup, stride=cfg.stride, samples=cfg.samples,
                    latent_draws=cfg.latent_draws)  # fmt: skip
    checked = episodes
    if fit:
        # Fitted for the fan chart's horizon too, on the even-numbered episodes; checked on the others.
        fitted = calibrate_forecast(model, episodes[0::2], **{**settings, "stride": cfg.fit_stride,
                                                               "horizon": max(cfg.horizon, cfg.coverage_horizon)})
        fitted["checkpoint"] = str(ckpt_path.resolve())
        checked = episodes[1::2]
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
        out.update(coverage_of(model, checked, settings, fitted))
        report_coverage(out, model, checked, fitted, fit)
    write_json(run_dir / "forecast.json", out)
    print(f"run directory: {run_dir}")
    return out


def coverage_of(model, episodes, settings: dict, fitted: dict | None) -> dict:
    """The intervals' coverage (and rankings) on ``episodes``: raw, and with the fitted calibration if any."""
    out = {"coverage": forecast_coverage(model, episodes, **settings)}
    if fitted is not None:
        out["calibrated_coverage"] = forecast_coverage(model, episodes, calibration=fitted, **settings)
    return out


def report_coverage(out: dict, model, checked, fitted: dict | None, fit: bool) -> None:
    """Print the coverage per horizon and what ranks the forecast's errors."""
    coverage = out["coverage"]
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


def _ranked(coverage: dict, key: str, ks) -> str:
    """``k=1 0.36 [0.16, 0.46], ...``: a ranking per horizon with its interval (``key + "_interval"``)."""
    interval = coverage[key + "_interval"]
    return ", ".join(f"k={k} {coverage[key][k]:.2f} [{interval[k][0]:.2f}, {interval[k][1]:.2f}]" for k in ks)
