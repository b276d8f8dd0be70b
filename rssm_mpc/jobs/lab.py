"""The planner sensitivity lab: one trained world model, a sweep of planner settings, one report.

``scripts/sweep_planner.py`` runs one Hydra job per cell of the sweep. Each cell loads the
checkpoint, plans on the same seeded episodes with the run's own planner settings (or with
``planner=<name>`` that group's defaults), the grid's and the cell's settings on top, and writes
``cell.json`` (:func:`run_lab_cell`). When every cell has returned, :class:`LabReport` gathers the
cells into ``lab.csv``, ``lab.json`` and ``lab.png`` in the sweep directory (:func:`write_lab_report`):
a heatmap of return over the two settings a grid varies (with the compound-error curve where one is the
horizon), return against the one setting a sweep varies beside its baselines, or return against compute
for planners against each other, and the sweet spot. :func:`summarize_lab` does the arithmetic on plain
numbers.

The lab names no planner setting beyond ``name`` and ``horizon``, which every planner has: each cell
records its planner class's :attr:`~rssm_mpc.planners.PlannerBase.sweepable` settings, and the report's
columns and axes come from those and from the settings that vary among the cells.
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
from rssm_mpc.jobs.build import (
    build_agent,
    env_kwargs,
    job_logger,
    planner_class,
    planning_precision,
    seed_everything,
    set_threads,
)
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
from rssm_mpc.plotting import plot_lab_compute, plot_lab_heatmap, plot_lab_sweep, plot_returns

CELL_FILE = "cell.json"
REPORT_FILES = ("lab.csv", "lab.json", "lab.png")
#: The report's columns after the planner settings: the cell's measurements.
METRIC_COLUMNS = (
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
#: The settings every planner has: the report's first columns, as ``planner`` (the name) and ``horizon``.
COMMON_SETTINGS = ("name", "horizon")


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
        The record written to ``cell.json``: the planner settings (``name``, ``horizon``, the planner
        class's ``sweepable`` settings, then its others), ``sweepable``, ``model_steps`` (imagined model
        steps per control step), ``returns`` (one per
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
    sweepable = list(planner_class(cfg.planner).sweepable)
    record = {
        "planner": cell_settings(cfg.planner, sweepable),
        "sweepable": sweepable,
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


def _noise(cell: dict, other: dict) -> float:
    """One standard error of the difference of two cells' mean returns: paired where they share their starts."""
    if cell["seeds"] == other["seeds"]:
        return _paired_se(cell["returns"], other["returns"])
    return math.hypot(_sem(cell["returns"]), _sem(other["returns"]))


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
    return diff >= -max(_noise(cell, best), PRACTICAL_TOLERANCE * spread)


def cell_settings(planner: DictConfig | dict, sweepable: Sequence[str] = ()) -> dict:
    """A cell's planner settings for its record: ``name``, ``horizon`` and the planner's ``sweepable`` settings
    first, in that order, then its others."""
    node = OmegaConf.to_container(planner, resolve=True) if isinstance(planner, DictConfig) else dict(planner)
    node.pop("_target_", None)
    first = (*COMMON_SETTINGS, *sweepable)
    return {
        **{k: node[k] for k in first if k in node},
        **{k: v for k, v in node.items() if k not in first},
    }


def model_steps(cell: dict) -> int | None:
    """Imagined model steps per control step of a cell, as its evaluation counted them (``None`` for a record
    without them)."""
    return cell.get("model_steps")


def main_planner(cells: Sequence[dict]) -> str:
    """The planner most cells plan with: the one the sweep is about; cells of other planners are its baselines."""
    names = [c["planner"]["name"] for c in cells]
    return max(dict.fromkeys(names), key=names.count)


def _cost(cell: dict) -> tuple:
    """Cheapest first: by imagined model steps (cells without them last), then horizon and planning time."""
    steps = model_steps(cell)
    return (steps is None, steps or 0, cell["planner"]["horizon"], cell.get("plan_ms") or 0.0)


def _key(value) -> str:
    """A setting's value as a hashable key (lists and mappings included)."""
    return json.dumps(value, sort_keys=True)


