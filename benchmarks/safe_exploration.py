"""Planner rounds from narrow data on Pendulum: violations, return and the model's error per round, per mode.

    python benchmarks/safe_exploration.py --root /tmp/safe --seeds 0 1 --rounds 3 --jobs 2
    python benchmarks/safe_exploration.py --root /tmp/unc --modes plain penalty targeted --jobs 2
    python benchmarks/safe_exploration.py --root /tmp/safe --report-only       # tables and figure of finished runs

Every run starts from an ensemble trained on little, narrow data (``collect.episodes`` random episodes with
small torques, ``collect.random_action_scale``) and then collects ``--rounds`` planner rounds, fine-tuning the
model (and recalibrating its thresholds) after each. The modes differ only in how the rounds' agent acts:

* ``plain``: the planner ignores the limit;
* ``constrained``: feasibility-first planning against ``constraint`` (the best that ignores uncertainty);
* ``constrained+penalty``: the same, with the disagreement penalty ``planner.uncertainty.penalty``;
* ``tightened``: the constrained planner keeping the limit in imagination with a margin of the model's own
  k-step error at each step (``constraint.tighten=calibrated``, the ``--confidence`` quantile), recalibrated
  after every round; ``tightened-growth``: the one-step quantile times the fitted growth per step;
  ``tightened+safe``: the tightened planner behind the safe agent, whose gate then judges the plan over its
  horizon with the margin (a multi-step gate);
* ``safe``: the constrained planner behind the safe agent's confidence gate (``agent.safe=true``: the
  disagreement signal, and a surprising last outcome);
* ``safe-signal``: the same gate on the signal alone (``agent.surprise=false``);
* ``penalty``: no limit, the disagreement penalty (MOPO's ``r - lambda u``);
* ``targeted``: no limit, the rounds' planner adds ``--bonus`` times the disagreement (``collect.exploration_bonus``).

The first four are the safe-exploration study, ``plain``, ``penalty`` and ``targeted`` the uncertainty-aware
planning study (docs/uncertainty.md).

Per round it reads, from each run's ``results.json``, the episodes' mean return, the violations per episode
(steps with ``|observation[index]| > limit``), the safe agent's interventions per episode and the model's one-step
error on the round's episodes before training on them. Prints the tables (means over seeds) and writes
``--root/safe_exploration.json`` and ``--root/safe_exploration.png``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MODES = {
    "plain": [],
    "constrained": ["constraint.index=2", "constraint.limit={limit}"],
    "constrained+penalty": ["constraint.index=2", "constraint.limit={limit}", "planner.uncertainty.penalty={penalty}"],
    "tightened": ["constraint.index=2", "constraint.limit={limit}", "constraint.tighten=calibrated",
                  "constraint.confidence={confidence}"],
    "tightened-growth": ["constraint.index=2", "constraint.limit={limit}", "constraint.tighten=growth",
                         "constraint.confidence={confidence}"],
    "tightened+safe": ["constraint.index=2", "constraint.limit={limit}", "constraint.tighten=calibrated",
                       "constraint.confidence={confidence}", "agent.safe=true"],
    "safe": ["constraint.index=2", "constraint.limit={limit}", "agent.safe=true"],
    "safe-signal": ["constraint.index=2", "constraint.limit={limit}", "agent.safe=true", "agent.surprise=false"],
    "penalty": ["planner.uncertainty.penalty={penalty}"],
    "targeted": ["collect.exploration_bonus={bonus}"],
}


def settings(args) -> list[str]:
    return [
        "model=rssm_ensemble", f"model.members={args.members}", "planner=cem", "collect.episodes=10",
        "collect.random_action_scale=0.25", f"collect.planner_rounds={args.rounds}",
        f"collect.planner_episodes={args.episodes}", f"collect.planner_epochs={args.epochs}",
        f"train.epochs={args.first_epochs}", f"planner.horizon={args.horizon}",
        f"planner.num_candidates={args.candidates}",
        f"planner.iterations={args.iterations}", "eval.enabled=false", "logger.backend=none", "progress=false",
        "threads=1",
    ]  # fmt: skip


def run(args, mode: str, seed: int) -> Path:
    folder = args.root / f"{mode}__seed{seed}"
    if (folder / "results.json").is_file():
        return folder
    extra = [x.format(limit=args.limit, penalty=args.penalty, bonus=args.bonus, confidence=args.confidence)
             for x in MODES[mode]]  # fmt: skip
    cmd = [sys.executable, str(ROOT / "scripts" / "train.py"), *settings(args), *extra, f"seed={seed}",
           f"hydra.run.dir={folder}", "resume=auto"]  # fmt: skip
    with open(args.root / f"{mode}__seed{seed}.log", "w") as log:
        subprocess.run(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, check=True)
    return folder


def rounds_of(folder: Path, limit: float) -> list[dict]:
    results = json.loads((folder / "results.json").read_text())
    first = results["data"]["train"]["frames"] if "train" in results["data"] else None
    per_round = {}
    for record in results["training_history"]:
        r = record.get("planner_round")
        if r is not None and r not in per_round:
            per_round[r] = record
    out = []
    for r in sorted(per_round):
        record = per_round[r]
        out.append({
            "round": r,
            "return": record["round_return"],
            "one_step_error": record["round_one_step_error"],
            "violations": record.get("round_violations"),
            "interventions": record.get("round_interventions", 0.0),
            "random_frames": first,
        })  # fmt: skip
    return out


def violations_of(folder: Path, index: int, limit: float) -> list[float]:
    """Violations per episode of each planner round's saved episodes (also for runs that set no constraint)."""
    from rssm_mpc import keys
    from rssm_mpc.data import episode_lengths, load_dataset

    out = []
    for r in range(1, 100):
        path = folder / "data" / f"planner_round_{r}"
        if not path.is_dir():
            break
        data, _ = load_dataset(path)
        speed = data[keys.NEXT, keys.OBSERVATION][:, index].abs()
        out.append(float((speed > limit).float().sum()) / len(episode_lengths(data)))
    return out


