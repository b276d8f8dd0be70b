"""Figures, fed plain numbers (no model or config objects)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from rssm_mpc.files import atomic_write  # noqa: E402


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
    """Linear panel (mean ± std, 3x line, recommended horizon), log panel (fitted growth, the recipe's
    independent and Lipschitz reference curves) and, for models with confidence signals, a panel of the
    error against each signal (binned by the signal's deciles)."""
    horizons = sorted(profile["mean_errors"])
    means = np.array([profile["mean_errors"][h] for h in horizons])
    stds = np.array([profile["std_errors"][h] for h in horizons])
    confidence = profile.get("confidence") or {}
    panels = 3 if confidence else 2
    fig, axes = plt.subplots(1, panels, figsize=(5.5 * panels, 4.2))
    ax1, ax2 = axes[0], axes[1]
    ax1.errorbar(horizons, means, yerr=stds, marker="o", capsize=3, label="model (at step k)")
    if "baseline_mean_errors" in profile:
        ax1.plot(
            horizons,
            [profile["baseline_mean_errors"][h] for h in horizons],
            "s:",
            color="gray",
            label="no-change baseline",
        )
    if "window_mean_errors" in profile:
        ax1.plot(
            horizons,
            [profile["window_mean_errors"][h] for h in horizons],
            "^--",
            alpha=0.6,
            label="window 1..k (recipe)",
        )
    ax1.axhline(3 * profile["single_step_rmse"], color="red", ls="--", label="3x single-step error")
    ax1.axvline(
        profile["recommended_max_horizon"],
        color="green",
        ls=":",
        label=f"recommended horizon = {profile['recommended_max_horizon']}",
    )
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
        ax2.semilogy(
            horizons, np.exp(intercept + slope * np.array(horizons)), "--", label=f"fit: {growth:.3f}x per step"
        )
    curves = profile.get("reference_curves") or {}
    for name, style, label in (("independent", ":", "independent: sqrt(k) e1"),
                               ("lipschitz", "-.", f"Lipschitz bound, L={growth:.3f}")):  # fmt: skip
        if name in curves:
            values = [float(curves[name][h]) for h in horizons]
            ax2.semilogy(horizons, values, style, alpha=0.8, label=label)
    ax2.set_xlabel("rollout horizon k (steps)")
    ax2.set_ylabel("normalised RMSE (log)")
    ax2.set_title("growth rate and reference curves")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3, which="both")
    if confidence:
        ax3 = axes[2]
        for name, entry in sorted(confidence.items()):
            binned = entry["binned"]
            signal = np.asarray(binned["signal"], float)
            scale = signal.max() if signal.size and signal.max() > 0 else 1.0
            ax3.plot(signal / scale, binned["error"], "o-",
                     label=f"{name} (Spearman {entry['spearman_pooled']:.2f}; / {scale:.3g})")  # fmt: skip
        ax3.set_xlabel("signal (decile means, divided by the largest)")
        ax3.set_ylabel("normalised error of the prediction")
        ax3.set_title("error against confidence signal (all k)")
        ax3.legend(fontsize=7)
        ax3.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_forecast(result: dict, path: str | Path, truth=None, names: Sequence[str] | None = None,
                  history=None, title: str = "") -> Path:  # fmt: skip
    """Fan chart of a :func:`~rssm_mpc.diagnostics.forecast`: per observation dimension the median, the
    50% and 90% intervals (the forecast's ``intervals``, calibrated when it was given a calibration; else
    the 25-75% and 5-95% quantiles when present), the true future if given and the observed history before it."""
    levels = [float(x) for x in result["levels"]]
    q = np.asarray(result["quantiles"])
    mean = np.asarray(result["mean"])
    steps, dims = mean.shape
    names = list(names) if names is not None else [f"obs[{i}]" for i in range(dims)]
    fig, axes = plt.subplots(1, dims, figsize=(4.2 * dims, 3.6), squeeze=False)
    t_future = np.arange(1, steps + 1)

    def level(x):
        return q[levels.index(x)] if x in levels else None

    intervals = {float(c): v for c, v in (result.get("intervals") or {}).items()}
    calibrated = " (calibrated)" if result.get("calibrated") else ""

    for d, ax in enumerate(axes[0]):
        if history is not None:
            hist = np.asarray(history)[:, d]
            ax.plot(np.arange(-len(hist) + 1, 1), hist, color="black", lw=1, label="observed")
        for c, alpha in ((0.9, 0.18), (0.5, 0.35)):
            if c in intervals:
                lo, hi = (np.asarray(x) for x in intervals[c])
            else:
                lo, hi = level(round((1 - c) / 2, 6)), level(round((1 + c) / 2, 6))
            if lo is not None and hi is not None:
                ax.fill_between(t_future, lo[:, d], hi[:, d], color="tab:blue", alpha=alpha,
                                label=f"{c:.0%} interval{calibrated}")  # fmt: skip
        median = level(0.5)
        ax.plot(t_future, (median if median is not None else mean)[:, d], color="tab:blue", label="median")
        if truth is not None:
            ax.plot(t_future, np.asarray(truth)[:, d], "k--", lw=1, label="true")
        ax.axvline(0.5, color="gray", lw=0.8)
        ax.set_title(names[d])
        ax.set_xlabel("steps from the last observation")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    if title:
        fig.suptitle(f"{title} ({result['rollouts']} rollouts)")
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


