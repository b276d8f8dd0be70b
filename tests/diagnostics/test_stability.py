"""The stability comparison: growth rates against the horizons planning tolerates."""

import json

import pytest

from rssm_mpc.diagnostics import compare_stability, horizon_returns, tolerated_horizon


def profile(growth, recommended):
    return {
        "growth_rate": growth,
        "recommended_max_horizon": recommended,
        "single_step_rmse": 0.05,
        "max_horizon": 10,
        "mean_errors": {str(h): 0.05 * growth ** (h - 1) for h in range(1, 11)},
    }


def cell(horizon, mean, n=200, name="cem"):
    return {
        "planner": {"name": name, "horizon": horizon, "num_candidates": n, "iterations": 5},
        "return_mean": mean,
        "return_std": 1.0,
    }


def test_tolerated_horizon_is_the_longest_within_tolerance_of_the_best():
    returns = {
        2: {"mean": -1200.0},
        5: {"mean": -300.0},
        10: {"mean": -200.0},
        15: {"mean": -230.0},
        20: {"mean": -600.0},
    }
    assert tolerated_horizon(returns, floor=-1200.0, tolerance=0.1) == 15  # -230 is within 100 of -200
    assert tolerated_horizon(returns, floor=-1200.0, tolerance=0.01) == 10
    with pytest.raises(ValueError):
        tolerated_horizon({})


def test_horizon_returns_keeps_the_largest_population_per_horizon():
    cells = [cell(5, 10.0, n=50), cell(5, 20.0, n=500), cell(10, 30.0), cell(10, 99.0, name="random_shooting")]
    assert horizon_returns(cells) == {5: {"mean": 20.0, "std": 1.0}, 10: {"mean": 30.0, "std": 1.0}}
    assert horizon_returns(cells, num_candidates=50) == {5: {"mean": 10.0, "std": 1.0}}


def test_verdict_agrees_when_the_slower_growth_tolerates_longer():
    profiles = {"stable": profile(1.05, 10), "unstable": profile(1.3, 4)}
    returns = {
        "stable": {5: {"mean": 0.0}, 10: {"mean": 10.0}, 20: {"mean": 9.5}},
        "unstable": {5: {"mean": 10.0}, 10: {"mean": 3.0}, 20: {"mean": 0.0}},
    }
    out = compare_stability(profiles, returns)
    assert out["predicted"] == "stable" and out["observed"] == "stable" and out["agrees"] is True
    assert out["rows"]["unstable"]["tolerated_horizon"] == 5
    flipped = compare_stability({"stable": profile(1.3, 4), "unstable": profile(1.05, 10)}, returns)
    assert flipped["agrees"] is False
    assert compare_stability(profiles)["observed"] is None


def test_script_writes_the_figure_and_the_verdict(tmp_path, run_script):
    runs, sweeps = {}, {}
    for label, growth, curve in (("pendulum", 1.1, [-900.0, -300.0, -250.0]), ("cartpole", 1.3, [400.0, 300.0, 100.0])):
        run = tmp_path / f"run_{label}"
        run.mkdir()
        (run / "results.json").write_text(
            json.dumps({"error_profile": profile(growth, 5), "random_returns": [curve[-1] - 100]})
        )
        runs[label] = run
        # The last horizon comes from a second sweep that extends the first one's grid.
        for h, mean, part in zip((5, 10, 15), curve, ("a", "a", "b")):
            job = tmp_path / f"sweep_{label}_{part}" / f"{h}_planner.horizon={h}"
            job.mkdir(parents=True)
            (job / "cell.json").write_text(json.dumps(cell(h, mean)))
        sweeps[label] = f"[{tmp_path / f'sweep_{label}_a'},{tmp_path / f'sweep_{label}_b'}]"
    out = tmp_path / "out"
    args = [f"+runs.{k}={v}" for k, v in runs.items()] + [f"+sweeps.{k}={v}" for k, v in sweeps.items()]
    # The script's command line in this process (conftest's run_script), without an interpreter's start-up.
    proc = run_script("compare_stability.py", *args, f"hydra.run.dir={out}")
    assert "predicted (slower error growth): pendulum" in proc.stdout and "predicts it" in proc.stdout
    result = json.loads((out / "stability.json").read_text())
    assert result["observed"] == "pendulum" and (out / "stability.png").stat().st_size > 0
    assert sorted(result["rows"]["cartpole"]["returns"], key=int) == ["5", "10", "15"]


def test_horizon_returns_keeps_the_cell_that_spent_the_most_imagined_steps_whatever_the_planner():
    cells = [
        {"planner": {"name": "mppi", "horizon": 5, "temperature": 0.5}, "model_steps": 400, "return_mean": 1.0,
         "return_std": 0.5},
        {"planner": {"name": "mppi", "horizon": 5, "temperature": 2.0}, "model_steps": 800, "return_mean": 2.0,
         "return_std": 0.5},
    ]  # fmt: skip
    assert horizon_returns(cells) == {5: {"mean": 2.0, "std": 0.5}}
