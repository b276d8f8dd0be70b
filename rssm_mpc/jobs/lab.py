"""The planner sensitivity lab: one trained world model, a sweep of planner settings, one report.

``scripts/sweep_planner.py`` runs one Hydra job per cell of the sweep. Each cell loads the
checkpoint, plans on the same seeded episodes with the run's own planner settings (or with
``planner=<name>`` that group's defaults), the grid's and the cell's settings on top, and writes
``cell.json`` (:func:`run_lab_cell`). When every cell has returned, :class:`LabReport` gathers the
cells into ``lab.csv``, ``lab.json`` and ``lab.png`` in the sweep directory (:func:`write_lab_report`):
a heatmap of return over (N, H) with the compound-error curve, or return against the planner's
iterations beside random shooting, and the sweet spot. :func:`summarize_lab` does the
arithmetic on plain numbers.
"""

from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from rssm_mpc.data import load_dataset, split_episodes
from rssm_mpc.diagnostics import diagnose_compound_error
from rssm_mpc.evaluation import evaluate_policy
from rssm_mpc.jobs.build import build_agent, env_kwargs, job_logger, planning_precision, seed_everything, set_threads
from rssm_mpc.jobs.checks import check_lab_cell
from rssm_mpc.jobs.evaluate import EvaluatePhase, Planning
from rssm_mpc.jobs.rundir import (
    heldout_data_of_run,
    load_trained_run,
    refuse_existing,
    saved_profile,
    write_json,
)
from rssm_mpc.loggers import close_logger
from rssm_mpc.models import load_checkpoint
from rssm_mpc.plotting import plot_lab_compute, plot_lab_heatmap, plot_lab_iterations, plot_returns

CELL_FILE = "cell.json"
REPORT_FILES = ("lab.csv", "lab.json", "lab.png")
#: Settings shown first in the report's records, when a planner has them; a planner's other settings follow.
CELL_SETTINGS = (
    "name",
    "num_candidates",
    "horizon",
    "top_k",
    "iterations",
    "momentum",
    "warm_start",
    "return_best",
    "terminal_value",
    "gamma",
    "init_std",
    "min_std",
    "dtype",
)
CSV_COLUMNS = (
    "planner",
    "num_candidates",
    "horizon",
    "top_k",
    "iterations",
    "terminal_value",
    "episodes",
    "return_mean",
    "return_std",
    "return_sem",
    "plan_ms_per_step",
    "batched_step_ms",
    "model_steps",
    "compound_error_at_h",
    "eval_s",
    "job",
)


# --------------------------------------------------------------------------- one cell