def plot_open_loop_prediction(prediction: dict, path: str | Path, title: str = "") -> Path:
    """PlaNet's open-loop figure: per episode a row of true frames over a row of the model's, one column per
    step ahead (``prediction`` as :func:`~rssm_mpc.diagnostics.open_loop.open_loop_prediction` returns it)."""
    true, predicted, steps = np.asarray(prediction["true"]), np.asarray(prediction["predicted"]), prediction["steps"]
    rows, cols = 2 * true.shape[0], len(steps)
    fig, axes = plt.subplots(rows, cols, figsize=(1.6 * cols + 0.8, 1.6 * rows + 0.6), squeeze=False)
    for e in range(true.shape[0]):
        for j, k in enumerate(steps):
            for r, (frames, label) in enumerate(((true, "true"), (predicted, "model"))):
                ax = axes[2 * e + r, j]
                ax.imshow(frames[e, j].squeeze(-1) if frames.shape[-1] == 1 else frames[e, j],
                          cmap="gray" if frames.shape[-1] == 1 else None)  # fmt: skip
                ax.set_xticks([])
                ax.set_yticks([])
                if j == 0:
                    ax.set_ylabel(f"ep {e} {label}", fontsize=8)
                if 2 * e + r == 0:
                    ax.set_title(f"k={k}\nRMSE {prediction['rmse'][k]:.1f}", fontsize=8)
    fig.suptitle(title or "open-loop prediction (true over model)", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path) -> Path:
    """Save atomically (a complete figure or none), in the format of ``path``'s suffix."""
    path = Path(path)
    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120, format=path.suffix.lstrip(".") or "png"))
    finally:
        plt.close(fig)
    return path


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _cell_edges(xs: np.ndarray) -> np.ndarray:
    """Edges of cells centred on the sorted positions ``xs``, halfway between neighbours."""
    if len(xs) == 1:
        return np.array([xs[0] - 0.5, xs[0] + 0.5])
    mids = (xs[1:] + xs[:-1]) / 2
    return np.concatenate([[xs[0] - (mids[0] - xs[0])], mids, [xs[-1] + (xs[-1] - mids[-1])]])


