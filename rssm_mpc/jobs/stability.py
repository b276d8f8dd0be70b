"""``scripts/compare_stability.py``'s job: does the compound-error growth rate predict which env tolerates
the longer planning horizon?"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from omegaconf import DictConfig, OmegaConf

from rssm_mpc.diagnostics import compare_stability, horizon_returns
from rssm_mpc.jobs.lab import load_cells
from rssm_mpc.jobs.rundir import profile_and_floor, refuse_existing, write_json
from rssm_mpc.plotting import plot_stability


def run_stability_comparison(cfg: DictConfig, run_dir: Path, record: Callable[[Path], None] | None = None) -> dict:
    """Compare the profiles of ``cfg.runs`` and the returns of ``cfg.sweeps``;
    write stability.png and stability.json.

    Args:
        cfg: the job's config (``configs/compare_stability.yaml``).
        run_dir: where the results go.
        record: writes the job's record into ``run_dir`` (:meth:`~rssm_mpc.jobs.hydra_job.HydraJob.write_record`),
            called once every check has passed (the settings, the runs and sweeps read, no earlier comparison).
    """
    if len(cfg.runs) < 2:
        raise ValueError("runs: give at least two labelled runs, e.g. +runs.pendulum=<run> +runs.cartpole=<run>")
    unknown = set(cfg.sweeps) - set(cfg.runs)
    if unknown:
        raise ValueError(f"sweeps: {sorted(unknown)} have no entry in runs ({sorted(cfg.runs)})")
    if not 0.0 <= float(cfg.tolerance) < 1.0:
        raise ValueError(f"tolerance must be in [0, 1), got {cfg.tolerance!r}")
    run_dir = Path(run_dir)
    refuse_existing(run_dir, ("stability.json", "stability.png"))
    profiles, floors = {}, {}
    for label, source in cfg.runs.items():
        profiles[label], floor = profile_and_floor(str(source))
        if floor is not None:
            floors[label] = floor
    returns = {}
    for label, paths in cfg.sweeps.items():
        # One sweep directory, or a list of them (a grid extended by a later sweep): their cells are pooled.
        paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
        cells = [cell for path in paths for cell in load_cells(str(path))]
        if not cells:
            raise ValueError(f"sweeps.{label}: no sweep cells (cell.json) under {[str(p) for p in paths]}")
        returns[label] = horizon_returns(cells, cfg.num_candidates)
        if not returns[label]:
            raise ValueError(f"sweeps.{label}: no cell planned with num_candidates={cfg.num_candidates}")
    returns = returns or None
    result = compare_stability(profiles, returns, floors, float(cfg.tolerance))
    if record is not None:
        record(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    plot_stability(profiles, returns, run_dir / "stability.png", floors)
    for label, row in result["rows"].items():
        line = (
            f"{label:>10}: growth {row['growth_rate']:.3f}x/step, "
            f"recommended horizon {row['recommended_max_horizon']}, "
            f"1-step error {row['single_step_rmse']:.4f}"
        )
        if "tolerated_horizon" in row:
            line += f"; best planning horizon {row['best_horizon']}, tolerated up to {row['tolerated_horizon']}"
        print(line)
    verdict = (
        "no planning returns given: prediction only"
        if result["observed"] is None and returns is None
        else "the tolerated horizons tie"
        if result["observed"] is None
        else f"observed: {result['observed']} tolerates the longer horizon; the growth rate "
        f"{'predicts' if result['agrees'] else 'does not predict'} it"
    )
    print(f"predicted (slower error growth): {result['predicted']}; {verdict}")
    write_json(
        run_dir / "stability.json", {**result, "floors": floors, "config": OmegaConf.to_container(cfg, resolve=True)}
    )
    return result
