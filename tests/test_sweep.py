"""Sweeps: the checked sweeper, the launcher switch, wandb grouping and the planner lab, end to end."""

import copy
import csv
import doctest
import json
import runpy
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.errors import MissingConfigException
from omegaconf import OmegaConf

import rssm_mpc.jobs.hydra_job
from rssm_mpc import RSSM
from rssm_mpc.data import save_dataset
from rssm_mpc.jobs import run_lab_cell
from rssm_mpc.jobs.checks import check_lab_cell
from rssm_mpc.jobs.hydra_job import HydraJob, group_runs_by_sweep, sweep_group
from rssm_mpc.jobs.lab import METRIC_COLUMNS, format_lab, plot_lab, summarize_lab
from rssm_mpc.jobs.rundir import run_name
from rssm_mpc.models import load_checkpoint, save_checkpoint
from rssm_mpc.planners import ICEMPlanner
from rssm_mpc.training import data_statistics

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = str(ROOT / "configs")
# Short episodes keep every cell to a fraction of a second.
TINY_ENV = {"name": "pendulum", "id": "Pendulum-v1", "max_episode_steps": 15}
TINY_CELLS = [
    "planner.num_candidates=8",
    "planner.iterations=1",
    "eval.episodes=2",
    "timing_steps=2",
    "logger.backend=csv",
]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, pendulum_episodes):
    """A training run's directory as the lab needs it: a small untrained RSSM, held-out episodes, and the run's
    resolved config in its checkpoint, as a training run saves it (a Pendulum debug run's: iCEM, H=3, N=16)."""
    run = tmp_path_factory.mktemp("run")
    model = RSSM(obs_dim=3, action_dim=1, det_size=16, num_categoricals=4, num_classes=4, hidden_size=16)
    model.set_normalization(**data_statistics(pendulum_episodes))
    config = OmegaConf.to_container(compose_with("config", "preset=debug", hydra_node=False), resolve=True)
    assert (config["planner"]["name"], config["planner"]["horizon"], config["planner"]["num_candidates"]) == (
        "icem", 3, 16,
    )  # fmt: skip
    save_checkpoint(run / "checkpoint.pt", model, metadata={"env": TINY_ENV, "run_name": "tiny", "config": config})
    save_dataset(pendulum_episodes[:400], run / "data" / "heldout", {"env_id": "Pendulum-v1", "split": "heldout"})
    return run


def sweep(*overrides, check=True, launcher_timeout=1800):  # a safety net, never reached by a correct run
    return subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "sweep_planner.py"), *overrides],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=launcher_timeout,
        check=check,
    )


def sweep_in_process(monkeypatch, *overrides):
    """Run scripts/sweep_planner.py in this process (as a user would, without the start-up cost)."""
    monkeypatch.setattr(sys, "argv", ["sweep_planner.py", *overrides])
    try:
        runpy.run_path(str(ROOT / "scripts" / "sweep_planner.py"), run_name="__main__")
    finally:
        GlobalHydra.instance().clear()