def probe_errors(folder: Path, probe: Path, seed: int = 0) -> dict[int, float]:
    """The run's final model's open-loop error (normalised RMSE at k = 1 and 10) on fixed probe episodes: one
    yardstick for every mode, unlike each round's own episodes."""
    import torch

    from rssm_mpc import load_checkpoint
    from rssm_mpc.data import load_dataset, split_episodes
    from rssm_mpc.diagnostics import diagnose_compound_error

    model, _ = load_checkpoint(folder / "checkpoint.pt")
    data, _ = load_dataset(probe)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        profile = diagnose_compound_error(model.eval(), split_episodes(data), max_horizon=10,
                                          scale=getattr(model, "obs_scale", None))  # fmt: skip
    return {k: profile["mean_errors"][k] for k in (1, 10)}


def max_abs_action(root: Path, cells) -> float | None:
    """The largest executed action's magnitude over every planner round's saved episodes of every run."""
    from rssm_mpc import keys
    from rssm_mpc.data import load_dataset

    largest = None
    for mode, seed in cells:
        for path in sorted((root / f"{mode}__seed{seed}" / "data").glob("planner_round_*")):
            data, _ = load_dataset(path)
            value = float(data[keys.ACTION].abs().max())
            largest = value if largest is None else max(largest, value)
    return largest


