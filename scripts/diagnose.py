"""Compound-error diagnostic of a saved world model on saved episodes.

    python scripts/diagnose.py checkpoint=outputs/<run>/checkpoint.pt max_horizon=15
    python scripts/diagnose.py checkpoint=outputs/<run> data=outputs/<other run>/data/heldout stride=2

Prints the summary and writes ``diagnosis.json`` and ``compound_error.png``
into the Hydra run directory.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from rssm_mpc.jobs import run_diagnosis
from rssm_mpc.jobs.hydra_job import hydra_job


@hydra.main(config_path="../configs", config_name="diagnose", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    job = hydra_job(cfg)
    return run_diagnosis(cfg, job.run_dir, record=job.write_record)


if __name__ == "__main__":
    main()