def csv_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_two_cell_lab_sweep_end_to_end(tiny_run, tmp_path, monkeypatch, capsys):
    out = tmp_path / "lab"
    proc = sweep(f"checkpoint={tiny_run}", "planner.horizon=2,3", *TINY_CELLS, f"hydra.sweep.dir={out}")
    rows = csv_rows(out / "lab.csv")
    assert [(r["num_candidates"], r["horizon"]) for r in rows] == [("8", "2"), ("8", "3")]
    assert all(r["return_mean"] and r["plan_ms_per_step"] and r["compound_error_at_h"] for r in rows)
    # The columns: the planner, its horizon, the settings its class declares sweepable, then the measurements.
    assert list(rows[0])[: 2 + len(ICEMPlanner.sweepable)] == ["planner", "horizon", *ICEMPlanner.sweepable]
    assert list(rows[0])[2 + len(ICEMPlanner.sweepable) :] == list(METRIC_COLUMNS)
    assert (out / "lab.png").stat().st_size > 0
    summary = json.loads((out / "lab.json").read_text())
    assert (summary["kind"], summary["setting"], summary["values"]) == ("sweep", "horizon", {"horizon": [2, 3]})
    assert summary["sweet_spot"]["planner"]["horizon"] in (2, 3) and summary["baseline"] is None
    # The run saved no profile reaching horizon 3, so the report recomputed it on the held-out episodes.
    assert summary["profile_source"].startswith("recomputed to horizon 3")
    cells = sorted(out.glob("*/cell.json"))
    assert len(cells) == 2
    cell = json.loads(cells[0].read_text())
    # The run's planner (iCEM, its settings), the grid's top_k: null (10% of 8) and the cell's N, H, iterations on top.
    planner = cell["planner"]
    assert (planner["name"], planner["top_k"], planner["num_candidates"], planner["iterations"]) == ("icem", 1, 8, 1)
    assert cell["sweepable"] == list(ICEMPlanner.sweepable)
    assert list(planner)[: 2 + len(ICEMPlanner.sweepable)] == ["name", "horizon", *ICEMPlanner.sweepable]
    assert planner["population_decay"] == 1.25 and cell["config"]["planner"] == {
        "_target_": "rssm_mpc.planners.ICEMPlanner", **planner
    }
    assert cell["seeds"] == [1000, 1001] and cell["config"]["logger"]["group"] == sweep_group(out)
    assert (
        "]: planning with the run's planner settings (icem); from the grid: planner.top_k=null; from the sweep: "
        "planner.num_candidates=8 planner.horizon=2; from the command line: planner.iterations=1"
    ) in proc.stdout

    # The same directory again: refused before any cell runs, nothing replaced.
    stamp = (out / "lab.csv").stat().st_mtime_ns
    with pytest.raises(SystemExit):
        sweep_in_process(
            monkeypatch, f"checkpoint={tiny_run}", "planner.horizon=2,3", *TINY_CELLS, f"hydra.sweep.dir={out}"
        )
    assert "already holds files" in capsys.readouterr().err
    assert (out / "lab.csv").stat().st_mtime_ns == stamp


def test_iterations_grid_adds_random_shooting_and_submitit_local_runs_it(tiny_run, tmp_path):
    """The grid sweeps the run's own planner's iterations (iCEM here) beside random shooting, both at the grid's
    N=500 and H=10 unless the command line says otherwise (here N=8, H=2)."""
    out = tmp_path / "iterations"
    sweep(
        f"checkpoint={tiny_run}",
        "grid=iterations",
        "planner.iterations=2,1",
        "planner.horizon=2",
        "launcher=submitit_local",
        *[o for o in TINY_CELLS if not o.startswith("planner.iterations")],
        f"hydra.sweep.dir={out}",
    )
    rows = csv_rows(out / "lab.csv")
    # The grid's iterations (narrowed to two cells here), then the random-shooting cell it adds: its own planner,
    # found through its config alone, with no iterations or elites: N x H imagined steps.
    assert [(r["planner"], r["iterations"], r["top_k"], r["num_candidates"]) for r in rows] == [
        ("icem", "2", "1", "8"),
        ("icem", "1", "1", "8"),
        ("random_shooting", "", "", "8"),
    ]
    assert {r["horizon"] for r in rows} == {"2"} and rows[2]["model_steps"] == "16"
    summary = json.loads((out / "lab.json").read_text())
    assert (summary["kind"], summary["setting"], summary["values"]) == ("sweep", "iterations", {"iterations": [1, 2]})
    assert summary["baseline"]["planner"]["name"] == "random_shooting"
    assert (out / "lab.png").is_file() and list(out.glob(".submitit/*"))
    cell = json.loads(next(out.glob("*/cell.json")).read_text())
    assert cell["torch_threads"] == 1  # the launcher group sets threads=1 for parallel cells