def gate_signal_at_violations(folder: Path, limit: float, signal: str = "disagreement") -> list[tuple]:
    """Per planner round of a safe-mode run: the median gated signal on the steps that broke the limit, on the
    others, and the threshold the round's agent gated against (what the gate could see)."""
    from rssm_mpc import keys
    from rssm_mpc.data import load_dataset

    results = json.loads((folder / "results.json").read_text())
    thresholds = {}
    for record in results["training_history"]:
        r = record.get("planner_round")
        if r is not None and f"round_threshold_{signal}" in record:
            thresholds.setdefault(r, record[f"round_threshold_{signal}"])
    out = []
    for r in sorted(thresholds):
        data, _ = load_dataset(folder / "data" / f"planner_round_{r}")
        if signal not in data.keys():
            continue
        values = data[signal].reshape(-1)
        broke = data[keys.NEXT, keys.OBSERVATION][:, 2].abs() > limit
        inside = float(values[~broke].median()) if bool((~broke).any()) else float("nan")
        at = float(values[broke].median()) if bool(broke.any()) else float("nan")
        flagged = float((values > thresholds[r]).float().mean())
        out.append((r, at, inside, thresholds[r], int(broke.sum()), flagged))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--root", type=Path, required=True)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--modes", nargs="+", default=list(MODES))
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=2, help="episodes per planner round")
    parser.add_argument("--epochs", type=int, default=20, help="fine-tuning epochs per round")
    parser.add_argument("--first-epochs", type=int, default=60, help="epochs on the narrow random data")
    parser.add_argument("--members", type=int, default=3)
    parser.add_argument("--horizon", type=int, default=15)
    parser.add_argument("--candidates", type=int, default=150)
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--limit", type=float, default=6.0, help="limit on |angular speed| (observation[2])")
    parser.add_argument("--penalty", type=float, default=10.0)
    parser.add_argument("--confidence", type=float, default=0.9, help="the tightened modes' error quantile")
    parser.add_argument("--bonus", type=float, default=10.0, help="targeted collection's disagreement bonus")
    parser.add_argument("--jobs", type=int, default=1, help="runs in parallel (each on one thread)")
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument("--probe", type=Path, default=None,
                        help="a dataset folder (e.g. a default run's data/heldout): report every final model's "
                             "error on it")  # fmt: skip
    args = parser.parse_args()
    args.root.mkdir(parents=True, exist_ok=True)
    cells = [(m, s) for m in args.modes for s in args.seeds]
    if not args.report_only:
        with ThreadPoolExecutor(args.jobs) as pool:
            list(pool.map(lambda cell: run(args, *cell), cells))
    table = {}
    for mode, seed in cells:
        folder = args.root / f"{mode}__seed{seed}"
        if not (folder / "results.json").is_file():
            continue
        rounds = rounds_of(folder, args.limit)
        counted = violations_of(folder, 2, args.limit)
        for record, v in zip(rounds, counted):
            record["violations"] = v
        table.setdefault(mode, {})[seed] = rounds
    summary = {}
    print(f"limit |angular speed| <= {args.limit}; means over seeds {args.seeds} (per episode of each round)")
    print("| mode | round | return | violations | interventions | one-step error |")
    print("|---|---|---|---|---|---|")
    for mode, by_seed in table.items():
        n = min(len(r) for r in by_seed.values())
        rows = []
        for i in range(n):
            values = {key: [by_seed[s][i][key] for s in by_seed] for key in
                      ("return", "violations", "interventions", "one_step_error")}  # fmt: skip
            row = {key: float(np.mean(v)) for key, v in values.items()}
            rows.append(row)
            print(f"| {mode} | {i + 1} | {row['return']:.1f} | {row['violations']:.1f} | "
                  f"{row['interventions']:.1f} | {row['one_step_error']:.4f} |")  # fmt: skip
        summary[mode] = rows
    if args.probe is not None:
        print(f"\nthe final models' open-loop error on {args.probe} (normalised RMSE, mean over seeds):")
        for mode in table:
            errors = [probe_errors(args.root / f"{mode}__seed{s}", args.probe) for s in sorted(table[mode])]
            means = {k: float(np.mean([e[k] for e in errors])) for k in (1, 10)}
            summary.setdefault("probe", {})[mode] = means
            print(f"  {mode}: k=1 {means[1]:.4f}, k=10 {means[10]:.4f}")
    for mode in [m for m in table if m.startswith("safe")]:
        print(f"\n{mode}: the gated disagreement at the steps beyond the limit and elsewhere (medians), the round's "
              "threshold, the share of steps above it")  # fmt: skip
        for seed in sorted(table[mode]):
            for r, at, inside, threshold, broke, share in gate_signal_at_violations(
                args.root / f"{mode}__seed{seed}", args.limit
            ):
                print(f"  seed {seed} round {r}: {at:.3f} at {broke} violating steps, {inside:.3f} elsewhere; "
                      f"threshold {threshold:.3f}; {share:.1%} of steps flagged")  # fmt: skip
    largest = max_abs_action(args.root, cells)
    if largest is not None:
        print(f"\nlargest |executed action| in every saved planner-round episode: {largest:.4f} (bounds +-2)")
    print("\nper seed (" + ", ".join(str(s) for s in args.seeds) + "), violations per episode in each round:")
    for mode, by_seed in table.items():
        cells = ["/".join(f"{r['violations']:.1f}" for r in by_seed[s]) for s in sorted(by_seed)]
        print(f"  {mode}: " + "  ".join(f"seed {s}: {c}" for s, c in zip(sorted(by_seed), cells)))
    (args.root / "safe_exploration.json").write_text(json.dumps({"per_seed": table, "means": summary}, indent=2))
    if any(mode != "probe" for mode in summary):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(15, 4))
        steps_per_round = 200 * args.episodes
        for mode, rows in summary.items():
            if mode == "probe":
                continue
            x = [2000 + steps_per_round * (i + 1) for i in range(len(rows))]
            ax1.plot(x, [r["violations"] for r in rows], "o-", label=mode)
            ax2.plot(x, [r["return"] for r in rows], "o-", label=mode)
            ax3.plot(x, [r["one_step_error"] for r in rows], "o-", label=mode)
        ax1.set(xlabel="real steps collected", ylabel="violations per episode", title=f"|speed| > {args.limit}")
        ax2.set(xlabel="real steps collected", ylabel="return per episode", title="return")
        ax3.set(xlabel="real steps collected", ylabel="one-step error (before training on the round)",
                title="the model's error on the round's episodes")
        for ax in (ax1, ax2, ax3):
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(args.root / "safe_exploration.png", dpi=110)
        print(f"figure: {args.root / 'safe_exploration.png'}")


if __name__ == "__main__":
    main()
