"""Is the ensemble's confidence calibrated? Three checks on held-out data (docs/uncertainty.md).

    python benchmarks/ensemble_calibration.py --run outputs/<ensemble run> \\
        [--restricted outputs/<ensemble run on narrow data> --outside <dataset folder of episodes outside it>]
    python benchmarks/ensemble_calibration.py --make-narrow /tmp/narrow      # the narrow data, first

``--make-narrow DIR`` collects Pendulum random episodes with small torques (|a| <= 0.5) and keeps those that
never rise above the horizontal (cos theta < 0 throughout: low-energy swings near the bottom) as ``DIR/train``
and ``DIR/heldout``; the episodes that do rise go to ``DIR/outside``. Train on it with
``scripts/train.py model=rssm_ensemble collect.load_from=DIR/...``: the upright half of the circle is then
outside the model's data.

1. Ranking: the Spearman rank correlation, per horizon k, between each confidence signal of a prediction and
   its true error (normalised RMSE), on the run's held-out episodes (the diagnostic's own computation), or on
   ``--on`` (a dataset folder).
2. Coverage: how often the Monte-Carlo forecast's 50% and 90% central intervals (members x latent samples)
   contain the truth, per horizon, on the same episodes; and how well the forecast's spread (members x latent
   samples) ranks its mean's error (Spearman per horizon), as do its two parts: the spread of the members' mean
   forecasts (their disagreement) and the members' mean spread of their own draws.
   2b. The expected error (``rssm_mpc.diagnostics.expected_error``: the filter's residual, the spread and the
   errors of the most similar fitted start points, its analogs), fitted on some held-out episodes
   (``--fit-on``, default the run's; without ``--on``, the even-numbered ones) every ``--fit-stride`` steps and
   checked on others: its Spearman with the error, and the same fit's without its analogs.
3. Out of distribution (with ``--restricted``): a model trained on data that covers only part of the state
   space; its one-step signals on held-out episodes like its training data ("inside") against episodes that
   leave it (``--outside``, e.g. full-range random episodes): medians and their ratio.

Writes ``--out`` (JSON) and prints the tables.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from rssm_mpc.data import load_dataset, split_episodes
from rssm_mpc.diagnostics import (
    calibrate_forecast,
    confidence_values,
    diagnose_compound_error,
    expected_error,
    forecast_coverage,
    spearman,
)
from rssm_mpc.files import write_json
from rssm_mpc.jobs.rundir import data_of_run
from rssm_mpc.models import load_checkpoint


def make_narrow(folder: Path, episodes: int, seed: int) -> None:
    from rssm_mpc import keys
    from rssm_mpc.data import ScaledRandomPolicy, collect_episodes, make_env, save_dataset

    for split, offset, count in (("train", 0, episodes), ("heldout", 10_000, max(episodes // 5, 20))):
        env = make_env("Pendulum-v1", seed=seed + offset)
        torch.manual_seed(seed + offset)
        data = collect_episodes(env, count, policy=ScaledRandomPolicy(env.action_spec, 0.25))
        env.close()
        parts = split_episodes(data)
        low = [e for e in parts if float(e[keys.OBSERVATION][:, 0].max()) < 0.0]
        high = [e for e in parts if float(e[keys.OBSERVATION][:, 0].max()) >= 0.0]
        for name, kept in ((split, low), ("outside" if split == "heldout" else None, high)):
            if name is None or not kept:
                continue
            for i, e in enumerate(kept):
                e.set(keys.TRAJ_ID, torch.full_like(e.get(keys.TRAJ_ID), i))
            save_dataset(torch.cat(kept), folder / name, {
                "env_id": "Pendulum-v1", "env_version": 1, "split": name, "env_seed": seed + offset,
                "torch_seed": seed + offset,
                "policy": "uniform random over the central 0.25 of the action bounds; episodes kept "
                + ("whose cos(theta) stays < 0" if name != "outside" else "that rise above the horizontal"),
            })  # fmt: skip
            print(f"{folder / name}: {len(kept)} of {count} episodes")


def row(label: str, cells) -> None:
    """One markdown table row."""
    print(f"| {label} | " + " | ".join(cells) + " |")


def ranking_rows(label: str, result: dict, key: str, ks, interval_label: str = "its 90% interval") -> None:
    """A ranking ``result[key]`` per horizon and, below it, its interval ``result[key + "_interval"]``."""
    row(label, (f"{result[key][k]:.2f}" for k in ks))
    row(interval_label, ("{:.2f}-{:.2f}".format(*result[key + "_interval"][k]) for k in ks))


def run_data(run: Path):
    model, _ = load_checkpoint(run / "checkpoint.pt")
    data, _ = load_dataset(data_of_run(run, "heldout"))
    return model, split_episodes(data)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", type=Path, default=None, help="a training run of model=rssm_ensemble")
    parser.add_argument("--make-narrow", type=Path, default=None, help="write the narrow data here and stop")
    parser.add_argument("--episodes", type=int, default=400, help="--make-narrow: random episodes collected")
    parser.add_argument("--on", type=Path, default=None,
                        help="checks 1 and 2 on this dataset folder instead of the run's held-out episodes (for "
                        "example a planner's, saved by scripts/evaluate.py eval.save_episodes=true)")  # fmt: skip
    parser.add_argument("--restricted", type=Path, default=None, help="an ensemble run on narrow data")
    parser.add_argument("--outside", type=Path, default=None, help="a dataset folder of episodes outside it")
    parser.add_argument("--subset", default=None,
                        help="comma-separated member indices: check the ensemble of those members only (the "
                        "members train independently: a subset is a trained smaller ensemble)")  # fmt: skip
    parser.add_argument("--samples", type=int, default=16, help="latent draws per member in the forecasts")
    parser.add_argument("--latent-draws", default="both", choices=("both", "posterior", "prior"),
                        help="which latents the forecast's draws sample (check 2; the others take their mode); "
                        "other than both, its spread also ranks the default forecast's errors")
    parser.add_argument("--fit-on", type=Path, default=None,
                        help="fit the expected error on this dataset folder (default: the run's held-out episodes; "
                        "without --on, their even-numbered ones, checked on the odd-numbered)")  # fmt: skip
    parser.add_argument("--horizon", type=int, default=15)
    parser.add_argument("--stride", type=int, default=5, help="steps between start points (checks 1 and 2)")
    parser.add_argument("--fit-stride", type=int, default=1,
                        help="steps between the start points the expected error is fitted on (check 2b: its analogs)")
    parser.add_argument("--analogs", type=int, default=10, help="the expected error's analogs (check 2b; 0: none)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("ensemble_calibration.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    if args.make_narrow is not None:
        make_narrow(args.make_narrow, args.episodes, args.seed)
        return
    if args.run is None:
        raise SystemExit("give --run (or --make-narrow)")
    report = {"run": str(args.run)}

    model, episodes = run_data(args.run)
    if args.subset is not None:
        if not hasattr(model, "subset"):
            raise SystemExit(f"--subset: {args.run} holds a {type(model).__name__}, not an ensemble")
        model = model.subset(int(i) for i in args.subset.split(","))
        report["subset"] = args.subset
    if args.on is not None:
        episodes = split_episodes(load_dataset(args.on)[0])
        report["episodes"] = str(args.on)
    scale = getattr(model, "obs_scale", None)
    profile = diagnose_compound_error(model, episodes, max_horizon=args.horizon, scale=scale, stride=args.stride)
    ks = [k for k in (1, 2, 3, 5, 10, 15) if k <= args.horizon]
    print(f"1. Spearman(signal, error) on {profile['samples_per_horizon']} held-out predictions per horizon")
    print("| signal | " + " | ".join(f"k={k}" for k in ks) + " | pooled |")
    print("|---|" + "---|" * (len(ks) + 1))
    for name, entry in sorted(profile["confidence"].items()):
        cells = " | ".join(f"{entry['spearman'][k]:.2f}" for k in ks)
        print(f"| {name} | {cells} | {entry['spearman_pooled']:.2f} |")
    report["ranking"] = {name: entry["spearman"] for name, entry in profile["confidence"].items()}
    report["error_profile"] = {k: profile["mean_errors"][k] for k in ks}

    settings = dict(horizon=args.horizon, samples=args.samples, stride=args.stride)
    cross_check = args.latent_draws != "both"  # rank the default forecast's errors, the ones that matter, by it
    coverage = forecast_coverage(model, episodes, latent_draws=args.latent_draws, points=cross_check, **settings)
    points = coverage.pop("points", None)
    print(f"\n2. forecast coverage ({coverage['rollouts']} rollouts, {coverage['starts']} start points, "
          f"latent_draws={args.latent_draws})")
    print("| interval | " + " | ".join(f"k={k}" for k in ks) + " |")
    print("|---|" + "---|" * len(ks))
    for level in (0.5, 0.9):
        row(f"{level:.0%}", (f"{coverage['coverage'][level][k]:.0%}" for k in ks))
    ranking_rows("Spearman(spread, error of the mean)", coverage, "ranking", ks,
                 "its 90% interval (a bootstrap of the episodes)")  # fmt: skip
    row("the same, were the truth one of its rollouts", (f"{coverage['ranking_if_calibrated'][k]:.2f}" for k in ks))
    for name, what in (("between", "the members' mean forecasts' spread (disagreement)"),
                       ("within", "the members' own draws' spread")):  # fmt: skip
        ranking_rows(f"Spearman({what}, error of the mean)", coverage, f"ranking_{name}_members", ks)
    if cross_check:
        default = forecast_coverage(model, episodes, points=True, **settings)["points"]
        cross = {k: spearman(points["spread"][:, k - 1], default["error"][:, k - 1]) for k in ks}
        coverage["ranking_of_default_errors"] = cross
        row("Spearman(spread, error of the default forecast's mean)", (f"{cross[k]:.2f}" for k in ks))
        for name, errors in ((args.latent_draws, points["error"]), ("both", default["error"])):
            medians = [float(errors[:, k - 1].median()) for k in ks]
            row(f"median error of the mean, latent_draws={name}", (f"{m:.3f}" for m in medians))
    what = "Spearman(the filter's residual at the start, error of the mean)"
    ranking_rows(what, coverage, "ranking_filter_residual", ks)
    for name in ("spread", "error"):
        ratios = coverage[name + "_range"]
        row(f"{name}: 90th / 10th percentile over the start points", (f"{ratios[k]:.1f}" for k in ks))
    report["coverage"] = coverage

    # The expected error (the filter's residual and the spread, weighted per step): fitted on some episodes,
    # checked on others.
    if args.latent_draws == "both":
        if args.on is None and args.fit_on is None:
            fit, check, where = episodes[0::2], episodes[1::2], "the even-numbered episodes, checked on the odd"
        else:
            fit = split_episodes(load_dataset(args.fit_on)[0]) if args.fit_on is not None else run_data(args.run)[1]
            check, where = episodes, f"{args.fit_on or 'the run' + chr(39) + 's held-out episodes'}, checked on these"
        fitted = calibrate_forecast(model, fit, analogs=args.analogs, **{**settings, "stride": args.fit_stride})
        checked = forecast_coverage(model, check, calibration=fitted, points=True, **settings)
        points = checked.pop("points")
        print(f"\n2b. expected error, fitted on {where} ({fitted['starts']} start points, stride "
              f"{args.fit_stride}, analogs={args.analogs}), checked on {checked['starts']}")  # fmt: skip
        print("| signal | " + " | ".join(f"k={k}" for k in ks) + " |")
        print("|---|" + "---|" * len(ks))
        for name, what in (("ranking", "Spearman(spread, error of the mean)"),
                           ("ranking_filter_residual", "Spearman(filter's residual, error)")):  # fmt: skip
            ranking_rows(what, checked, name, ks)
        if "analogs" in fitted:  # the same fit without its analogs: the residual and the spread alone
            plain = expected_error({**fitted, "analogs": None}, points["filter_residual"], points["spread"])
            without = {k: spearman(plain[:, k - 1], points["error"][:, k - 1]) for k in ks}
            checked["ranking_expected_error_without_analogs"] = without
            row("Spearman(expected error without its analogs, error)", (f"{without[k]:.2f}" for k in ks))
        ranking_rows("Spearman(expected error, error)", checked, "ranking_expected_error", ks)
        row("median error / expected error", (f"{checked['expected_error_ratio'][k]:.2f}" for k in ks))
        shares = fitted["expected_error"]["residual_share"]
        row("the residual's share of the fitted mix", (f"{shares[k - 1]:.2f}" for k in ks))
        report["expected_error"] = {"fit": fitted, "checked": checked, "where": where}

    if args.restricted is not None:
        if args.outside is None:
            raise SystemExit("--restricted needs --outside (episodes that leave its training data)")
        narrow, inside = run_data(args.restricted)
        outside = split_episodes(load_dataset(args.outside)[0])
        values_in = confidence_values(narrow, inside)
        values_out = confidence_values(narrow, outside)
        print("\n3. one-step signals of the narrow-data model: held-out episodes like its data vs outside it")
        print("| signal | median inside | median outside | ratio |")
        print("|---|---|---|---|")
        report["out_of_distribution"] = {}
        for name in sorted(values_in):
            a, b = float(values_in[name].median()), float(values_out[name].median())
            print(f"| {name} | {a:.4g} | {b:.4g} | {b / a:.2f}x |")
            report["out_of_distribution"][name] = {"inside": a, "outside": b, "ratio": b / a}
        profile_out = diagnose_compound_error(narrow, outside, max_horizon=args.horizon, scale=narrow.obs_scale)
        report["out_of_distribution"]["ranking_outside"] = {
            name: entry["spearman"] for name, entry in profile_out["confidence"].items()
        }
    write_json(args.out, report)
    print(f"\nwritten: {args.out}")
    print(json.dumps({"one_step_error": profile["mean_errors"][1]}))


if __name__ == "__main__":
    main()
