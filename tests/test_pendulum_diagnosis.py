"""benchmarks/pendulum_diagnosis.py at a tiny size: an untrained model, two short episodes, a coarse DP grid."""

import json
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
TINY_ENV = {"name": "pendulum", "id": "Pendulum-v1", "max_episode_steps": 15}


@pytest.fixture
def diagnosis(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))  # the benchmarks import each other as scripts do
    import pendulum_diagnosis

    return pendulum_diagnosis


@pytest.fixture
def tiny_run(tmp_path):
    """A run directory with an untrained small RSSM and its terminal value (``value.pt``, recorded as its own)."""
    from rssm_mpc import RSSM, LatentActorCritic, save_checkpoint
    from rssm_mpc.jobs.phases import value_metadata

    model = RSSM(obs_dim=3, action_dim=1, det_size=16, num_categoricals=4, num_classes=4, hidden_size=16)
    model.set_normalization(torch.zeros(3), torch.tensor([0.7, 0.7, 3.5]), -6.0, 3.6)
    ckpt = save_checkpoint(tmp_path / "checkpoint.pt", model, metadata={"env": TINY_ENV, "run_name": "tiny"})
    value = LatentActorCritic(16, 16, torch.tensor([-2.0]), torch.tensor([2.0]), hidden_size=8, value_scale=360.0)
    save_checkpoint(tmp_path / "value.pt", value, metadata=value_metadata(0.99, ckpt))
    return tmp_path


def test_the_fast_dp_is_pendulum_optimums(diagnosis):
    from pendulum_optimum import Grid, solve

    grid, torques = Grid(19, 17), torch.linspace(-2.0, 2.0, 5, dtype=torch.float64)
    assert all(torch.equal(a, b) for a, b in zip(solve(grid, torques, 6), diagnosis.solve_tables(grid, torques, 6)))


def test_a_tiny_diagnosis_writes_every_start_and_its_regret_adds_up_to_its_shortfall(diagnosis, tiny_run, tmp_path):
    out = tmp_path / "diagnosis.json"
    args = ["--checkpoint", str(tiny_run), "--episodes", "2", "--first-seed", "1000", "--threshold=-1e9",
            "--angles", "37", "--speeds", "33", "--torques", "9", "--out", str(out), "--top", "3",
            "planner.num_candidates=16", "planner.iterations=2", "planner.horizon=3"]  # fmt: skip
    result = diagnosis.main(args)
    saved = json.loads(out.read_text())
    assert saved["seeds"] == [1000, 1001] and saved["failing"] == [1000, 1001] and saved["contrast"] is None
    assert saved["horizon"] == 3 and len(saved["returns"]) == len(saved["optima"]) == 2
    assert [r["seed"] for r in saved["diagnosed"]] == [1000, 1001]
    for report in saved["diagnosed"]:
        assert set(report["regret_charged"]) == set(diagnosis.CAUSES)
        assert report["filter_error"] < 1e-5  # the optimal trajectory's latents are filtered as the agent filters
        # The DP's greedy play from the start, simulated, is the optimum played on the env; the regrets of the
        # executed actions add up to it minus the return.
        assert report["optimum_played_from_start"] == pytest.approx(report["optimum"], abs=1e-2)
        assert report["regret_sum"] == pytest.approx(report["optimum_played_from_start"] - report["return"], abs=1e-3)
        assert len(report["decisions"]) == 3 and all(d["cause"] in diagnosis.CAUSES for d in report["decisions"])
        assert all(len(v) == 15 for v in report["per_step"].values())
        for part in ("executed", "optimal", "both"):
            assert set(report["value"][part]) >= {"bias", "rmse", "spearman_discounted", "pearson_steps_left"}
        first = report["decisions"][0]
        assert len(first["optimal_plan"]) == len(first["executed_plan"]) == 3
        assert 0 <= first["nearest_candidate_rms"] and 0 <= first["executed_plan_rms"]
    assert "| 1000 |" in (tmp_path / "diagnosis.md").read_text()
    assert result["returns"] == saved["returns"]
    # No failing start: the one closest to its optimum is diagnosed for contrast.
    calm = diagnosis.main([*args[:6], "--threshold=1e9", *args[7:]])
    assert calm["failing"] == [] and [r["seed"] for r in calm["diagnosed"]] == [calm["contrast"]]
    assert calm["returns"] == saved["returns"]  # the same seeded evaluation
