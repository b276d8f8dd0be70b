"""Evaluate a saved world model with any planner settings (no retraining).

    python scripts/evaluate.py checkpoint=outputs/<run>/checkpoint.pt
    python scripts/evaluate.py checkpoint=outputs/<run> planner.horizon=10 planner.num_candidates=1000
    python scripts/evaluate.py checkpoint=outputs/<run> planner.terminal_value=false
    python scripts/evaluate.py checkpoint=outputs/<run> planner=random_shooting

Writes ``eval_results.json`` and ``returns.png`` into the Hydra run directory.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from rssm_mpc.jobs import run_evaluation
from rssm_mpc.jobs.hydra_job import group_runs_by_sweep, hydra_job


@hydra.main(config_path="../configs", config_name="evaluate", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    job = hydra_job(cfg)
    return run_evaluation(group_runs_by_sweep(cfg, job), job.run_dir, job.number, record=job.write_record,
                          overrides=job.overrides)


if __name__ == "__main__":
    main()
