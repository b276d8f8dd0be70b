"""End to end: scripts/train.py with the debug preset, as a user runs it.

The training runs each run in a process of their own (with threads=1; those that depend on nothing else started
together, on the machine's two cores); the commands refused before any work and the short ones run in this process,
through the same command line (conftest's ``run_script``), sparing a fresh interpreter's start-up each."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from rssm_mpc import keys, load_checkpoint
from rssm_mpc.data import load_dataset, split_episodes

ROOT = Path(__file__).resolve().parents[1]


def run_train(*overrides, check=True, script="train.py"):
    """The script in a process of its own. threads=1: torch's default (a thread per core) makes these small jobs
    many times slower on a machine that is running anything else."""
    return subprocess.run(
        [sys.executable, str(ROOT / "scripts" / script), *overrides, "threads=1"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=1800,  # a safety net only: never reached by a correct run, even on a loaded machine
        check=check,
    )


class Started:
    """A script started in a process of its own, in the background (threads=1 as ``run_train``); ``result()``
    waits for it and gives what ``run_train`` gives."""

    def __init__(self, folder, *overrides, script="train.py"):
        self.stdout, self.stderr = folder / "stdout.txt", folder / "stderr.txt"
        with open(self.stdout, "w") as out, open(self.stderr, "w") as err:
            self.proc = subprocess.Popen([sys.executable, str(ROOT / "scripts" / script), *overrides, "threads=1"],
                                         cwd=ROOT, stdout=out, stderr=err, text=True)  # fmt: skip

    def result(self, check=True):
        code = self.proc.wait(timeout=1800)  # the same safety net as run_train's
        proc = subprocess.CompletedProcess(self.proc.args, code, self.stdout.read_text(), self.stderr.read_text())
        if check and code != 0:
            raise AssertionError(f"{' '.join(map(str, self.proc.args))} exited with {code}:\n{proc.stderr[-3000:]}")
        return proc

    def stop(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()


#: The module's longest training runs that depend on nothing else: started together when the module starts (for
#: the tests to be run), so that they run on the machine's other core while the tests before theirs run their own
#: jobs (single-threaded, each). Name: (the test that checks the run, the run's overrides).
EARLY = {
    "cartpole": (
        "test_cartpole_debug_run_learns_termination_and_plans_discrete_actions_with_rounds_at_the_auto_horizon",
        ["preset=debug", "env=cartpole", "logger.backend=none", "planner.horizon=auto", "collect.planner_rounds=1",
         "collect.planner_episodes=1", "collect.planner_epochs=1", "env.max_episode_steps=40"],
    ),
    "ensemble": (
        "test_ensemble_run_calibrates_plans_with_a_penalty_and_collects_where_it_is_unsure",
        ["preset=debug", "model=rssm_ensemble", "model.members=2", "model.bootstrap=episodes",
         "collect.planner_rounds=1", "collect.exploration_bonus=0.5", "collect.random_action_scale=0.5",
         "planner.uncertainty.penalty=0.5", "planner.uncertainty.halt_threshold=calibrated", "agent.safe=true"],
    ),
}  # fmt: skip


@pytest.fixture(scope="module", autouse=True)
def early(request, tmp_path_factory):
    """``{name: (run directory, Started)}``: the :data:`EARLY` runs whose tests are to run, started."""
    selected = {getattr(item, "originalname", None) for item in request.session.items}
    runs = {}
    try:
        for name, (test, overrides) in EARLY.items():
            if test in selected:
                folder = tmp_path_factory.mktemp(name)
                runs[name] = folder / "run", Started(folder, *overrides, f"hydra.run.dir={folder / 'run'}")
        yield runs
    finally:
        for _, started in runs.values():
            started.stop()


@pytest.fixture
def run_here(run_script):
    """The script run in this process, as its command line runs it (conftest's ``run_script``): for the commands
    that are refused before any work and the short ones, which would spend most of their time starting Python."""

    def run(*overrides, check=True, script="train.py"):
        return run_script(script, *overrides, "threads=1", check=check)

    return run


def test_debug_run_writes_everything_and_reuses_its_data(tmp_path, run_here):
    run_dir = tmp_path / "run"
    proc = run_train("preset=debug", f"hydra.run.dir={run_dir}", "train.epochs=3", "diagnose.interval=2")
    assert "one-step prediction" in proc.stdout
    for name in (
        "checkpoint.pt",
        "value.pt",
        "training_curves.png",
        "compound_error.png",
        "returns.png",
        "results.json",
    ):
        assert (run_dir / name).is_file(), name
    results = json.loads((run_dir / "results.json").read_text())
    assert len(results["planned_returns"]) == len(results["random_returns"]) == 2
    assert results["terminal_value"] is True and "value_history" in results
    assert "planned" in proc.stdout and "random" in proc.stdout
    assert len(results["training_history"]) == 3
    # The diagnostic as an epoch hook, every 2nd epoch.
    assert ["compound_error/rmse_h1" in r for r in results["training_history"]] == [False, True, False]
    assert {"obs_loss", "reward_loss", "kl_loss", "total_loss"} <= set(results["training_history"][0])
    profile = results["error_profile"]
    assert {"mean_errors", "std_errors", "growth_rate", "recommended_max_horizon", "single_step_rmse"} <= set(profile)
    assert results["config"]["train"]["epochs"] == 3
    provenance = json.loads((run_dir / "data" / "train" / "provenance.json").read_text())
    assert provenance["env_id"] == "Pendulum-v1" and provenance["episodes"] == 3
    assert provenance["config"]["seed"] == 0 and "torchrl" in provenance["versions"]
    model, meta = load_checkpoint(run_dir / "checkpoint.pt")
    assert meta["env"]["id"] == "Pendulum-v1" and model.det_size == 128
    # CSV logger (the debug preset's) got the per-epoch losses.
    assert list(run_dir.rglob("train/obs_loss.csv"))

    # Same directory again: refused, nothing overwritten.
    stamp = (run_dir / "checkpoint.pt").stat().st_mtime_ns
    again = run_here("preset=debug", f"hydra.run.dir={run_dir}", check=False)
    assert again.returncode != 0 and "already holds checkpoint.pt" in again.stderr
    assert (run_dir / "checkpoint.pt").stat().st_mtime_ns == stamp

    # Train again from the saved dataset, collecting nothing; and beside it (both only read the run), re-plan from
    # the saved checkpoint with other settings, without retraining.
    reuse, evaluated, logs = tmp_path / "reuse", tmp_path / "evaluated", tmp_path / "logs"
    (logs / "reuse").mkdir(parents=True), (logs / "evaluated").mkdir()
    retrain = Started(
        logs / "reuse",
        "preset=debug",
        f"hydra.run.dir={reuse}",
        f"collect.load_from={run_dir / 'data'}",
        "train.overshooting.enabled=true",
        "train.overshooting.distance=3",
        "planner.horizon=auto",
    )
    replan = Started(
        logs / "evaluated",
        f"checkpoint={run_dir}",
        "planner.terminal_value=false",
        "planner.num_candidates=24",
        "planner.top_k=3",
        "planner.horizon=4",
        "eval.episodes=2",
        "eval.save_episodes=true",
        f"hydra.run.dir={evaluated}",
        script="evaluate.py",
    )
    try:
        retrain.result()
        proc = replan.result()
    finally:
        retrain.stop(), replan.stop()
    results = json.loads((reuse / "results.json").read_text())
    assert results["data"]["loaded_from"] == str(run_dir / "data")
    assert not (reuse / "data").exists()
    assert "overshoot_loss" in results["training_history"][0]
    assert results["planning_horizon"] == results["error_profile"]["recommended_max_horizon"]

    results = json.loads((evaluated / "eval_results.json").read_text())
    assert results["terminal_value"] is False and len(results["planned_returns"]) == 2
    # Pendulum's run planned with iCEM: evaluate.py plans with the run's own planner settings, the command
    # line's on top, and says so.
    assert "planning with the run's planner settings (icem); from the command line: planner.terminal_value=false" \
        in proc.stdout
    planner = results["config"]["planner"]
    assert planner["name"] == "icem" and planner["horizon"] == 4 and planner["num_candidates"] == 24
    assert (evaluated / "returns.png").is_file()
    # The planner's episodes, saved as a dataset: whole episodes, their returns those reported.
    episodes, provenance = load_dataset(evaluated / "episodes")
    assert provenance["split"] == "evaluation" and provenance["env_seeds"] == results["evaluation"]["planned"]["seeds"]
    parts = split_episodes(episodes)
    assert len(parts) == 2 and all(bool(e[keys.NEXT, keys.DONE][-1]) for e in parts)
    returns = [float(e[keys.NEXT, keys.REWARD].sum()) for e in parts]
    assert returns == pytest.approx(results["planned_returns"], rel=1e-5)
    # Saved episodes are never written over: refused before the model is loaded.
    (tmp_path / "again" / "episodes").mkdir(parents=True)
    again = run_here(f"checkpoint={run_dir}", "eval.save_episodes=true", f"hydra.run.dir={tmp_path / 'again'}",
                     script="evaluate.py", check=False)  # fmt: skip
    assert again.returncode != 0 and "already holds episodes" in again.stderr
    # A value file given explicitly that the planner would not use is an error, not silently ignored.
    unused = run_here(
        f"checkpoint={run_dir}", f"value_checkpoint={run_dir / 'value.pt'}", "planner.terminal_value=false",
        "planner=cem", f"hydra.run.dir={tmp_path / 'unused'}", script="evaluate.py", check=False,
    )  # fmt: skip
    assert unused.returncode != 0 and "given, but this planner would not use it" in unused.stderr

    # The diagnostic alone, on the held-out episodes saved with the run.
    diagnosed = tmp_path / "diagnosed"
    run_here(
        f"checkpoint={run_dir / 'checkpoint.pt'}", "max_horizon=4", f"hydra.run.dir={diagnosed}", script="diagnose.py"
    )
    profile = json.loads((diagnosed / "diagnosis.json").read_text())["error_profile"]
    assert sorted(profile["mean_errors"], key=int) == ["1", "2", "3", "4"]
    assert (diagnosed / "compound_error.png").is_file()


def test_oracle_run_skips_collection_and_training(tmp_path, run_here):
    run_here("preset=debug", "model=oracle", f"hydra.run.dir={tmp_path}")
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["training_history"] == [] and results["terminal_value"] is False
    assert len(results["planned_returns"]) == 2 and not (tmp_path / "data").exists()


def test_bad_setting_stops_before_collection(tmp_path, run_here):
    proc = run_here("preset=debug", f"hydra.run.dir={tmp_path}", "train.seq_len=500", check=False)
    assert proc.returncode != 0
    assert "train.seq_len=500" in proc.stderr
    assert not (tmp_path / "data").exists()


def test_cartpole_debug_run_learns_termination_and_plans_discrete_actions_with_rounds_at_the_auto_horizon(early):
    """One CartPole run for three checks: termination learned and discrete actions planned; planner-collected
    rounds that extend the data; and planner.horizon=auto with those rounds: each round plans at the horizon the
    diagnostic recommends for that round's model (it used to pass the checks, train, then crash in int("auto")
    building the round's agent)."""
    run_dir, started = early["cartpole"]
    proc = started.result()  # started with the module (EARLY): CartPole, planner.horizon=auto and one round
    results = json.loads((run_dir / "results.json").read_text())
    assert "termination_loss" in results["training_history"][-1]
    assert results["terminal_value"] is False and not (run_dir / "value.pt").exists()
    assert len(results["planned_returns"]) == len(results["random_returns"]) == 2
    model, _ = load_checkpoint(run_dir / "checkpoint.pt")
    assert model.predicts_termination
    assert "terminal value: False" in proc.stdout
    # The planner-collected round extends the data and is trained on.
    assert [r.get("planner_round") for r in results["training_history"]][-1] == 1
    assert len(results["training_history"]) == 3  # 2 epochs on random data, 1 after the round
    provenance = json.loads((run_dir / "data" / "planner_round_1" / "provenance.json").read_text())
    # ... planned at the recommended horizon, as the evaluation is.
    recommended = results["error_profile"]["recommended_max_horizon"]
    assert "H=" in provenance["policy"] and results["planning_horizon"] == recommended
    assert f"recommended horizon {recommended}" in proc.stdout


def test_cartpole_oracle_run_skips_collection_and_training(tmp_path, run_here):
    run_here("preset=debug", "env=cartpole", "model=oracle", f"hydra.run.dir={tmp_path}", "logger.backend=none")
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["training_history"] == [] and results["error_profile"] is None
    assert len(results["planned_returns"]) == 2 and not (tmp_path / "data").exists()


def test_ensemble_run_calibrates_plans_with_a_penalty_and_collects_where_it_is_unsure(early, tmp_path, run_here):
    # Started with the module (EARLY): two members, bootstrapped by episodes, a round collected where they disagree,
    # planned with the disagreement's penalty and a calibrated halt, through the safe agent.
    run_dir, started = early["ensemble"]
    proc = started.result()
    assert "safe agent:" in proc.stdout
    assert "confidence thresholds" in proc.stdout and "disagreement: Spearman" in proc.stdout
    results = json.loads((run_dir / "results.json").read_text())
    thresholds = results["confidence_calibration"]["thresholds"]
    assert set(thresholds) == {"disagreement", "mutual_information", "prior_entropy", "one_step_error"}
    assert isinstance(results["safe_interventions"], int)
    model, _ = load_checkpoint(run_dir / "checkpoint.pt")
    assert type(model).__name__ == "RSSMEnsemble" and model.calibration == thresholds
    assert model.bootstrap == "episodes" and model.bootstrap_counts.shape == (2, 4096)
    # value.per_member=auto: one actor-critic per member, each on its member's state, each with its history.
    value = load_checkpoint(run_dir / "value.pt")[0]
    assert type(value).__name__ == "MemberActorCritics" and len(value.members_list) == 2
    assert (value.det_size, value.stoch_size) == (model.det_size, model.stoch_size)
    assert {record["member"] for record in results["value_history"]} == {0, 1}
    # Every calibrated signal is ranked against the errors, and so is the filter's residual at the start.
    assert set(results["error_profile"]["confidence"]) == set(thresholds) - {"one_step_error"} | {"filter_residual"}
    rounds = [r for r in results["training_history"] if r.get("planner_round") == 1]
    assert rounds and {"round_return", "round_one_step_error"} <= set(rounds[0])
    # The round's agent used thresholds recalibrated on the model fine-tuned so far (here: after the first phase).
    assert {f"round_threshold_{name}" for name in thresholds} <= set(rounds[0])
    assert rounds[0]["round_threshold_disagreement"] > 0
    assert rounds[0]["round_threshold_disagreement"] != thresholds["disagreement"]  # recalibrated after the round
    provenance = json.loads((run_dir / "data" / "train" / "provenance.json").read_text())
    assert "central 0.5" in provenance["policy"]
    assert len(results["planned_returns"]) == 2
    # The forecast script on the run: fan chart, intervals, coverage (on its training episodes: the two held-out
    # episodes would give the fit one, too few for its analogs).
    forecast_dir = tmp_path / "forecast"
    proc = run_here(f"checkpoint={run_dir}", f"data={run_dir / 'data' / 'train'}", "start=20", "horizon=8",
                    "samples=4", "coverage_horizon=3", f"hydra.run.dir={forecast_dir}",
                    script="forecast.py")  # fmt: skip
    out = json.loads((forecast_dir / "forecast.json").read_text())
    assert out["rollouts"] == 8 and len(out["mean"]) == 8 and (forecast_dir / "forecast.png").is_file()
    assert set(out["coverage"]["coverage"]) == {"0.5", "0.9"}
    assert set(out["coverage"]["ranking_if_calibrated"]) == {"1", "2", "3"}
    assert set(out["coverage"]["ranking_interval"]) == {"1", "2", "3"} and "90% interval over the" in proc.stdout
    # Calibrated intervals: fitted on the even-numbered held-out episodes, checked on the others, then reused.
    assert out["calibrated"] and len(out["calibration"]["factors"][0]) == 8
    assert set(out["calibrated_coverage"]["coverage"]["0.9"]) == {"1", "2", "3"}
    # The expected error: fitted with the intervals, ranked on the odd-numbered episodes, given for the forecast.
    assert len(out["calibration"]["expected_error"]["residual_weight"]) == 8 and len(out["expected_error"]) == 8
    assert set(out["calibrated_coverage"]["ranking_expected_error"]) == {"1", "2", "3"}
    assert out["filter_residual"] > 0 and "by the expected error" in proc.stdout
    # ... which also reads its analogs: the errors of the fitted start points (every step: fit_stride=1) most
    # like the forecast's own.
    analogs = out["calibration"]["analogs"]
    assert len(analogs["features"]) == out["calibration"]["starts"] and len(analogs["weights"]) == 8
    assert len(out["analog_features"]) == 2 * len(out["mean"][0]) and "its analogs' errors" in proc.stdout
    reuse_dir = tmp_path / "forecast_reuse"
    run_here(f"checkpoint={run_dir}", "start=20", "horizon=8", "samples=4", "coverage_horizon=3",
             f"calibration={forecast_dir / 'forecast.json'}", f"hydra.run.dir={reuse_dir}", script="forecast.py")
    again = json.loads((reuse_dir / "forecast.json").read_text())
    assert again["calibrated"] and "calibration" not in again and "calibrated_coverage" in again
    # A fit scales the spread of the draws it was fitted on: other draws are refused before any work.
    other = run_here(f"checkpoint={run_dir}", "start=20", "horizon=8", "samples=4", "latent_draws=posterior",
                     f"calibration={forecast_dir / 'forecast.json'}", f"hydra.run.dir={tmp_path / 'forecast_other'}",
                     script="forecast.py", check=False)  # fmt: skip
    assert other.returncode != 0
    assert "fitted with latent_draws=both; this run has latent_draws=posterior" in other.stderr
    assert not (tmp_path / "forecast_other" / "forecast.json").exists()
    bad = run_here(f"checkpoint={run_dir}", "latent_draws=mode", f"hydra.run.dir={tmp_path / 'forecast_bad'}",
                   script="forecast.py", check=False)  # fmt: skip
    assert bad.returncode != 0 and "latent_draws='mode': allowed both, posterior, prior" in bad.stderr
