"""Write the lab report of a planner sweep again, from its cells' records, into a new directory.

    python scripts/lab_report.py sweep_dir=multirun/sweep_planner/<date>/<time>

Useful when some cells failed (the sweep then writes no report) or to report a sweep
extended by hand. Writes ``lab.csv``, ``lab.json`` and ``lab.png`` into the Hydra run directory.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from rssm_mpc.jobs import write_lab_report
from rssm_mpc.jobs.hydra_job import hydra_job


@hydra.main(config_path="../configs", config_name="lab_report", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    job = hydra_job(cfg)
    report = write_lab_report(cfg.sweep_dir, job.run_dir)
    job.write_record(job.run_dir)  # after the report: a refused report leaves the directory as it was
    return report


if __name__ == "__main__":
    main()