@pytest.mark.parametrize(
    "overrides, message",
    [
        # One bad cell in the grid stops the sweep before the first cell runs.
        (
            ["planner.num_candidates=8,100", "planner.top_k=20"],
            "planner.top_k=20 elites cannot exceed planner.num_candidates=8",
        ),
        (["planner.horizon=range(1,1)"], "the sweep has no cells: planner.horizon=range(1,1)"),
        (["elite_fraction=0"], "elite_fraction must be in (0, 1]"),
        (["checkpoint=/no/such/run"], "checkpoint='/no/such/run': no checkpoint file"),
    ],
)
def test_bad_sweeps_stop_before_any_cell_runs(tiny_run, tmp_path, monkeypatch, capsys, overrides, message):
    out = tmp_path / "bad"
    args = [f"checkpoint={tiny_run}"] if not any(o.startswith("checkpoint=") for o in overrides) else []
    with pytest.raises(SystemExit):
        sweep_in_process(monkeypatch, *args, *overrides, "planner.horizon=2", *TINY_CELLS[1:], f"hydra.sweep.dir={out}")
    assert message in capsys.readouterr().err
    assert not out.exists()


def compose_with(config_name, *overrides, hydra_node=True):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        return compose(config_name=config_name, overrides=list(overrides), return_hydra_config=hydra_node)


@pytest.mark.parametrize("config_name", ["config", "evaluate", "sweep_planner"])
def test_launcher_switch_sets_one_thread_for_parallel_cells(config_name):
    extra = ["checkpoint=x"] if config_name != "config" else []
    basic = compose_with(config_name, *extra)
    assert basic.hydra.launcher._target_.endswith("BasicLauncher") and basic.hydra.sweeper._target_.endswith(
        "CheckedSweeper"
    )
    for launcher, target in (
        ("joblib", "JoblibLauncher"),
        ("submitit_local", "LocalLauncher"),
        ("submitit_slurm", "SlurmLauncher"),
    ):
        cfg = compose_with(config_name, f"launcher={launcher}", *extra)
        assert cfg.hydra.launcher._target_.endswith(target)
        assert cfg.threads == (2 if launcher == "submitit_slurm" else 1)
    assert compose_with(config_name, "launcher=joblib", "threads=2", *extra).threads == 2  # the command line wins
    with pytest.raises(MissingConfigException, match="joblib"):
        compose_with(config_name, "launcher=jobslib", *extra)


def test_lab_grids_compose():
    cfg = compose_with("sweep_planner", "checkpoint=x")
    assert cfg.hydra.mode.name == "MULTIRUN"
    assert dict(cfg.hydra.sweeper.params) == {
        "planner.num_candidates": "2000,500,200,50",
        "planner.horizon": "15,10,5,2",
    }
    # The grids fix planner settings of their own in grid_planner, on top of each cell's planner; the lab itself none.
    assert cfg.grid_planner == {"top_k": None} and cfg.planner.terminal_value == "auto"
    its = compose_with("sweep_planner", "checkpoint=x", "grid=iterations")
    assert dict(its.hydra.sweeper.params) == {"planner.iterations": "10,5,3,2,1"}
    assert list(its.hydra.sweeper.extra_cells[0]) == ["planner=random_shooting"]
    assert its.grid_planner == {"horizon": 10, "num_candidates": 500, "top_k": None}
    none = compose_with("sweep_planner", "checkpoint=x", "grid=none")
    assert none.hydra.sweeper.params in (None, {}) and none.grid_planner == {}
    assert compose_with("sweep_planner", "checkpoint=x", "grid=compute").grid_planner == {}


