"""Monte-Carlo forecast of a saved world model: mean, variance and quantiles per step, a fan chart, coverage.

    python scripts/forecast.py checkpoint=outputs/<run> start=50 horizon=30
    python scripts/forecast.py checkpoint=outputs/<run> episode=3 samples=64 coverage=false

The rollouts are every member of the model (an ensemble's E, one otherwise) times ``samples`` latent draws.
Writes ``forecast.json`` and ``forecast.png`` into the Hydra run directory.
"""

from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig

from rssm_mpc.jobs import run_forecast


@hydra.main(config_path="../configs", config_name="forecast", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    run_dir = Path(hydra.core.hydra_config.HydraConfig.get().runtime.output_dir)
    return run_forecast(cfg, run_dir)


if __name__ == "__main__":
    main()
