"""Monte-Carlo forecast of a saved world model: mean, variance and quantiles per step, a fan chart, coverage.

    python scripts/forecast.py checkpoint=outputs/<run> start=50 horizon=30
    python scripts/forecast.py checkpoint=outputs/<run> episode=3 samples=64 coverage=false

The rollouts are every member of the model (an ensemble's E, one otherwise) times ``samples`` latent draws.
Writes ``forecast.json`` and ``forecast.png`` into the Hydra run directory.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from rssm_mpc.jobs import run_forecast
from rssm_mpc.jobs.hydra_job import hydra_job


@hydra.main(config_path="../configs", config_name="forecast", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    job = hydra_job(cfg)
    return run_forecast(cfg, job.run_dir, record=job.write_record)


if __name__ == "__main__":
    main()