def test_a_lab_cell_plans_with_the_runs_own_planner_settings(tiny_run, tmp_path, capsys):
    overrides = ["grid=none", "eval.episodes=2", "timing_steps=2", "logger.backend=csv"]
    cfg = compose_with("sweep_planner", f"checkpoint={tiny_run}", *overrides, hydra_node=False)
    record = run_lab_cell(cfg, tmp_path / "cell", overrides=overrides)
    planner = record["planner"]
    # The debug run's iCEM: its name, horizon, candidates, iterations and the rest, not the lab's composed CEM.
    assert (planner["name"], planner["horizon"], planner["num_candidates"], planner["iterations"]) == ("icem", 3, 16, 3)
    trained = load_checkpoint(tiny_run / "checkpoint.pt")[1]["config"]["planner"]
    assert planner == {k: trained[k] for k in planner} and set(trained) - set(planner) == {"_target_"}
    assert len(record["returns"]) == 2 and record["model_steps"] > 0
    assert (
        "cell [eval.episodes=2 timing_steps=2 logger.backend=csv]: planning with the run's planner settings (icem)\n"
        in capsys.readouterr().out
    )


def test_planner_group_and_overrides_apply_on_top_of_the_runs_planner(tiny_run, tmp_path):
    def checked(*overrides, run=tiny_run):
        facts = check_lab_cell(compose_with("sweep_planner", f"checkpoint={run}", *overrides, hydra_node=False),
                               overrides)  # fmt: skip
        return facts["planner"], facts["planner_source"]

    planner, source = checked("planner.horizon=4")
    # The run's N=16, the sensitivity grid's top_k: null (10% of N), the command line's horizon.
    assert (planner.name, planner.horizon, planner.num_candidates, planner.top_k) == ("icem", 4, 16, 2)
    assert source == (
        "planning with the run's planner settings (icem); from the grid: planner.top_k=null; "
        "from the command line: planner.horizon=4"
    )
    planner, source = checked("planner=cem", "planner.terminal_value=false", "grid=none")  # the recipe's plain CEM
    assert (planner.name, planner.horizon, planner.num_candidates, planner.terminal_value) == ("cem", 5, 500, False)
    assert source == (
        "planning with planner=cem from the command line (the run planned with icem); "
        "from the command line: planner.terminal_value=false"
    )
    planner, _ = checked("planner=cem", "planner.horizon=2")
    assert (planner.name, planner.horizon, planner.top_k, planner.iterations) == ("cem", 2, 50, 5)
    # As the sweeper checks a cell: its overrides and its grid from its hydra node; the grid's sweep named as such.
    cfg = compose_with("sweep_planner", f"checkpoint={tiny_run}", "planner.num_candidates=50", "planner.horizon=2")
    assert check_lab_cell(cfg)["planner_source"] == (
        "planning with the run's planner settings (icem); from the grid: planner.top_k=null; "
        "from the sweep: planner.num_candidates=50 planner.horizon=2"
    )
    # A checkpoint saved without its run's config: the lab's composed planner group.
    bare = tmp_path / "bare"
    save_checkpoint(bare / "checkpoint.pt", load_checkpoint(tiny_run / "checkpoint.pt")[0], metadata={"env": TINY_ENV})
    planner, source = checked("grid=none", run=bare)
    assert planner.name == "cem" and source.startswith("planning with the planner group's defaults (cem;")


def test_every_cell_is_checked_with_the_planner_it_will_plan_with(tiny_run, tmp_path, monkeypatch, capsys):
    # K=17 fits the composed CEM group's N=500, not the run's iCEM with N=16: refused before any cell runs.
    out = tmp_path / "refused"
    with pytest.raises(SystemExit):
        sweep_in_process(monkeypatch, f"checkpoint={tiny_run}", "grid=none", "planner.top_k=4,17",
                         f"hydra.sweep.dir={out}")  # fmt: skip
    assert "grid=none planner.top_k=17]: planner.top_k=17 elites cannot exceed planner.num_candidates=16" in (
        capsys.readouterr().err
    )
    assert not out.exists()


