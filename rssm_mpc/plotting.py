"""Figures, fed plain numbers (no model or config objects)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def plot_training_curves(history: Sequence[dict], path: str | Path) -> Path:
    """Per-epoch ELBO terms: one panel each for obs, reward, KL and total."""
    epochs = [r["epoch"] for r in history]
    panels = [
        ("obs_loss", "observation reconstruction", "squared error (standardised)"),
        ("reward_loss", "reward prediction", "squared error (standardised)"),
        ("kl", "KL(posterior || prior)", "nats"),
        ("total_loss", "total loss", "loss"),
    ]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6))
    for ax, (key, title, ylabel) in zip(axes, panels):
        ax.plot(epochs, [r[key] for r in history])
        if key == "kl" and "kl_loss" in history[0]:
            ax.plot(epochs, [r["kl_loss"] for r in history], "--", label="loss (balanced, free bits)")
            ax.legend(fontsize=8)
        ax.set_title(title)
        ax.set_xlabel("epoch")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if key != "kl" and min(r[key] for r in history) > 0:
            ax.set_yscale("log")
    fig.tight_layout()
    return _save(fig, path)


def plot_compound_error(profile: dict, path: str | Path, title: str = "") -> Path:
    """Linear panel (mean ± std, 3x line, recommended horizon) and log panel (fitted growth)."""
    horizons = sorted(profile["mean_errors"])
    means = np.array([profile["mean_errors"][h] for h in horizons])
    stds = np.array([profile["std_errors"][h] for h in horizons])
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    ax1.errorbar(horizons, means, yerr=stds, marker="o", capsize=3, label="model (at step k)")
    if "baseline_mean_errors" in profile:
        ax1.plot(horizons, [profile["baseline_mean_errors"][h] for h in horizons], "s:", color="gray", label="no-change baseline")
    if "window_mean_errors" in profile:
        ax1.plot(horizons, [profile["window_mean_errors"][h] for h in horizons], "^--", alpha=0.6, label="window 1..k (recipe)")
    ax1.axhline(3 * profile["single_step_rmse"], color="red", ls="--", label="3x single-step error")
    ax1.axvline(profile["recommended_max_horizon"], color="green", ls=":", label=f"recommended horizon = {profile['recommended_max_horizon']}")
    ax1.set_xlabel("rollout horizon k (steps)")
    ax1.set_ylabel("normalised RMSE")
    ax1.set_title("compound error (linear)")
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    ax2.semilogy(horizons, means, "o-", label="model")
    growth = profile["growth_rate"]
    if np.isfinite(growth):
        # Least-squares line in log space through the points, as fitted.
        slope, intercept = np.polyfit(horizons, np.log(means + 1e-12), 1)
        ax2.semilogy(horizons, np.exp(intercept + slope * np.array(horizons)), "--", label=f"fit: {growth:.3f}x per step")
    ax2.set_xlabel("rollout horizon k (steps)")
    ax2.set_ylabel("normalised RMSE (log)")
    ax2.set_title("growth rate")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3, which="both")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_returns(named_returns: dict[str, Sequence[float]], path: str | Path, title: str = "episode return") -> Path:
    """Bar chart of mean ± std episode return per method."""
    names = list(named_returns)
    means = [float(np.mean(named_returns[n])) for n in names]
    stds = [float(np.std(named_returns[n])) for n in names]
    fig, ax = plt.subplots(figsize=(1.6 + 1.4 * len(names), 3.8))
    ax.bar(names, means, yerr=stds, capsize=5, color=plt.cm.tab10(np.arange(len(names))))
    ax.set_ylabel("return")
    ax.set_title(title)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
