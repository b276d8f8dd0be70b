"""Does the compound-error growth rate predict which environment tolerates the longer planning horizon?

The reference recipe's stability question: train the same world model on two
environments, compare their compound-error profiles, then plan at several
horizons in each and see whether the environment whose error grows more slowly
is the one where longer horizons keep paying off.
"""

from __future__ import annotations

from typing import Mapping, Sequence


def horizon_returns(cells: Sequence[dict], num_candidates: int | None = None) -> dict[int, dict]:
    """Mean return per planning horizon from sweep cells (``rssm_mpc.jobs.lab`` records).

    Where a horizon was planned with several settings, the cell that spent the most
    imagined model steps per control step (``model_steps``; for records without it,
    the most candidates, then iterations) stands for it; ``num_candidates`` keeps only
    the cells planned with that many (one population size for every horizon).
    Only cells of the planner most cells use count (others are baselines).
    """
    best: dict[int, dict] = {}
    # The planner most cells plan with is the one swept; other planners' cells are baselines beside it.
    names = [c["planner"].get("name") for c in cells]
    main = max(dict.fromkeys(names), key=names.count) if names else None
    for cell in cells:
        planner = cell["planner"]
        if num_candidates is not None and int(planner.get("num_candidates", -1)) != num_candidates:
            continue
        if planner.get("name") != main:
            continue
        horizon = int(planner["horizon"])
        spent = int(cell.get("model_steps") or 0)
        key = (spent, int(planner.get("num_candidates", 0)), int(planner.get("iterations", 0)))
        if horizon not in best or key > best[horizon]["_key"]:
            best[horizon] = {"mean": float(cell["return_mean"]), "std": float(cell["return_std"]), "_key": key}
    return {h: {"mean": v["mean"], "std": v["std"]} for h, v in sorted(best.items())}


def tolerated_horizon(
    returns: Mapping[int, Mapping[str, float]], floor: float | None = None, tolerance: float = 0.1
) -> int:
    """The longest planning horizon whose mean return is within ``tolerance`` of the best.

    "Within" is measured on the scale from ``floor`` (a random policy's return;
    default: the worst horizon's) to the best horizon's return.
    """
    if not returns:
        raise ValueError("tolerated_horizon: no returns given")
    means = {int(h): float(r["mean"]) for h, r in returns.items()}
    best = max(means.values())
    low = min(means.values()) if floor is None else float(floor)
    threshold = best - tolerance * max(best - low, 0.0)
    return max(h for h, m in means.items() if m >= threshold)


def compare_stability(
    profiles: Mapping[str, Mapping],
    returns: Mapping[str, Mapping[int, Mapping[str, float]]] | None = None,
    floors: Mapping[str, float] | None = None,
    tolerance: float = 0.1,
) -> dict:
    """Rows per environment and the verdict.

    Args:
        profiles: label -> compound-error profile (``diagnose_compound_error``'s output).
        returns: label -> {horizon: {"mean", "std"}} from planning at several horizons.
        floors: label -> a random policy's mean return (the bottom of each return scale).
        tolerance: share of the random-to-best range a horizon may lose and still be "tolerated".

    Returns:
        ``rows`` (label -> growth rate, recommended horizon, one-step error and, with
        returns, the best and the tolerated planning horizon), ``predicted`` (the label
        with the slower error growth), ``observed`` (the label that tolerates the longer
        horizon; ``None`` on a tie) and ``agrees``.
    """
    if len(profiles) < 2:
        raise ValueError("compare_stability: give the profiles of at least two environments")
    rows = {}
    for label, profile in profiles.items():
        rows[label] = {
            "growth_rate": float(profile["growth_rate"]),
            "recommended_max_horizon": int(profile["recommended_max_horizon"]),
            "single_step_rmse": float(profile["single_step_rmse"]),
            "max_horizon": int(profile["max_horizon"]),
        }
    predicted = min(rows, key=lambda k: rows[k]["growth_rate"])
    out = {"rows": rows, "predicted": predicted, "observed": None, "agrees": None, "tolerance": tolerance}
    if returns:
        for label, by_h in returns.items():
            if label not in rows:
                raise ValueError(f"compare_stability: returns for {label!r} but no profile")
            means = {h: r["mean"] for h, r in by_h.items()}
            rows[label]["best_horizon"] = max(means, key=means.get)
            rows[label]["tolerated_horizon"] = tolerated_horizon(by_h, (floors or {}).get(label), tolerance)
            rows[label]["returns"] = {int(h): dict(r) for h, r in by_h.items()}
        if all("tolerated_horizon" in r for r in rows.values()):
            ranked = sorted(rows, key=lambda k: rows[k]["tolerated_horizon"], reverse=True)
            if rows[ranked[0]]["tolerated_horizon"] != rows[ranked[1]]["tolerated_horizon"]:
                out["observed"] = ranked[0]
                out["agrees"] = out["observed"] == predicted
    return out