def test_runs_of_a_sweep_share_a_group_unless_one_is_given():
    cfg = compose_with("config", hydra_node=False)
    single = group_runs_by_sweep(copy.deepcopy(cfg), HydraJob(run_dir=Path("outputs/x")))
    assert single.logger.group is None
    job = HydraJob(
        run_dir=Path("multirun/2025-01-31/12-00-00/0_a=1"),
        sweep_dir=Path("multirun/2025-01-31/12-00-00"),
        overrides=["a=1"],
    )
    assert group_runs_by_sweep(copy.deepcopy(cfg), job).logger.group == "sweep__2025-01-31_12-00-00"
    job.overrides.append("logger.group=mine")
    given = copy.deepcopy(cfg)
    given.logger.group = "mine"
    assert group_runs_by_sweep(given, job).logger.group == "mine"
    assert doctest.testmod(rssm_mpc.jobs.hydra_job).failed == 0


def test_cells_of_a_sweep_get_distinct_run_names():
    """Cells start within the same second: the job number keeps their wandb names apart."""
    cfg = compose_with("config", hydra_node=False)
    names = [run_name(cfg, "rssm", n) for n in (0, 1)]
    assert names[0] != names[1] and names[1].endswith("__job1")
    assert "__job" not in run_name(cfg, "rssm")


def record(planner, returns, steps, ms=1.0, **extra):
    """A cell's record as ``cell.json`` holds it (``steps``: its imagined model steps per control step; ``None``
    for a record without them)."""
    return {
        "planner": planner,
        "returns": returns,
        "seeds": [0, 1, 2],
        "episodes": 3,
        "return_mean": sum(returns) / 3,
        "return_std": 0.0,
        "plan_ms": ms,
        "batched_step_ms": ms,
        "eval_s": 1.0,
        **({} if steps is None else {"model_steps": steps}),
        **extra,
    }


