"""schedule=online on a DeepMind Control task: the loop end to end at debug size, its learning curve, and a
SIGKILL in the middle of the loop followed by resume= giving the uninterrupted run's results."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from run_results import comparable, kill_in_online_loop

pytest.importorskip("dm_control")

ROOT = Path(__file__).resolve().parents[1]
SAFETY_TIMEOUT = 1800
#: Two online iterations after one seed episode (1,000 env steps each), an evaluation inside the loop.
ONLINE = ["env=dmc", "preset=debug", "threads=1", "logger.backend=csv", "progress=false"]


def train(*overrides):
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), *ONLINE, *overrides], cwd=ROOT,
                          capture_output=True, text=True, timeout=SAFETY_TIMEOUT, check=True)  # fmt: skip


@pytest.fixture(scope="module")
def online_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("online")
    train(f"hydra.run.dir={run_dir}")
    return run_dir


def test_an_online_run_on_a_dmc_task_writes_its_learning_curve(online_run):
    results = json.loads((online_run / "results.json").read_text())
    assert results["config"]["schedule"]["name"] == "online"
    assert results["config"]["env"]["id"] == "dmc/cartpole-swingup"
    assert results["config"]["env"]["action_repeat"] == 8
    assert results["resolved"]["max_episode_steps"] == 125  # 1,000 env steps at action repeat 8
    assert results["env_steps"] == 3000 and results["online_iterations"] == 2
    rows = list(csv.DictReader((online_run / "learning_curve.csv").open()))
    assert [int(r["env_steps"]) for r in rows] == [2000, 3000]  # eval.every=2000 inside the loop, then the end
    for row in rows:
        assert 0.0 <= float(row["return_mean"]) <= 1000.0  # a suite episode's return
        assert row["policy_return_mean"] != ""  # the actor alone beside the planner
        assert float(row["random_return_mean"]) == pytest.approx(sum(results["random_returns"]) / 2)
    assert float(rows[-1]["return_mean"]) == pytest.approx(results["evaluation"]["planned"]["mean"])
    assert (online_run / "learning_curve.png").stat().st_size > 0
    for i in (1, 2):  # each iteration's episodes saved with their provenance
        info = json.loads((online_run / "data" / "online" / f"iteration_{i:04d}" / "provenance.json").read_text())
        assert info["env_id"] == "dmc/cartpole-swingup" and "exploration noise 0.3" in info["policy"]
    # The world model and the actor-critic trained in every iteration (iteration 0: on the seed episode alone).
    assert [r["iteration"] for r in results["training_history"]] == [0, 1, 2]
    assert len(results["value_history"]) == 3
    assert (online_run / "value.pt").is_file() and (online_run / "checkpoint.pt").is_file()


def test_an_online_run_killed_mid_loop_and_resumed_matches_the_uninterrupted_run(online_run, tmp_path):
    run_dir = tmp_path / "killed"
    command = [sys.executable, str(ROOT / "scripts" / "train.py"), *ONLINE, f"hydra.run.dir={run_dir}"]
    killed = kill_in_online_loop(command, run_dir, ROOT, SAFETY_TIMEOUT)
    assert killed is not None, "the run saved no online iteration before it ended"
    assert not (run_dir / "results.json").exists()
    resumed = train(f"resume={run_dir}")
    assert "resuming" in resumed.stdout and "online phase" in resumed.stdout
    a = json.loads((online_run / "results.json").read_text())
    b = json.loads((run_dir / "results.json").read_text())
    assert comparable(a) == comparable(b)
    for name in ("checkpoint.pt", "value.pt"):
        wa = torch.load(online_run / name, weights_only=True)["state_dict"]
        wb = torch.load(run_dir / name, weights_only=True)["state_dict"]
        assert all(torch.equal(wa[k], wb[k]) for k in wa), name