def _order(value) -> tuple:
    """Sort key of a setting's values: numbers by size, then the others (booleans, names, ``None``) by text."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return (0, value, "")
    return (1, 0, _key(value))


def setting_values(cells: Sequence[dict], setting: str) -> list:
    """The distinct values of a planner setting among ``cells``, sorted (numbers by size)."""
    values = {_key(c["planner"].get(setting)): c["planner"].get(setting) for c in cells}
    return sorted(values.values(), key=_order)


def varying_settings(cells: Sequence[dict]) -> list[str]:
    """The planner settings whose values differ among ``cells`` (a setting some cells lack included), in the
    order of the cells' records."""
    names = list(dict.fromkeys(k for c in cells for k in c["planner"]))
    return [k for k in names if len({_key(c["planner"].get(k)) for c in cells}) > 1]


def _determines(cells: Sequence[dict], axis: str, setting: str) -> bool:
    """Whether ``setting`` follows ``axis`` among ``cells``: cells with the same value of one share the other's."""
    seen: dict[str, str] = {}
    for c in cells:
        a, s = _key(c["planner"].get(axis)), _key(c["planner"].get(setting))
        if seen.setdefault(a, s) != s:
            return False
    return True


def sweep_axes(cells: Sequence[dict]) -> list[str] | None:
    """The settings one planner's cells were swept over: those that vary, less any that follows another one
    (K = 10% of N elites follows N), ``horizon`` last; ``None`` where two cells share every axis value (no grid).

    The axes are picked in the records' order (``name``, ``horizon``, the planner's ``sweepable`` settings, then
    its others), so that of two settings that follow each other the planner's first one is the axis.
    """
    axes: list[str] = []
    for setting in varying_settings(cells):
        if not any(_determines(cells, a, setting) for a in axes):
            axes.append(setting)
    if len({tuple(_key(c["planner"].get(a)) for a in axes) for c in cells}) < len(cells):
        return None
    return sorted(axes, key=lambda a: a == "horizon")


