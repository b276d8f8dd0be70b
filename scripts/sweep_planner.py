"""The planner sensitivity lab: sweep planner settings on one trained model, without retraining.

    python scripts/sweep_planner.py checkpoint=outputs/<run>                    # N x H grid, 16 cells
    python scripts/sweep_planner.py checkpoint=outputs/<run> launcher=joblib    # cells in parallel
    python scripts/sweep_planner.py checkpoint=outputs/<run> grid=iterations    # iterations, random shooting
    python scripts/sweep_planner.py checkpoint=outputs/<run> planner.horizon=2,5 planner.num_candidates=50,200
    python scripts/sweep_planner.py checkpoint=outputs/<run> planner=cem planner.terminal_value=false   # plain CEM

Always a Hydra multirun (one job per cell; configs/sweep_planner.yaml). Each cell plans with the run's own
planner settings (from its checkpoint), or with ``planner=<name>`` that group's defaults, the grid's and the
command line's ``planner.<setting>=`` values on top, and prints which. Each cell writes ``cell.json`` into its
job directory; the sweep directory gets ``lab.csv``, ``lab.json`` and ``lab.png`` once every cell has returned.
"""

from __future__ import annotations

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from rssm_mpc.jobs import run_lab_cell
from rssm_mpc.jobs.hydra_job import group_runs_by_sweep, hydra_job


@hydra.main(config_path="../configs", config_name="sweep_planner", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    job = hydra_job(cfg)
    return run_lab_cell(group_runs_by_sweep(cfg, job), job.run_dir, overrides=job.overrides, record=job.write_record,
                        sweeper=HydraConfig.get().sweeper)  # fmt: skip


if __name__ == "__main__":
    main()
