"""Does the compound-error growth rate predict which environment tolerates the longer planning horizon?

    python scripts/compare_stability.py +runs.pendulum=outputs/<run> +runs.cartpole=outputs/<run> \
        +sweeps.pendulum=<sweep_planner dir> +sweeps.cartpole=<sweep_planner dir>

Writes ``stability.png`` (the profiles side by side, return against horizon) and
``stability.json`` into the Hydra run directory.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from rssm_mpc.jobs import run_stability_comparison
from rssm_mpc.jobs.hydra_job import hydra_job


@hydra.main(config_path="../configs", config_name="compare_stability", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    job = hydra_job(cfg)
    return run_stability_comparison(cfg, job.run_dir, record=job.write_record)


if __name__ == "__main__":
    main()