def run_lab_cell(
    cfg: DictConfig,
    run_dir: Path,
    overrides: Sequence[str] = (),
    record: Callable[[Path], None] | None = None,
    sweeper: DictConfig | None = None,
) -> dict:
    """Plan with one cell's settings on the seeded episodes; write ``cell.json`` into ``run_dir``.

    The cell plans with the run's own planner settings (its checkpoint's), or with ``planner=<name>`` in
    ``overrides`` that group's defaults; the grid's ``grid_planner`` settings on top, then the cell's
    ``planner.<setting>=`` overrides (:func:`~rssm_mpc.jobs.checks.lab_cell_planner`). It prints which.

    Args:
        cfg: the cell's config (``configs/sweep_planner.yaml``).
        run_dir: the cell's own directory.
        overrides: the job's overrides (the grid's sweep and the command line's), which pick the planner
            settings and label the cell.
        record: writes the job's record into ``run_dir`` (:meth:`~rssm_mpc.jobs.hydra_job.HydraJob.write_record`),
            called once the cell is checked and its directory holds no earlier ``cell.json`` (a finished cell
            that ``resume=auto`` skips keeps its record).
        sweeper: the sweep's ``hydra.sweeper`` node (the grid), to say which of the cell's settings are the grid's.

    Returns:
        The record written to ``cell.json``: the planner settings, ``returns`` (one per
        episode, in seed order), ``return_mean``/``return_std``, ``plan_ms`` (one planning
        step at batch 1, ``timing_steps`` steps), ``batched_step_ms`` (one control step of
        all episodes together) and the wall time.
    """
    facts = check_lab_cell(cfg, overrides, sweeper)
    planner = facts["planner"]
    run_dir = Path(run_dir)
    if cfg.resume == "auto" and (run_dir / CELL_FILE).is_file():
        print(f"resume=auto: {run_dir / CELL_FILE} exists; this cell is done")
        return json.loads((run_dir / CELL_FILE).read_text())
    refuse_existing(
        run_dir, (CELL_FILE,), "choose another hydra.sweep.dir, or resume=auto to finish a sweep's missing cells"
    )
    if record is not None:
        record(run_dir)
    set_threads(cfg.threads)
    seed_everything(cfg.seed)
    run = load_trained_run(facts["checkpoint"], facts["value_checkpoint"], facts["device"])
    planner.horizon = facts["horizon"]
    full = OmegaConf.merge(OmegaConf.to_container(cfg, resolve=True), {"env": run.env_cfg})
    full.planner = planner  # replaced, not merged: the run's planner need not have the composed group's settings
    resolved = OmegaConf.to_container(full, resolve=True)
    run_dir.mkdir(parents=True, exist_ok=True)
    label = " ".join(
        o for o in overrides if not o.startswith(("checkpoint=", "value_checkpoint=", "launcher=", "grid=", "hydra."))
    )
    print(f"cell [{label}]: {facts['planner_source']}")
    logger = job_logger(cfg, f"lab__{run.env_cfg.name}__{planner.name}__H{planner.horizon}", run_dir, resolved)
    try:
        return cell_record(full, run, facts, logger, run_dir, overrides, label, resolved)
    finally:
        close_logger(logger)


def cell_record(cfg: DictConfig, run, facts: dict, logger, run_dir: Path, overrides: Sequence[str], label: str,
                resolved: dict) -> dict:  # fmt: skip
    """One cell's evaluation (:class:`~rssm_mpc.jobs.evaluate.EvaluatePhase`, as every planning job's) and its
    planning latency at batch 1; ``cell.json``."""
    value_module = run.value_module() if facts["terminal_value"] else None
    plan = Planning(run.model, run.action_spec, value_module, run.policy_module(), cfg.planner.horizon)
    t0 = time.perf_counter()
    evaluation = EvaluatePhase(cfg, lambda: plan, logger, run_dir).run()
    eval_s = time.perf_counter() - t0
    planned = evaluation["evaluation"]["planned"]
    plan_ms = planning_latency(cfg, plan) if cfg.timing_steps > 0 else None
    record = {
        "planner": cell_settings(cfg.planner),
        "model_steps": evaluation["imagined_steps_per_control_step"],
        "episodes": len(planned["returns"]),
        "seeds": planned["seeds"],
        "returns": planned["returns"],
        "return_mean": planned["mean"],
        "return_std": planned["std"],
        "plan_ms": plan_ms,
        "batched_step_ms": planned["seconds_per_step"] * 1e3,
        "eval_s": eval_s,
        "violations": evaluation["violations"],
        "safe_interventions": evaluation["safe_interventions"],
        "torch_threads": torch.get_num_threads(),
        "checkpoint": str(facts["checkpoint"]),
        "value_checkpoint": None if facts["value_checkpoint"] is None else str(facts["value_checkpoint"]),
        "overrides": list(overrides),
        "label": label,
        "config": resolved,
    }
    print(f"  return {planned['mean']:.1f} ± {planned['std']:.1f}; planning "
          f"{'-' if plan_ms is None else f'{plan_ms:.0f} ms'} per step; {eval_s:.0f} s")  # fmt: skip
    if logger is not None:
        for key in ("return_mean", "return_std", "batched_step_ms", "eval_s") + (("plan_ms",) if plan_ms else ()):
            logger.log_scalar(f"lab/{key}", record[key], step=0)
    write_json(run_dir / CELL_FILE, record)
    return record