def report_settings(cells: Sequence[dict]) -> list[str]:
    """The planner settings the report's columns show, after ``planner`` and ``horizon``: the ``sweepable``
    settings the cells record (in order of first appearance), then the others that vary among the cells (all of
    them for records without ``sweepable``)."""
    names = list(dict.fromkeys(s for c in cells for s in c.get("sweepable", ())))
    names += [s for s in varying_settings(cells) if s not in names]
    return [s for s in names if s not in COMMON_SETTINGS and s not in METRIC_COLUMNS]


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
        ``columns`` (the CSV's: ``planner``, ``horizon``, the settings of :func:`report_settings`, then
        :data:`METRIC_COLUMNS`), ``rows`` (one per cell), ``planner`` (the main planner, :func:`main_planner`)
        and ``kind``, by what the main planner's cells vary (:func:`sweep_axes`):

        - ``"grid"``: two settings, no other planner: ``axes`` (``[rows, columns]``, the horizon last),
          ``values`` (each axis's values) and the findings of :func:`best_cells`, with the horizon against the
          recommended one where the horizon is an axis;
        - ``"sweep"``: one setting (``setting``, ``axes``, ``values``), beside at most one cell of each other
          planner (its baselines): :func:`best_cells`, ``baseline`` (the best one) and ``beats_baseline_from``
          (:func:`sweep_findings`);
        - ``"planners"``: several planners otherwise: the ``pareto`` front of return against imagined model
          steps and the ``best`` cell;
        - ``"cells"``: anything else (the cells' returns side by side).
    """
    if not cells:
        raise ValueError("the sweep has no finished cells (no */cell.json in its directory)")
    errors = {int(k): float(v) for k, v in (errors or {}).items()}
    settings = report_settings(cells)
    summary: dict[str, Any] = {
        "columns": ["planner", "horizon", *settings, *METRIC_COLUMNS],
        "rows": [lab_row(cell, errors, settings) for cell in cells],
        "recommended_horizon": recommended_horizon,
        "single_step_error": single_step_error,
        "errors": errors,
    }
    main = main_planner(cells)
    mine = [c for c in cells if c["planner"]["name"] == main]
    others = [c for c in cells if c["planner"]["name"] != main]
    axes = sweep_axes(mine)
    summary["planner"] = main
    one_each = len({c["planner"]["name"] for c in others}) == len(others)
    if axes is not None and len(axes) == 2 and not others:
        summary.update(grid_findings(mine, axes, recommended_horizon))
    elif axes is not None and len(axes) == 1 and one_each:
        summary.update(sweep_findings(mine, others, axes[0], recommended_horizon))
    elif others:
        # Planners against each other: return against compute, and the cells no cheaper cell beats.
        summary["kind"] = "planners"
        summary["pareto"] = [_point(c) for c in pareto_front(cells)]
        summary["best"] = _point(max(cells, key=lambda c: c["return_mean"]))
    else:
        summary["kind"] = "cells"
    return summary


def lab_row(cell: dict, errors: dict[int, float], settings: Sequence[str] = ()) -> dict:
    """One cell's row of the lab's table: ``planner``, ``horizon``, the given planner ``settings`` (``None``
    where the cell's planner has none), then :data:`METRIC_COLUMNS`."""
    p = cell["planner"]
    return {
        "planner": p["name"],
        "horizon": p["horizon"],
        **{s: p.get(s) for s in settings},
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


def best_cells(cells: Sequence[dict]) -> dict:
    """``best`` (the highest mean return), ``sweet_spot`` (the cheapest cell, by :func:`model_steps`, that is as
    good as the best: short of it by at most one paired standard error or 5% of the spread of the cells' mean
    returns) and ``as_good_as_best`` (those cells, cheapest first).

    The sweet spot is where spending more stops paying: every cell that costs more is within noise of it or
    worse. Cells whose records lack their model steps come after those with them.
    """
    best = max(cells, key=lambda c: c["return_mean"])
    spread = best["return_mean"] - min(c["return_mean"] for c in cells)
    good = sorted((c for c in cells if _as_good(c, best, spread)), key=_cost)
    return {"best": _point(best), "sweet_spot": _point(good[0]), "as_good_as_best": [_point(c) for c in good]}


def _horizon_findings(spot: dict, horizons: Sequence[int], recommended_horizon: int | None) -> dict:
    """The sweet spot's horizon against the diagnostic's recommended one (the longest swept horizon within it)."""
    if recommended_horizon is None:
        return {}
    within = [h for h in horizons if h <= recommended_horizon]
    nearest = max(within) if within else min(horizons)
    h = spot["planner"]["horizon"]
    return {
        "grid_horizon_for_recommended": nearest,
        "sweet_spot_vs_recommended": "matches" if h == nearest else ("shorter" if h < nearest else "longer"),
    }


def grid_findings(cells: Sequence[dict], axes: Sequence[str], recommended_horizon: int | None) -> dict:
    """A grid over two settings of one planner: its ``axes`` and ``values``, :func:`best_cells`, and where the
    horizon is an axis, the sweet spot's horizon against the recommended one."""
    values = {a: setting_values(cells, a) for a in axes}
    out = {"kind": "grid", "axes": list(axes), "values": values, **best_cells(cells)}
    if "horizon" in axes:
        out.update(_horizon_findings(out["sweet_spot"], values["horizon"], recommended_horizon))
    return out


def sweep_findings(cells: Sequence[dict], baselines: Sequence[dict], setting: str,
                   recommended_horizon: int | None = None) -> dict:  # fmt: skip
    """One setting of one planner swept, beside baselines (other planners' cells): :func:`best_cells`, the
    ``baseline`` with the highest mean return and ``beats_baseline_from``, the smallest value of the setting
    whose cell beats it by more than one paired standard error (``None`` where none does)."""
    values = setting_values(cells, setting)
    out = {"kind": "sweep", "setting": setting, "axes": [setting], "values": {setting: values}, **best_cells(cells)}
    if setting == "horizon":
        out.update(_horizon_findings(out["sweet_spot"], values, recommended_horizon))
    base = max(baselines, key=lambda c: c["return_mean"]) if baselines else None
    beats = None
    for c in sorted(cells, key=lambda c: _order(c["planner"].get(setting))):
        if base is not None and c["return_mean"] - base["return_mean"] > _noise(c, base):
            beats = c["planner"].get(setting)
            break
    return {**out, "baseline": _point(base) if base else None, "beats_baseline_from": beats}


def pareto_front(cells: Sequence[dict]) -> list[dict]:
    """The cells no other cell beats on both counts (higher mean return at no more imagined model steps),
    cheapest first; cells whose records lack their model steps are left out."""
    front, best = [], -math.inf
    counted = [c for c in cells if model_steps(c) is not None]
    for cell in sorted(counted, key=lambda c: (model_steps(c), -c["return_mean"])):
        if cell["return_mean"] > best:
            front.append(cell)
            best = cell["return_mean"]
    return front


def _point(cell: dict) -> dict:
    """A cell in the findings: its planner settings, mean return and cost."""
    return {
        "planner": cell["planner"],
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
        writer = csv.DictWriter(f, fieldnames=summary["columns"])
        writer.writeheader()
        for r in summary["rows"]:
            writer.writerow({k: _csv_value(r[k]) for k in summary["columns"]})
    write_json(out_dir / "lab.json", summary)
    print(format_lab(summary))
    print(f"lab report: {out_dir / 'lab.csv'}, {out_dir / 'lab.png'}")
    return summary


def plot_lab(summary: dict, cells: Sequence[dict], random: dict | None, path: Path, title: str) -> None:
    """``lab.png``: the heatmap of a grid, return against a sweep's setting, return against compute, or the cells'
    returns."""
    if summary["kind"] == "grid":
        _plot_grid(summary, random, path, title)
    elif summary["kind"] == "sweep":
        _plot_sweep(summary, random, path, title)
    elif summary["kind"] == "planners":
        counted = [r for r in summary["rows"] if r["model_steps"] is not None]
        plot_lab_compute(
            [(r["planner"], r["model_steps"], r["return_mean"], r["return_sem"]) for r in counted],
            [(p["model_steps"], p["return_mean"]) for p in summary["pareto"]],
            path,
            random_return=None if random is None else random["mean"],
            title=title,
        )
    else:
        named = {c["label"] or c["job"]: c["returns"] for c in cells}
        plot_returns(named, path, title=title)


def _plot_grid(summary: dict, random: dict | None, path: Path, title: str) -> None:
    """A grid's heatmap: rows and columns its two settings; the compound error overlaid where the columns are the
    horizon."""
    (a, b), values = summary["axes"], summary["values"]
    where = {(_key(x), _key(y)): (i, j) for i, x in enumerate(values[a]) for j, y in enumerate(values[b])}
    table = np.full((len(values[a]), len(values[b])), np.nan)
    ms = np.full_like(table, np.nan)
    for r in summary["rows"]:
        i, j = where[(_key(r[a]), _key(r[b]))]
        table[i, j] = r["return_mean"]
        ms[i, j] = r["plan_ms_per_step"] or np.nan
    spot = summary["sweet_spot"]["planner"]
    horizon = b == "horizon"
    plot_lab_heatmap(
        values[a],
        values[b],
        table,
        path,
        axes=(a, b),
        errors=summary["errors"] if horizon else None,
        single_step_error=summary["single_step_error"] if horizon else None,
        recommended_horizon=summary["recommended_horizon"] if horizon else None,
        sweet_spot=(spot.get(a), spot.get(b)),
        plan_ms=ms,
        random_return=None if random is None else random["mean"],
        title=title,
    )


def _plot_sweep(summary: dict, random: dict | None, path: Path, title: str) -> None:
    """Return against a sweep's setting, beside its best baseline and random actions."""
    setting, main = summary["setting"], summary["planner"]
    mine = sorted((r for r in summary["rows"] if r["planner"] == main), key=lambda r: _order(r[setting]))
    baselines = {}
    if summary["baseline"]:
        base = summary["baseline"]
        steps = "" if base["model_steps"] is None else f", {base['model_steps']} model steps"
        name = base["planner"]["name"].replace("_", " ")
        baselines[f"{name} (horizon {base['planner']['horizon']}{steps})"] = (base["return_mean"], base["return_sem"])
    if random is not None:
        baselines["uniform random actions"] = (random["mean"], _sem(random["returns"]))
    horizons = {r["horizon"] for r in mine}
    if setting != "horizon" and len(horizons) == 1:
        title = f"{title}, horizon={horizons.pop()}"
    plot_lab_sweep(
        setting,
        [r[setting] for r in mine],
        [r["return_mean"] for r in mine],
        [r["return_sem"] for r in mine],
        path,
        planner=main,
        baselines=baselines,
        plan_ms=[r["plan_ms_per_step"] for r in mine],
        title=title,
    )


def _csv_value(value):
    if isinstance(value, float):
        return "" if not math.isfinite(value) else f"{value:.6g}"
    return "" if value is None else value


def _text(value, fmt: str = "") -> str:
    return "-" if value is None else format(value, fmt)


def _at(point: dict, axes: Sequence[str]) -> str:
    """A finding's cell by its values of the swept settings: ``num_candidates=50 horizon=15``."""
    return " ".join(f"{a}={_text(point['planner'].get(a))}" for a in axes)


def format_lab(summary: dict) -> str:
    """The report as text: one line per cell (its planner, horizon and the settings that differ among the
    cells), the settings every cell shares, then the findings."""
    rows = summary["rows"]
    settings = [c for c in summary["columns"] if c not in ("planner", "horizon", *METRIC_COLUMNS)]
    differ = [s for s in settings if len({_key(r[s]) for r in rows}) > 1]
    shared = [s for s in settings if s not in differ and rows[0][s] is not None]
    columns = ["planner", "horizon", *differ]
    width = {c: max(len(c), *(len(_text(r[c])) for r in rows)) for c in columns}
    header = " ".join(f"{c:>{width[c]}}" for c in columns)
    lines = [f"{header} {'steps':>7} {'return':>17} {'ms/step':>8} {'err@H':>7}"]
    for r in rows:
        lines.append(
            " ".join(f"{_text(r[c]):>{width[c]}}" for c in columns)
            + f" {_text(r['model_steps']):>7} {r['return_mean']:>9.1f} ± {r['return_sem']:>5.1f} "
            f"{_text(r['plan_ms_per_step'], '.0f'):>8} {_text(r['compound_error_at_h'], '.3f'):>7}"
        )
    if shared:
        lines.append("every cell: " + " ".join(f"{s}={_text(rows[0][s])}" for s in shared))
    if summary.get("random_policy"):
        lines.append(f"uniform random actions on the same starts: {summary['random_policy']['mean']:.1f}")
    return "\n".join(lines + _finding_lines(summary))


def _finding_lines(summary: dict) -> list[str]:
    """The findings of :func:`summarize_lab` as lines of text."""
    lines = []
    if summary["kind"] in ("grid", "sweep"):
        axes, b, s = summary["axes"], summary["best"], summary["sweet_spot"]
        lines.append(
            f"best cell: {_at(b, axes)} ({b['return_mean']:.1f}); sweet spot (the cheapest cell as good as it, "
            f"within noise): {_at(s, axes)} ({s['return_mean']:.1f})"
        )
        if summary.get("sweet_spot_vs_recommended"):
            lines.append(
                f"diagnostic's recommended horizon: {summary['recommended_horizon']} (swept horizon "
                f"{summary['grid_horizon_for_recommended']}); the sweet spot's horizon "
                + {"matches": "matches it", "shorter": "is shorter", "longer": "is longer"}[
                    summary["sweet_spot_vs_recommended"]
                ]
            )
    if summary["kind"] == "sweep" and summary["baseline"]:
        setting, beats = summary["setting"], summary["beats_baseline_from"]
        lines.append(
            f"{summary['planner']} beats {summary['baseline']['planner']['name']} by more than one standard error "
            + (f"from {setting}={_text(beats)}" if beats is not None else f"at no {setting} tried")
        )
    elif summary["kind"] == "planners":
        front = ", ".join(
            f"{p['planner']['name']} ({p['model_steps']} steps: {p['return_mean']:.1f})" for p in summary["pareto"]
        )
        lines.append(f"return against imagined model steps per control step, the Pareto front: {front}")
    return lines


class LabReport(Callback):
    """Hydra callback: when every cell of the sweep has returned, write the lab report."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        write_lab_report(Path(str(config.hydra.sweep.dir)))
