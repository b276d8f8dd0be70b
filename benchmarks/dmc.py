"""DeepMind Control from state (or pixels): the online loop on a list of tasks x seeds, resumable; one table, one
figure.

    python benchmarks/dmc.py                                            # the three tasks x 3 seeds, 2 at a time
    python benchmarks/dmc.py --tasks cartpole-swingup --seeds 0 1 2 --jobs 2
    python benchmarks/dmc.py --tasks reacher-easy cup-catch --seeds 0 --out benchmarks/dmc_runs -- planner.horizon=8
    python benchmarks/dmc.py --report-only                              # the table and figure of what has run
    python benchmarks/dmc.py --pixels --tasks cartpole-swingup --seeds 0 --out /tmp/dmc_pixels -- model.cnn_depth=8

Each run is ``scripts/train.py env=dmc env.domain=<d> env.task=<t> seed=<s> threads=1`` (``schedule=online``,
``eval.episodes=10``, ``eval.every=10000``, 100k env steps unless overridden after ``--``) in ``<out>/<task>/
seed_<s>``. A run that finished is skipped, one that stopped is continued with ``resume=``: rerunning the command
finishes what is missing. ``--jobs`` runs side by side (each with one torch thread). Then ``<out>/dmc.md`` (a
markdown table: each task's final return per seed, mean, the random policy's, the actor alone, the anchors at
100k env steps, the run times per phase) and ``<out>/dmc.png`` (every run's learning curve, one panel per task,
with the anchors). ``--pixels`` adds ``env.from_pixels=true`` to every run and reads the anchors from pixels.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rssm_mpc.data.envs import dmc_id  # noqa: E402
from rssm_mpc.jobs.online import CURVE_CSV, dmc_anchors  # noqa: E402

TASKS = ("cartpole-swingup", "reacher-easy", "cup-catch")
SETTINGS = ["env=dmc", "threads=1", "progress=false", "logger.backend=csv", "eval.episodes=10", "eval.every=10000"]


def run_one(task: str, seed: int, out: Path, extra: list[str]) -> tuple[str, int, int]:
    domain, name = task.split("-", 1)
    run_dir = out / task / f"seed_{seed}"
    if (run_dir / "results.json").is_file():
        return task, seed, 0
    resume = [f"resume={run_dir}"] if (run_dir / "training_state.pt").is_file() else [f"hydra.run.dir={run_dir}"]
    command = [sys.executable, str(ROOT / "scripts" / "train.py"), *SETTINGS, f"env.domain={domain}",
               f"env.task={name}", f"seed={seed}", *extra, *resume]  # fmt: skip
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(out / task / f"seed_{seed}.log", "a") as log:
        code = subprocess.run(command, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT).returncode
    return task, seed, code


def curve(run_dir: Path) -> list[dict]:
    with open(run_dir / CURVE_CSV) as f:
        return [{k: (float(v) if v not in ("", None) else None) for k, v in row.items()} for row in csv.DictReader(f)]


def report(out: Path, tasks: list[str], pixels: bool = False) -> str:
    lines = ["| task | seeds | env steps | return (final, per seed) | mean | actor alone | random | "
             "DreamerV3 @100k | TD-MPC2 @100k | hours per run |", "|---" * 10 + "|"]  # fmt: skip
    curves = {}
    for task in tasks:
        runs = sorted(p for p in (out / task).glob("seed_*") if (p / "results.json").is_file())
        if not runs:
            continue
        results = [json.loads((p / "results.json").read_text()) for p in runs]
        curves[task] = [(p.name, curve(p)) for p in runs]
        finals = [r["evaluation"]["planned"]["mean"] for r in results]
        alone = [c[-1].get("policy_return_mean") for _, c in curves[task]]
        random = [r["evaluation"]["random"]["mean"] for r in results if r["evaluation"].get("random")]
        hours = [r["wall_times"]["total_s"] / 3600 for r in results]
        anchors = dmc_anchors(dmc_id(*task.split("-", 1)), pixels)
        mean = lambda xs: sum(xs) / len(xs) if xs else float("nan")  # noqa: E731
        lines.append(
            f"| {task} | {len(runs)} | {results[0]['env_steps']} | {', '.join(f'{x:.0f}' for x in finals)} | "
            f"{mean(finals):.0f} | {mean([a for a in alone if a is not None]):.0f} | {mean(random):.0f} | "
            f"{anchors.get('DreamerV3', '')} | {anchors.get('TD-MPC2', '')} | {mean(hours):.2f} |"
        )
    table = "\n".join(lines)
    (out / "dmc.md").write_text(table + "\n")
    plot(curves, out / "dmc.png", pixels)
    return table


def plot(curves: dict, path: Path, pixels: bool = False) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not curves:
        return
    fig, axes = plt.subplots(1, len(curves), figsize=(4.5 * len(curves), 3.6), squeeze=False)
    for ax, (task, runs) in zip(axes[0], curves.items()):
        for i, (name, points) in enumerate(runs):
            x = [p["env_steps"] for p in points]
            ax.plot(x, [p["return_mean"] for p in points], color=f"C{i}", marker="o", ms=3, label=f"planner {name}")
            alone = [(xi, p["policy_return_mean"]) for xi, p in zip(x, points) if p.get("policy_return_mean")]
            if alone:
                ax.plot(*zip(*alone), color=f"C{i}", linestyle="--", alpha=0.6, label=f"actor alone {name}")
        for j, (who, value) in enumerate(dmc_anchors(dmc_id(*task.split("-", 1)), pixels).items()):
            ax.scatter([100_000], [value], marker="*", s=120, color=f"C{j + 6}", label=f"{who} @100k", zorder=3)
        ax.set_title(task)
        ax.set_xlabel("env steps")
        ax.set_ylim(0, 1000)
    axes[0][0].set_ylabel("return (10 evaluation episodes)")
    axes[0][-1].legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), help="<domain>-<task> (cup: ball_in_cup)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--jobs", type=int, default=2, help="runs side by side")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "dmc_runs")
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument("--pixels", action="store_true", help="from 64 x 64 frames (env.from_pixels=true)")
    parser.add_argument("overrides", nargs="*", help="scripts/train.py settings for every run (after --)")
    args = parser.parse_args()
    if args.pixels:
        args.overrides = ["env.from_pixels=true", *args.overrides]
    if not args.report_only:
        cells = [(task, seed) for seed in args.seeds for task in args.tasks]
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            for task, seed, code in pool.map(lambda c: run_one(*c, args.out, args.overrides), cells):
                print(f"{task} seed {seed}: " + ("done" if code == 0 else f"stopped (exit {code}); rerun to resume"))
    print(report(args.out, args.tasks, args.pixels))


if __name__ == "__main__":
    main()