def planning_latency(cfg: DictConfig, plan: Planning) -> float:
    """Milliseconds of one planning step of a fresh agent on one episode (the latency that batching hides)."""
    limit = env_kwargs(cfg.env)
    with planning_precision(plan.model, cfg.planner.dtype, plan.action_spec, report=False):
        single = build_agent(cfg.planner, plan.model, plan.action_spec, plan.value_module,
                             policy_module=plan.policy_module)  # fmt: skip
        timed = evaluate_policy(cfg.env.id, single, 1, cfg.eval.first_seed, cfg.timing_steps, str(plan.model.device),
                                env_kwargs=limit)  # fmt: skip
    return timed["seconds_per_step"] * 1e3


# --------------------------------------------------------------------------- the report


def load_cells(sweep_dir: str | Path) -> list[dict]:
    """The ``cell.json`` records of a sweep's job directories, in job order."""
    paths = sorted(Path(sweep_dir).glob(f"*/{CELL_FILE}"), key=lambda p: _job_number(p.parent.name))
    cells = []
    for path in paths:
        cell = json.loads(path.read_text())
        cell["job"] = path.parent.name
        cells.append(cell)
    return cells


def _job_number(name: str) -> tuple[int, str]:
    head = name.split("_", 1)[0]
    return (int(head), name) if head.isdigit() else (1 << 30, name)


def _paired_se(a: Sequence[float], b: Sequence[float]) -> float:
    """Standard error of the mean difference of two cells on the same seeded starts."""
    d = np.asarray(a, float) - np.asarray(b, float)
    return float(np.std(d, ddof=1) / math.sqrt(len(d))) if len(d) > 1 else 0.0


def _sem(values: Sequence[float]) -> float:
    return float(np.std(values, ddof=1) / math.sqrt(len(values))) if len(values) > 1 else 0.0


#: Shortfalls below this share of the spread of the cells' mean returns count as no shortfall.
PRACTICAL_TOLERANCE = 0.05


def _as_good(cell: dict, best: dict, spread: float) -> bool:
    """Whether ``cell`` falls short of ``best`` by no more than noise or a negligible amount:
    one standard error of the difference (paired on the shared starts), or
    ``PRACTICAL_TOLERANCE`` of ``spread`` (best minus worst mean), whichever is larger.

    Paired on the same starts, two planners that act almost alike differ by a tiny but
    consistent amount (a return of -99.8 against -98.7); the tolerance keeps such a difference
    from deciding the sweet spot.
    """
    if cell is best:
        return True
    diff = cell["return_mean"] - best["return_mean"]
    if cell["seeds"] == best["seeds"]:
        noise = _paired_se(cell["returns"], best["returns"])
    else:
        noise = math.hypot(_sem(cell["returns"]), _sem(best["returns"]))
    return diff >= -max(noise, PRACTICAL_TOLERANCE * spread)


def cell_settings(planner: DictConfig) -> dict:
    """A cell's planner settings for its record: :data:`CELL_SETTINGS` first, then the planner's others."""
    node = OmegaConf.to_container(planner, resolve=True) if isinstance(planner, DictConfig) else dict(planner)
    node.pop("_target_", None)
    return {
        **{k: node[k] for k in CELL_SETTINGS if k in node},
        **{k: v for k, v in node.items() if k not in CELL_SETTINGS},
    }


def model_steps(cell: dict) -> int:
    """Imagined model steps per control step of a cell (older records: N x H x iterations)."""
    p = cell["planner"]
    return cell.get("model_steps") or p["num_candidates"] * p["horizon"] * p.get("iterations", 1)


def main_planner(cells: Sequence[dict]) -> str:
    """The planner most cells plan with: the one the sweep is about; cells of other planners are its baselines."""
    names = [c["planner"]["name"] for c in cells]
    return max(dict.fromkeys(names), key=names.count)


def _cost(cell: dict) -> tuple:
    return (model_steps(cell), cell["planner"]["horizon"], cell.get("plan_ms") or 0.0)