def cell(n, h, returns, it=5, name="cem", ms=1.0):
    """A CEM cell as records without ``sweepable`` hold it (the report's columns: the settings that vary)."""
    planner = {"name": name, "num_candidates": n, "horizon": h, "top_k": max(1, n // 10), "iterations": it,
               "terminal_value": False}  # fmt: skip
    return record(planner, returns, n * h * it, ms)


def test_sweet_spot_is_the_cheapest_cell_within_noise_of_the_best():
    cells = [cell(n, h, [-1000.0 + 10 * h + n / 100 + d for d in (-5, 0, 5)]) for n in (50, 200) for h in (2, 5, 10)]
    cells.append(cell(500, 10, [-880.0, -850.0, -890.0]))
    cells.append(cell(500, 5, [-881.0, -851.0, -889.0]))  # the best cell, within noise: cheaper
    summary = summarize_lab(cells, errors={2: 0.1, 5: 0.2, 10: 0.3}, recommended_horizon=6)
    # K = 10% of N follows N: no axis of its own.
    assert summary["kind"] == "grid" and summary["axes"] == ["num_candidates", "horizon"]
    assert summary["values"] == {"num_candidates": [50, 200, 500], "horizon": [2, 5, 10]}
    assert (summary["best"]["planner"]["num_candidates"], summary["best"]["planner"]["horizon"]) == (500, 10)
    assert (summary["sweet_spot"]["planner"]["num_candidates"], summary["sweet_spot"]["planner"]["horizon"]) == (500, 5)
    assert summary["sweet_spot_vs_recommended"] == "matches" and summary["grid_horizon_for_recommended"] == 5
    assert [r["compound_error_at_h"] for r in summary["rows"]][:3] == [0.1, 0.2, 0.3]
    # Records without ``sweepable``: the settings that vary among the cells.
    assert summary["columns"] == ["planner", "horizon", "num_candidates", "top_k", *METRIC_COLUMNS]
    assert "best cell: num_candidates=500 horizon=10" in format_lab(summary)


def test_iterations_summary_finds_when_cem_beats_random_shooting():
    cells = [cell(500, 10, [r + d for d in (-3, 0, 3)], it=i) for i, r in ((1, -900), (2, -700), (5, -500))]
    cells.append(cell(500, 10, [-905.0, -895.0, -900.0], it=1, name="random_shooting"))
    summary = summarize_lab(cells)
    assert (summary["kind"], summary["setting"], summary["beats_baseline_from"]) == ("sweep", "iterations", 2)
    assert summary["baseline"]["planner"]["name"] == "random_shooting" and summary["best"]["planner"]["iterations"] == 5
    with pytest.raises(ValueError, match="no finished cells"):
        summarize_lab([])


def test_a_consistent_but_negligible_shortfall_does_not_decide_the_sweet_spot():
    # As in the Pendulum lab: at H=15 every N scores within about one return unit, on every start.
    best = cell(500, 15, [-3.0, -262.0, -131.0])
    cells = [best, cell(50, 15, [-4.0, -263.0, -132.5]), cell(50, 2, [-1500.0, -1400.0, -1450.0])]
    summary = summarize_lab(cells)
    assert (summary["sweet_spot"]["planner"]["num_candidates"], summary["sweet_spot"]["planner"]["horizon"]) == (50, 15)


MPPI_SWEEPABLE = ["num_candidates", "top_k", "iterations", "temperature", "max_std", "policy_samples"]


def mppi(temperature, horizon, returns, **settings):
    planner = {"name": "mppi", "horizon": horizon, "num_candidates": 32, "top_k": 4, "iterations": 3,
               "temperature": temperature, **settings, "terminal_value": False}  # fmt: skip
    return record(planner, returns, 32 * 3 * horizon, sweepable=MPPI_SWEEPABLE)


def test_a_grid_over_any_two_settings_reports_a_heatmap_over_them(tmp_path):
    """The lab names no planner setting: MPPI's temperature x horizon is a grid as CEM's N x H is."""
    cells = [mppi(t, h, [-500.0 + 20 * h - 10 * t + d for d in (-5, 0, 5)]) for t in (2.0, 0.5) for h in (3, 8)]
    summary = summarize_lab(cells, errors={3: 0.1, 8: 0.4}, recommended_horizon=5, single_step_error=0.05)
    assert (summary["kind"], summary["planner"], summary["axes"]) == ("grid", "mppi", ["temperature", "horizon"])
    assert summary["values"] == {"temperature": [0.5, 2.0], "horizon": [3, 8]}
    assert (summary["best"]["planner"]["temperature"], summary["best"]["planner"]["horizon"]) == (0.5, 8)
    assert summary["sweet_spot_vs_recommended"] == "longer" and summary["grid_horizon_for_recommended"] == 3
    # The columns: the planner, its horizon, its class's sweepable settings, the measurements.
    assert summary["columns"] == ["planner", "horizon", *MPPI_SWEEPABLE, *METRIC_COLUMNS]
    assert [r["temperature"] for r in summary["rows"]] == [2.0, 2.0, 0.5, 0.5] and summary["rows"][0]["max_std"] is None
    text = format_lab(summary)
    assert "temperature" in text.splitlines()[0] and "best cell: temperature=0.5 horizon=8" in text
    assert "every cell: num_candidates=32 top_k=4 iterations=3" in text
    plot_lab(summary, cells, None, tmp_path / "grid.png", "grid")
    # Without the horizon among the axes: a heatmap all the same, and no horizon finding.
    cells = [mppi(t, 5, [-300.0 - 10 * t - s for _ in range(3)], policy_samples=s) for t in (0.5, 2.0) for s in (0, 4)]
    summary = summarize_lab(cells, recommended_horizon=5)
    assert (summary["kind"], summary["axes"]) == ("grid", ["temperature", "policy_samples"])
    assert "sweet_spot_vs_recommended" not in summary
    plot_lab(summary, cells, None, tmp_path / "no_horizon.png", "grid")
    assert (tmp_path / "grid.png").stat().st_size > 0 and (tmp_path / "no_horizon.png").stat().st_size > 0


def test_a_sweep_of_one_setting_cem_lacks_finds_where_it_beats_its_baseline(tmp_path):
    cells = [mppi(t, 5, [r + d for d in (-3, 0, 3)]) for t, r in ((4.0, -400), (0.1, -900), (1.0, -600))]
    cells.append(record({"name": "random_shooting", "horizon": 5, "num_candidates": 100}, [-905.0, -895.0, -900.0],
                        500, sweepable=["num_candidates", "init_std", "policy_samples"]))  # fmt: skip
    summary = summarize_lab(cells)
    assert (summary["kind"], summary["setting"], summary["axes"]) == ("sweep", "temperature", ["temperature"])
    assert summary["values"] == {"temperature": [0.1, 1.0, 4.0]} and summary["beats_baseline_from"] == 1.0
    assert summary["baseline"]["planner"]["name"] == "random_shooting"
    assert (summary["best"]["planner"]["temperature"], summary["sweet_spot"]["planner"]["temperature"]) == (4.0, 4.0)
    # The union of the planners' sweepable settings, in order of first appearance.
    assert summary["columns"][: 2 + len(MPPI_SWEEPABLE) + 1] == ["planner", "horizon", *MPPI_SWEEPABLE, "init_std"]
    assert "mppi beats random_shooting by more than one standard error from temperature=1.0" in format_lab(summary)
    plot_lab(summary, cells, None, tmp_path / "sweep.png", "sweep")
    assert (tmp_path / "sweep.png").stat().st_size > 0


def test_planners_against_compute_leave_out_cells_without_model_steps():
    cells = [
        record({"name": "cem", "horizon": 5}, [-500.0] * 3, 12500),
        record({"name": "icem", "horizon": 5}, [-450.0] * 3, 1145),
        record({"name": "mppi", "horizon": 5}, [-400.0] * 3, None),  # an older record: no model steps
    ]
    summary = summarize_lab(cells)
    assert summary["kind"] == "planners" and summary["best"]["planner"]["name"] == "mppi"
    assert [p["planner"]["name"] for p in summary["pareto"]] == ["icem"]
    assert [r["model_steps"] for r in summary["rows"]] == [12500, 1145, None]
    assert "icem (1145 steps: -450.0)" in format_lab(summary)


def test_the_lab_compares_planners_against_their_compute(tiny_run, tmp_path):
    """planner=cem,icem,mppi,gradient,cem_gradient: each found through its config alone, each cell recording its
    imagined model steps per control step; the report draws return against compute with the Pareto front."""
    out = tmp_path / "planners"
    sweep(
        f"checkpoint={tiny_run}", "grid=none", "planner=cem,icem,mppi,gradient,cem_gradient,random_shooting",
        "planner.horizon=2", *[o for o in TINY_CELLS if not o.startswith("planner.iterations")],
        f"hydra.sweep.dir={out}",
    )  # fmt: skip
    rows = csv_rows(out / "lab.csv")
    assert sorted(r["planner"] for r in rows) == sorted(
        ["cem", "icem", "mppi", "gradient", "cem_gradient", "random_shooting"]
    )
    assert all(int(r["model_steps"]) > 0 and r["return_mean"] for r in rows)
    summary = json.loads((out / "lab.json").read_text())
    assert summary["kind"] == "planners" and summary["pareto"]
    steps = [p["model_steps"] for p in summary["pareto"]]
    means = [p["return_mean"] for p in summary["pareto"]]
    assert steps == sorted(steps) and means == sorted(means)  # cheapest first, each better than the cheaper ones
    assert (out / "lab.png").stat().st_size > 0
