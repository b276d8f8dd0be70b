"""Compound-error diagnostic of a saved world model on saved episodes.

    python scripts/diagnose.py checkpoint=outputs/<run>/checkpoint.pt max_horizon=15
    python scripts/diagnose.py checkpoint=outputs/<run> data=outputs/<other run>/data/heldout stride=2

Prints the summary and writes ``diagnosis.json`` and ``compound_error.png``
into the Hydra run directory.
"""

from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig

from rssm_mpc.jobs import run_diagnosis


@hydra.main(config_path="../configs", config_name="diagnose", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    run_dir = Path(hydra.core.hydra_config.HydraConfig.get().runtime.output_dir)
    return run_diagnosis(cfg, run_dir)


if __name__ == "__main__":
    main()