def summarize_lab(
    cells: Sequence[dict],
    errors: dict[int, float] | None = None,
    recommended_horizon: int | None = None,
    single_step_error: float | None = None,
) -> dict:
    """The lab's table and findings, from the cells' records and the compound-error profile.

    Args:
        cells: :func:`run_lab_cell` records (``planner``, ``returns``, ``seeds``, ...).
        errors: compound error (normalised RMSE) at each open-loop horizon.
        recommended_horizon: the diagnostic's recommended horizon.
        single_step_error: the diagnostic's one-step error (for the 3x line).

    Returns:
        ``rows`` (one per cell, the CSV's columns), ``kind`` (``"grid"`` for an N x H grid,
        ``"iterations"`` for a sweep over CEM iterations, else ``"cells"``), and for a grid the
        ``sweet_spot`` (the cheapest cell, by model steps per planning step, that is as good as
        the best cell: short of it by at most one paired standard error or 5% of the spread of
        the cells' mean returns), ``best``, and how the sweet spot's horizon compares with the
        recommended one; for an iterations sweep, the random-shooting cell and the fewest
        iterations that beat it by more than one standard error.

    The sweet spot is where more candidates or a longer horizon stop paying: every cell that
    costs more is within noise of it or worse.
    """
    if not cells:
        raise ValueError("the sweep has no finished cells (no */cell.json in its directory)")
    errors = {int(k): float(v) for k, v in (errors or {}).items()}
    rows = [lab_row(cell, errors) for cell in cells]
    summary: dict[str, Any] = {
        "rows": rows,
        "recommended_horizon": recommended_horizon,
        "single_step_error": single_step_error,
        "errors": errors,
    }

    def varying(group):
        settings = {k for c in group for k in c["planner"]}
        return {k for k in settings if len({json.dumps(c["planner"].get(k)) for c in group}) > 1}

    main = main_planner(cells)
    cem = [c for c in cells if c["planner"]["name"] == main]
    shooting = [c for c in cells if c["planner"]["name"] != main]
    vary = varying(cem) if cem else set()
    summary["planner"] = main
    if vary and vary <= {"num_candidates", "horizon", "top_k"} and not shooting:
        summary.update(grid_findings(cem, recommended_horizon))
    elif (
        vary <= {"iterations"} and (vary or shooting) and all(c["planner"].get("iterations", 1) == 1 for c in shooting)
    ):
        summary.update(iterations_findings(cem, shooting))
    elif len({c["planner"]["name"] for c in cells}) > 1:
        # Planners against each other: return against compute, and the cells no cheaper cell beats.
        summary["kind"] = "planners"
        summary["pareto"] = [_point(c) for c in pareto_front(cells)]
        best = max(cells, key=lambda c: c["return_mean"])
        summary["best"] = _point(best)
    else:
        summary["kind"] = "cells"
    return summary


def lab_row(cell: dict, errors: dict[int, float]) -> dict:
    """One cell's row of the lab's table (the CSV's columns)."""
    p = cell["planner"]
    return {
        "planner": p["name"],
        "num_candidates": p.get("num_candidates"),
        "horizon": p["horizon"],
        "top_k": p.get("top_k"),
        "iterations": p.get("iterations"),
        "terminal_value": p.get("terminal_value"),
        "episodes": cell["episodes"],
        "return_mean": cell["return_mean"],
        "return_std": cell["return_std"],
        "return_sem": _sem(cell["returns"]),
        "plan_ms_per_step": cell.get("plan_ms"),
        "batched_step_ms": cell["batched_step_ms"],
        "model_steps": model_steps(cell),
        "compound_error_at_h": errors.get(int(p["horizon"])),
        "eval_s": cell["eval_s"],
        "job": cell.get("job", ""),
    }


