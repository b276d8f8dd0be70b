"""The job layer: everything that reads a Hydra config, above the library.

One module per job (:mod:`~rssm_mpc.jobs.train`, :mod:`~rssm_mpc.jobs.evaluate`,
:mod:`~rssm_mpc.jobs.diagnose`, :mod:`~rssm_mpc.jobs.forecast`, :mod:`~rssm_mpc.jobs.lab`,
:mod:`~rssm_mpc.jobs.stability`); config to parts in :mod:`~rssm_mpc.jobs.build`;
every check of a setting in :mod:`~rssm_mpc.jobs.checks`; every run-directory file
in :mod:`~rssm_mpc.jobs.rundir`; Hydra's job facts in :mod:`~rssm_mpc.jobs.hydra_job`.
The scripts in ``scripts/`` only call these.
"""

from rssm_mpc.jobs import schema  # noqa: F401  (registers the config schemas with Hydra)
from rssm_mpc.jobs.diagnose import run_diagnosis
from rssm_mpc.jobs.evaluate import run_evaluation
from rssm_mpc.jobs.forecast import run_forecast
from rssm_mpc.jobs.lab import run_lab_cell, write_lab_report
from rssm_mpc.jobs.stability import run_stability_comparison
from rssm_mpc.jobs.train import run_training

__all__ = [
    "run_diagnosis",
    "run_evaluation",
    "run_forecast",
    "run_lab_cell",
    "run_stability_comparison",
    "run_training",
    "write_lab_report",
]
