"""Does the compound-error growth rate predict which environment tolerates the longer planning horizon?

    python scripts/compare_stability.py +runs.pendulum=outputs/<run> +runs.cartpole=outputs/<run> \
        +sweeps.pendulum=<sweep_planner dir> +sweeps.cartpole=<sweep_planner dir>

Writes ``stability.png`` (the profiles side by side, return against horizon) and
``stability.json`` into the Hydra run directory.
"""

from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig

from rssm_mpc.jobs import run_stability_comparison


@hydra.main(config_path="../configs", config_name="compare_stability", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    run_dir = Path(hydra.core.hydra_config.HydraConfig.get().runtime.output_dir)
    return run_stability_comparison(cfg, run_dir)


if __name__ == "__main__":
    main()