def grid_findings(cem: Sequence[dict], recommended_horizon: int | None) -> dict:
    """An N x H grid: the best cell, the sweet spot (the cheapest as good as the best) and its horizon against
    the recommended one."""
    best = max(cem, key=lambda c: c["return_mean"])
    spread = best["return_mean"] - min(c["return_mean"] for c in cem)
    good = [c for c in cem if _as_good(c, best, spread)]
    spot = min(good, key=_cost)
    grid_h = sorted({c["planner"]["horizon"] for c in cem})
    out = {
        "kind": "grid",
        "best": _point(best),
        "sweet_spot": _point(spot),
        "as_good_as_best": [_point(c) for c in sorted(good, key=_cost)],
        "num_candidates": sorted({c["planner"]["num_candidates"] for c in cem}),
        "horizons": grid_h,
    }
    if recommended_horizon is not None:
        within = [h for h in grid_h if h <= recommended_horizon]
        nearest = max(within) if within else min(grid_h)
        h = spot["planner"]["horizon"]
        out["grid_horizon_for_recommended"] = nearest
        out["sweet_spot_vs_recommended"] = "matches" if h == nearest else ("shorter" if h < nearest else "longer")
    return out


def iterations_findings(cem: Sequence[dict], shooting: Sequence[dict]) -> dict:
    """The swept planner's iterations against one-round baselines (random shooting): the fewest iterations that
    beat the best baseline by more than one paired standard error."""
    rs = max(shooting, key=lambda c: c["return_mean"]) if shooting else None
    beats = None
    for c in sorted(cem, key=lambda c: c["planner"]["iterations"]):
        if rs is not None and c["return_mean"] - rs["return_mean"] > _paired_se(c["returns"], rs["returns"]):
            beats = c["planner"]["iterations"]
            break
    return {"kind": "iterations", "baseline": _point(rs) if rs else None, "iterations_to_beat_baseline": beats}


def pareto_front(cells: Sequence[dict]) -> list[dict]:
    """The cells no other cell beats on both counts (higher mean return at no more imagined model steps),
    cheapest first."""
    front, best = [], -math.inf
    for cell in sorted(cells, key=lambda c: (model_steps(c), -c["return_mean"])):
        if cell["return_mean"] > best:
            front.append(cell)
            best = cell["return_mean"]
    return front


def _point(cell: dict) -> dict:
    p = cell["planner"]
    return {
        "planner": p,
        "num_candidates": p.get("num_candidates"),
        "horizon": p["horizon"],
        "iterations": p.get("iterations"),
        "return_mean": cell["return_mean"],
        "return_sem": _sem(cell["returns"]),
        "plan_ms": cell.get("plan_ms"),
        "model_steps": model_steps(cell),
        "job": cell.get("job", ""),
    }


def lab_profile(cells: Sequence[dict], out_dir: Path) -> tuple[dict | None, str]:
    """The compound-error profile for the report and where it came from.

    With ``diagnose.profile=auto``: the training run's saved profile (its ``results.json``)
    when it reaches every cell's horizon, else the diagnostic rerun once to the longest one on
    the run's held-out episodes (``out_dir/diagnosis``).
    """
    checkpoints = {c["checkpoint"] for c in cells}
    if len(checkpoints) != 1:
        return None, f"no compound error: the cells plan with {len(checkpoints)} different checkpoints"
    ckpt = Path(checkpoints.pop())
    longest = max(int(c["planner"]["horizon"]) for c in cells)
    cfg = cells[0]["config"]
    source = cfg["diagnose"]["profile"]
    profile, path = saved_profile(ckpt.parent, source)
    if profile is not None and max(int(h) for h in profile["mean_errors"]) >= longest:
        return profile, f"saved by the training run ({path})" if source == "auto" else str(path)
    if source != "auto":
        return None, f"no compound error: {path} holds no profile reaching horizon {longest}"
    model, _ = load_checkpoint(ckpt, "cpu")
    data, _ = load_dataset(heldout_data_of_run(ckpt.parent))
    with torch.random.fork_rng():
        torch.manual_seed(cfg["seed"])
        profile = diagnose_compound_error(
            model,
            split_episodes(data),
            max_horizon=longest,
            warmup=cfg["diagnose"]["warmup"],
            stride=cfg["diagnose"]["stride"],
            scale=getattr(model, "obs_scale", None),
        )
    out = Path(out_dir) / "diagnosis.json"
    write_json(out, {"checkpoint": str(ckpt), "error_profile": profile})
    return profile, f"recomputed to horizon {longest} ({out})"


