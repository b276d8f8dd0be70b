"""How many actor-critic updates does the terminal value need? Retrain it on a run's model, then plan with it.

    python benchmarks/value_updates.py --run outputs/<run> --updates 3000 1500
    python benchmarks/value_updates.py --run outputs/<ensemble run> --updates 1500 \
        --set value.per_member=false --name joint

For each count, trains the terminal value (``value.*`` settings of ``configs/config.yaml``, ``value.updates``
replaced, ``--set`` applied) on the run's checkpoint and training data from the same seed, writes it to
``<out>/v<updates><name>/value.pt``, prints the training time, then evaluates the run's checkpoint with it
(``scripts/evaluate.py``: the planner the run planned with, or ``--planner``, 20 seeded episodes) into
``<out>/eval<updates><name>``, and finally prints each count's mean return and its paired per-episode difference
to the first count (mean ± standard error).
Run it alone on the machine for timings; the returns do not depend on the load.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from hydra import compose, initialize_config_dir

import rssm_mpc.jobs  # noqa: F401  (registers the config schemas)
from rssm_mpc.data import load_dataset
from rssm_mpc.jobs.phases import train_value
from rssm_mpc.jobs.rundir import data_of_run, load_trained_run, planner_of_run

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, help="a training run's directory (checkpoint.pt, its data)")
    parser.add_argument("--updates", type=int, nargs="+", default=[3000, 1500])
    parser.add_argument("--out", default="outputs/value_updates")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="more config overrides of the value's training, e.g. value.per_member=false")  # fmt: skip
    parser.add_argument("--planner", default=None,
                        help="the evaluation's planner config (default: the one the run planned with)")  # fmt: skip
    parser.add_argument("--name", default="", help="a suffix of the output folders (v<updates><name>)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    run_dir, out = Path(args.run), Path(args.out)
    run = load_trained_run(run_dir / "checkpoint.pt", None)
    data, _ = load_dataset(data_of_run(run_dir, "train"))
    planner = args.planner or planner_of_run(run.metadata) or "cem"
    print(f"evaluating with planner={planner}", flush=True)
    returns = {}
    for updates in args.updates:
        with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
            cfg = compose(config_name="config", overrides=[f"value.updates={updates}", "progress=false", *args.set])
        folder = out / f"v{updates}{args.name}"
        folder.mkdir(parents=True, exist_ok=True)
        torch.manual_seed(args.seed)
        start = time.perf_counter()
        train_value(cfg, run.model, data, folder, run.action_spec, run_dir / "checkpoint.pt")
        print(f"value.updates={updates}: trained in {time.perf_counter() - start:.0f} s", flush=True)
        evaluated = out / f"eval{updates}{args.name}"
        subprocess.run(
            [sys.executable, str(ROOT / "scripts" / "evaluate.py"), f"checkpoint={run_dir}",
             f"value_checkpoint={folder / 'value.pt'}", f"planner={planner}", f"hydra.run.dir={evaluated}",
             "logger.backend=none", "progress=false", f"threads={args.threads}"],
            check=True,
        )  # fmt: skip
        returns[updates] = np.array(json.loads((evaluated / "eval_results.json").read_text())["planned_returns"])
    first = args.updates[0]
    for updates, values in returns.items():
        diff = values - returns[first]
        se = diff.std(ddof=1) / np.sqrt(len(diff)) if len(diff) > 1 else float("nan")
        print(f"value.updates={updates}: return {values.mean():.1f} ± {values.std():.1f}; "
              f"paired difference to {first}: {diff.mean():+.1f} ± {se:.1f}")  # fmt: skip


if __name__ == "__main__":
    main()