def plot_lab_heatmap(
    rows: Sequence,
    columns: Sequence,
    returns,
    path: str | Path,
    axes: tuple[str, str] = ("rows", "columns"),
    errors: dict[int, float] | None = None,
    single_step_error: float | None = None,
    recommended_horizon: int | None = None,
    sweet_spot: tuple | None = None,
    plan_ms=None,
    random_return: float | None = None,
    title: str = "",
) -> Path:
    """Mean return over two planner settings, ``axes[0]`` (rows) x ``axes[1]`` (columns). With ``errors`` (the
    columns are planning horizons) the columns sit on a true horizon axis, with the compound-error curve, its
    3x-single-step line and the recommended horizon overlaid; else one column per value.

    Args:
        rows, columns: the grid's values of each setting (sorted).
        returns: ``[len(rows), len(columns)]`` mean returns (NaN where no cell ran).
        axes: the two settings' names, for the axis labels.
        errors: compound error at each open-loop horizon.
        sweet_spot: ``(row value, column value)`` of the cell to outline.
        plan_ms: like ``returns``, planning milliseconds per step, printed in each cell.
        random_return: a random policy's mean return, for the colour bar.
    """
    returns = np.asarray(returns, float)
    true_axis = bool(errors) and all(_is_number(c) for c in columns)
    xs = np.asarray(columns, float) if true_axis else np.arange(len(columns), dtype=float)
    edges = _cell_edges(xs)
    if true_axis:
        edges[0] = max(edges[0], 0.5)
    fig, ax = plt.subplots(figsize=(8.6, 5.2))
    mesh = ax.pcolormesh(edges, np.arange(len(rows) + 1) - 0.5, returns, cmap="viridis", shading="flat")
    finite = returns[np.isfinite(returns)]
    middle = (finite.min() + finite.max()) / 2 if finite.size else 0.0
    for i in range(len(rows)):
        for j, x in enumerate(xs):
            if not np.isfinite(returns[i, j]):
                continue
            text = f"{returns[i, j]:.0f}"
            if plan_ms is not None and np.isfinite(plan_ms[i][j]):
                text += f"\n{plan_ms[i][j]:.0f} ms"
            ax.text(
                x, i, text, ha="center", va="center", fontsize=8, color="black" if returns[i, j] > middle else "white"
            )
    if sweet_spot is not None and sweet_spot[0] in list(rows) and sweet_spot[1] in list(columns):
        i, j = list(rows).index(sweet_spot[0]), list(columns).index(sweet_spot[1])
        ax.add_patch(plt.Rectangle((edges[j], i - 0.5), edges[j + 1] - edges[j], 1, fill=False, ec="red", lw=2.5))
        spot = f"sweet spot {axes[0]}={sweet_spot[0]}, {axes[1]}={sweet_spot[1]}"
        ax.plot([], [], "s", mfc="none", mec="red", mew=2, label=spot)
    ax.set_yticks(range(len(rows)), [str(r) for r in rows])
    ax.set_xticks(xs, [str(c) for c in columns])
    ax.set_xlim(edges[0], edges[-1])
    ax.set_xlabel(axes[1])
    ax.set_ylabel(axes[0])
    bar = fig.colorbar(mesh, ax=ax, pad=0.12 if true_axis else 0.04)
    bar.set_label("mean episode return")
    if random_return is not None and finite.size and finite.min() <= random_return <= finite.max():
        bar.ax.axhline(random_return, color="red", lw=1.5)
        bar.ax.text(
            1.6, random_return, "random", color="red", fontsize=7, va="center", transform=bar.ax.get_yaxis_transform()
        )
    if true_axis:
        _overlay_compound_error(ax, edges, errors, single_step_error, recommended_horizon)
    elif sweet_spot is not None:
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13), frameon=False)
    ax.set_title(title or f"return over ({axes[0]}, {axes[1]})", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def _overlay_compound_error(ax, edges, errors: dict[int, float], single_step_error: float | None,
                            recommended_horizon: int | None) -> None:  # fmt: skip
    """The compound error at each horizon on a second y axis of a heatmap whose columns are horizons, with the
    3x-single-step line, the recommended horizon and one legend for both axes."""
    ax2 = ax.twinx()
    ks = [k for k in sorted(errors) if edges[0] <= k <= edges[-1]]
    ax2.plot(ks, [errors[k] for k in ks], "o-", color="orange", ms=3, lw=1.5, label="compound error at horizon")
    if single_step_error is not None:
        ax2.axhline(3 * single_step_error, color="orange", ls="--", lw=1, label="3x single-step error")
    if recommended_horizon is not None and edges[0] <= recommended_horizon <= edges[-1]:
        ax2.axvline(
            recommended_horizon, color="red", ls=":", lw=1.5, label=f"recommended horizon {recommended_horizon}"
        )
    ax2.set_ylabel("compound error (normalised RMSE)", color="darkorange")
    top = max([errors[k] for k in ks] + ([3 * single_step_error] if single_step_error is not None else []), default=1.0)
    ax2.set_ylim(0, top * 1.25)
    handles = ax.get_legend_handles_labels()
    more = ax2.get_legend_handles_labels()
    ax2.legend(
        handles[0] + more[0],
        handles[1] + more[1],
        fontsize=7,
        loc="upper center",
        bbox_to_anchor=(0.5, -0.13),
        ncol=4,
        frameon=False,
    )


def plot_lab_sweep(
    setting: str,
    values: Sequence,
    means: Sequence[float],
    sems: Sequence[float],
    path: str | Path,
    planner: str = "",
    baselines: dict[str, tuple[float, float]] | None = None,
    plan_ms: Sequence[float | None] | None = None,
    title: str = "",
) -> Path:
    """Mean return (± standard error) against one planner setting, with baselines as bands.

    Numbers sit on a true axis (logarithmic where all are positive and span a factor of 10 or more); other values
    (booleans, names) one per position.

    Args:
        setting: the setting's name, for the axis label.
        values: the setting's values, in order; ``means`` and ``sems`` the cells' returns at each.
        planner: the swept planner's name, for the legend.
        baselines: name -> ``(mean, standard error)``, e.g. random shooting.
        plan_ms: planning milliseconds per step of each point, printed beside it.
    """
    numeric = all(_is_number(v) for v in values)
    xs = [float(v) for v in values] if numeric else list(range(len(values)))
    fig, ax = plt.subplots(figsize=(6.8, 4.2))
    ax.errorbar(xs, means, yerr=sems, marker="o", capsize=3, label=f"{planner or 'planner'} (mean ± s.e.)")
    if plan_ms is not None:
        for x, y, ms in zip(xs, means, plan_ms):
            if ms is not None:
                ax.annotate(f"{ms:.0f} ms", (x, y), textcoords="offset points", xytext=(4, -12), fontsize=7)
    colors = iter(["tab:red", "tab:gray", "tab:green", "tab:purple"])
    for name, (mean, sem) in (baselines or {}).items():
        color = next(colors)
        ax.axhline(mean, color=color, ls="--", label=f"{name}: {mean:.0f}")
        ax.axhspan(mean - sem, mean + sem, color=color, alpha=0.15)
    if numeric and xs and min(xs) > 0 and max(xs) >= 10 * min(xs):
        ax.set_xscale("log")
    ax.set_xticks(xs, [str(v) for v in values])
    ax.minorticks_off()
    ax.set_xlabel(setting)
    ax.set_ylabel("mean episode return")
    ax.set_title(title or f"return against {setting}", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def plot_stability(
    profiles: dict[str, dict],
    returns: dict[str, dict] | None,
    path: str | Path,
    floors: dict[str, float] | None = None,
) -> Path:
    """Compound-error profiles side by side (left) and return against planning horizon (right).

    ``profiles``: label -> compound-error profile; ``returns``: label -> {horizon:
    {"mean", "std"}}; returns are drawn on each env's own scale, 0 = ``floors[label]``
    (a random policy; default the worst horizon), 1 = the best horizon.
    """
    panels = 2 if returns else 1
    fig, axes = plt.subplots(1, panels, figsize=(5.5 * panels, 4), squeeze=False)
    ax = axes[0, 0]
    for label, profile in profiles.items():
        hs = sorted(int(h) for h in profile["mean_errors"])
        errors = [profile["mean_errors"].get(str(h), profile["mean_errors"].get(h)) for h in hs]
        ax.plot(
            hs,
            errors,
            "o-",
            label=f"{label}: growth {profile['growth_rate']:.3f}x/step, trust H<={profile['recommended_max_horizon']}",
        )
        ax.axvline(profile["recommended_max_horizon"], color=ax.lines[-1].get_color(), ls=":", lw=1)
    ax.set(yscale="log", xlabel="open-loop horizon k", ylabel="normalised RMSE at step k", title="compound error")
    ax.legend(fontsize=8)
    if returns:
        ax = axes[0, 1]
        for label, by_h in returns.items():
            hs = sorted(int(h) for h in by_h)
            means = np.array([by_h[h]["mean"] for h in hs])
            low = (floors or {}).get(label, means.min())
            scale = max(means.max() - low, 1e-9)
            ax.plot(hs, (means - low) / scale, "o-", label=label)
        ax.set(xlabel="planning horizon H", ylabel="return (0: random or worst H, 1: best H)", title="planning")
        ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def plot_lab_compute(
    points: Sequence[tuple[str, int, float, float]],
    front: Sequence[tuple[int, float]],
    path: str | Path,
    random_return: float | None = None,
    title: str = "",
) -> Path:
    """Return against imagined model steps per control step (log scale), one marker per planner, the Pareto front.

    Args:
        points: ``(planner, model steps, mean return, standard error)`` per cell.
        front: ``(model steps, mean return)`` of the cells no cheaper cell beats.
    """
    fig, ax = plt.subplots(figsize=(7.5, 4.6))
    names = list(dict.fromkeys(p[0] for p in points))
    markers = "osD^vP*X<>"
    for i, name in enumerate(names):
        mine = [p for p in points if p[0] == name]
        marker = markers[i % len(markers)]
        ax.errorbar(
            [p[1] for p in mine], [p[2] for p in mine], yerr=[p[3] for p in mine], fmt=marker, capsize=3, label=name
        )
    if front:
        ax.plot([f[0] for f in front], [f[1] for f in front], "k--", alpha=0.5, label="Pareto front")
    if random_return is not None:
        ax.axhline(random_return, color="gray", ls=":", label="uniform random actions")
    ax.set_xscale("log")
    ax.set_xlabel("imagined model steps per control step")
    ax.set_ylabel("return (mean ± s.e.)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)