def random_reference(cells: Sequence[dict]) -> dict | None:
    """A uniform random policy on the cells' seeded starts (seeded as the training run's baseline)."""
    seeds = {tuple(c["seeds"]) for c in cells}
    if len(seeds) != 1:
        return None
    env_cfg = OmegaConf.create(cells[0]["config"]["env"])
    limit = env_kwargs(env_cfg)
    first, episodes = cells[0]["seeds"][0], len(cells[0]["seeds"])
    with torch.random.fork_rng():
        torch.manual_seed(first)
        return evaluate_policy(
            env_cfg.id, None, episodes, first, max(1000, limit.get("max_episode_steps", 0)), env_kwargs=limit
        )


def write_lab_report(sweep_dir: str | Path, out_dir: str | Path | None = None) -> dict:
    """Gather a sweep's cells into ``lab.csv``, ``lab.json`` and ``lab.png`` (in ``out_dir``,
    default the sweep directory; existing report files are never replaced)."""
    sweep_dir = Path(sweep_dir)
    out_dir = Path(out_dir) if out_dir is not None else sweep_dir
    for name in REPORT_FILES:
        if (out_dir / name).exists():
            raise FileExistsError(f"{out_dir / name} exists; refusing to overwrite it (give another output directory)")
    cells = load_cells(sweep_dir)
    if not cells:
        raise ValueError(f"{sweep_dir} holds no finished cells (*/{CELL_FILE})")
    out_dir.mkdir(parents=True, exist_ok=True)
    profile, profile_source = lab_profile(cells, out_dir)
    errors = {int(h): v for h, v in profile["mean_errors"].items()} if profile else {}
    recommended = int(profile["recommended_max_horizon"]) if profile else None
    single = float(profile["single_step_rmse"]) if profile else None
    summary = summarize_lab(cells, errors, recommended, single)
    random = random_reference(cells)
    summary["random_policy"] = (
        None
        if random is None
        else {"mean": random["mean"], "sem": _sem(random["returns"]), "returns": random["returns"]}
    )
    summary["profile_source"] = profile_source
    summary["sweep_dir"] = str(sweep_dir)
    first = cells[0]
    env_id = first["config"]["env"]["id"]
    title = f"{env_id}: {first['episodes']} seeded episodes per cell (seeds {first['seeds'][0]}-{first['seeds'][-1]})"
    plot_lab(summary, cells, random, out_dir / "lab.png", title)
    with open(out_dir / "lab.csv", "x", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        for r in summary["rows"]:
            writer.writerow({k: _csv_value(r[k]) for k in CSV_COLUMNS})
    write_json(out_dir / "lab.json", summary)
    print(format_lab(summary))
    print(f"lab report: {out_dir / 'lab.csv'}, {out_dir / 'lab.png'}")
    return summary


def plot_lab(summary: dict, cells: Sequence[dict], random: dict | None, path: Path, title: str) -> None:
    """``lab.png``: the heatmap of a grid, return against iterations, return against compute, or the cells' returns."""
    rows, errors = summary["rows"], summary["errors"]
    single, recommended = summary["single_step_error"], summary["recommended_horizon"]
    if summary["kind"] == "grid":
        ns, hs = summary["num_candidates"], summary["horizons"]
        table = np.full((len(ns), len(hs)), np.nan)
        ms = np.full((len(ns), len(hs)), np.nan)
        for r in rows:
            table[ns.index(r["num_candidates"]), hs.index(r["horizon"])] = r["return_mean"]
            ms[ns.index(r["num_candidates"]), hs.index(r["horizon"])] = r["plan_ms_per_step"] or np.nan
        spot = summary["sweet_spot"]
        plot_lab_heatmap(
            ns,
            hs,
            table,
            path,
            errors=errors,
            single_step_error=single,
            recommended_horizon=recommended,
            sweet_spot=(spot["num_candidates"], spot["horizon"]),
            plan_ms=ms,
            random_return=None if random is None else random["mean"],
            title=title,
        )
    elif summary["kind"] == "iterations":
        cem = sorted((r for r in rows if r["planner"] == summary["planner"]), key=lambda r: r["iterations"])
        baselines = {}
        if summary["baseline"]:
            rs = summary["baseline"]
            name = rs["planner"]["name"].replace("_", " ")
            baselines[f"{name} (N={rs['num_candidates']}, {rs['model_steps']} model steps)"] = (
                rs["return_mean"],
                rs["return_sem"],
            )
        if random is not None:
            baselines["uniform random actions"] = (random["mean"], _sem(random["returns"]))
        horizon = cem[0]["horizon"] if cem else rows[0]["horizon"]
        plot_lab_iterations(
            [r["iterations"] for r in cem],
            [r["return_mean"] for r in cem],
            [r["return_sem"] for r in cem],
            path,
            baselines=baselines,
            plan_ms=[r["plan_ms_per_step"] for r in cem],
            title=f"{title}, H={horizon}",
        )
    elif summary["kind"] == "planners":
        plot_lab_compute(
            [(r["planner"], r["model_steps"], r["return_mean"], r["return_sem"]) for r in rows],
            [(p["model_steps"], p["return_mean"]) for p in summary["pareto"]],
            path,
            random_return=None if random is None else random["mean"],
            title=title,
        )
    else:
        named = {c["label"] or c["job"]: c["returns"] for c in cells}
        plot_returns(named, path, title=title)


def _csv_value(value):
    if isinstance(value, float):
        return "" if not math.isfinite(value) else f"{value:.6g}"
    return "" if value is None else value


def format_lab(summary: dict) -> str:
    """The report as text: one line per cell, then the findings."""

    def shown(value, fmt=""):
        return "-" if value is None else format(value, fmt)

    lines = [
        f"{'planner':>16} {'N':>5} {'H':>3} {'K':>4} {'it':>3} {'steps':>7} {'return':>17} {'ms/step':>8} {'err@H':>7}"
    ]
    for r in summary["rows"]:
        lines.append(
            f"{r['planner']:>16} {shown(r['num_candidates']):>5} {r['horizon']:>3} {shown(r['top_k']):>4} "
            f"{shown(r['iterations']):>3} {r['model_steps']:>7} {r['return_mean']:>9.1f} ± {r['return_sem']:>5.1f} "
            f"{shown(r['plan_ms_per_step'], '.0f'):>8} {shown(r['compound_error_at_h'], '.3f'):>7}"
        )
    if summary.get("random_policy"):
        lines.append(f"uniform random actions on the same starts: {summary['random_policy']['mean']:.1f}")
    if summary["kind"] == "grid":
        s, b = summary["sweet_spot"], summary["best"]
        lines.append(
            f"best cell: N={b['num_candidates']} H={b['horizon']} ({b['return_mean']:.1f}); "
            f"sweet spot (the cheapest cell "
            f"as good as it, within noise): N={s['num_candidates']} H={s['horizon']} ({s['return_mean']:.1f})"
        )
        if summary.get("recommended_horizon") is not None:
            lines.append(
                f"diagnostic's recommended horizon: {summary['recommended_horizon']} (grid horizon "
                f"{summary['grid_horizon_for_recommended']}); the sweet spot's horizon "
                + {"matches": "matches it", "shorter": "is shorter", "longer": "is longer"}[
                    summary["sweet_spot_vs_recommended"]
                ]
            )
    elif summary["kind"] == "planners":
        front = ", ".join(
            f"{p['planner']['name']} ({p['model_steps']} steps: {p['return_mean']:.1f})" for p in summary["pareto"]
        )
        lines.append(f"return against imagined model steps per control step, the Pareto front: {front}")
    elif summary["kind"] == "iterations":
        beats = summary["iterations_to_beat_baseline"]
        if summary.get("baseline"):
            lines.append(
                f"{summary['planner']} beats {summary['baseline']['planner']['name']} "
                f"by more than one standard error from "
                + (f"{beats} iteration(s)" if beats else "no iteration count tried")
            )
    return "\n".join(lines)


class LabReport(Callback):
    """Hydra callback: when every cell of the sweep has returned, write the lab report."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        write_lab_report(Path(str(config.hydra.sweep.dir)))
