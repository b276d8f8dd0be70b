"""Collect data, train the world model, report on it.

    python scripts/train.py env=pendulum                 # the full default run
    python scripts/train.py preset=debug                 # the whole pipeline in seconds
    python scripts/train.py train.epochs=5 model.det_size=64
    python scripts/train.py collect.load_from=outputs/<run>/data   # reuse a dataset

Everything lands in the Hydra run directory (``hydra.run.dir=...`` moves it):
``data/`` (train and held-out episodes with provenance), ``checkpoint.pt``,
``training_curves.png``, ``compound_error.png``, ``results.json`` and the logs.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from rssm_mpc.jobs import run_training
from rssm_mpc.jobs.hydra_job import group_runs_by_sweep, hydra_job


@hydra.main(config_path="../configs", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    job = hydra_job(cfg)
    return run_training(group_runs_by_sweep(cfg, job), job.run_dir, job.number, record=job.write_record)


if __name__ == "__main__":
    main()
