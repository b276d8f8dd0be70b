"""Every setting is declared and checked in one place: unknown keys are refused in every group (``+`` ones too),
no check changes what it checks, and the job schemas share their common settings."""

import dataclasses
import doctest
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tensordict import TensorDict

import rssm_mpc.jobs.schema as schema
from rssm_mpc import RSSM, keys
from rssm_mpc.jobs import checks
from rssm_mpc.jobs.checks import (
    check_diagnose_config,
    check_evaluation_config,
    check_forecast_config,
    check_forecast_fits,
    check_lab_cell,
    check_planner,
    check_train_config,
    nearest_setting,
)

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = str(ROOT / "configs")
CHECKS = {
    "config": check_train_config,
    "evaluate": check_evaluation_config,
    "sweep_planner": check_lab_cell,
    "diagnose": check_diagnose_config,
    "forecast": check_forecast_config,
}


def composed(name: str, *overrides: str):
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        return compose(config_name=name, overrides=list(overrides))


@pytest.mark.parametrize(
    "name, overrides, key, suggestion",
    [
        ("config", ["preset=debug", "+train.epoch=5"], "train.epoch", "train.epochs"),
        ("config", ["+env.max_episode_step=100"], "env.max_episode_step", "env.max_episode_steps"),
        ("config", ["+planner.topk=3"], "planner.topk", "planner.top_k"),
        ("config", ["+model.det=3"], "model.det", "model.det_size"),
        ("config", ["model=rssm_ensemble", "+model.member=3"], "model.member", "model.members"),
        ("config", ["model=rssm_ensemble", "+model.hidden=3"], "model.hidden", "model.hidden_size"),
        ("config", ["+train.overshooting.dist=2"], "train.overshooting.dist", "train.overshooting.distance"),
        ("config", ["+planner.uncertainty.penalti=1"], "planner.uncertainty.penalti", "planner.uncertainty.penalty"),
        ("config", ["+planner.optim_steps=3"], "planner.optim_steps", "planner.iterations"),
        ("config", ["+epochs=3"], "epochs", "train.epochs"),
        ("evaluate", ["checkpoint=x", "+eval.episode=3"], "eval.episode", "eval.episodes"),
        ("sweep_planner", ["checkpoint=x", "+planner.topk=3"], "planner.topk", "planner.top_k"),
        ("sweep_planner", ["checkpoint=x", "+elite_fractions=0.2"], "elite_fractions", "elite_fraction"),
        ("diagnose", ["checkpoint=x", "+max_horizons=3"], "max_horizons", "max_horizon"),
        ("forecast", ["checkpoint=x", "+sample=3"], "sample", "samples"),
    ],
)
def test_an_unknown_key_is_refused_with_the_nearest_setting(name, overrides, key, suggestion):
    # Refused before anything else is checked: the checkpoint "x" does not exist.
    with pytest.raises(ValueError) as err:
        CHECKS[name](composed(name, *overrides))
    message = str(err.value)
    assert message.startswith(f"{key} (did you mean {suggestion}?") and "): no such setting." in message
    assert "no group of it takes free keys" in message


def test_every_unknown_key_is_named_in_one_message():
    cfg = composed("config", "+train.epoch=5", "+env.max_episode_step=100", "+planner.topk=3")
    with pytest.raises(ValueError, match="no such settings") as err:
        check_train_config(cfg)
    for key in ("train.epoch", "env.max_episode_step", "planner.topk"):
        assert key in str(err.value)


def test_declared_keys_added_with_plus_and_the_labs_null_top_k_pass():
    # "++" sets a declared key; the lab's planner.top_k: null is dropped for a planner without elites.
    check_train_config(composed("config", "preset=debug", "++train.epochs=1"))
    with pytest.raises(FileNotFoundError, match="checkpoint='x'"):
        check_lab_cell(composed("sweep_planner", "checkpoint=x", "planner=random_shooting"))


def test_a_typo_without_plus_still_fails_at_composition():
    from hydra.errors import ConfigCompositionException

    for override in ("env.max_episode_step=100", "planner.topk=3", "model.det=3"):
        with pytest.raises(ConfigCompositionException):
            composed("config", override)


def test_the_train_script_refuses_an_added_typo_before_any_work(tmp_path, run_script):
    # The script's command line in this process (conftest's run_script): a refusal needs no interpreter of its own.
    run_dir = tmp_path / "run"
    proc = run_script("train.py", "preset=debug", "+train.epoch=5", f"hydra.run.dir={run_dir}", check=False)
    assert proc.returncode != 0
    assert "train.epoch (did you mean train.epochs?" in proc.stderr + proc.stdout
    # Only what Hydra writes itself: its job log and (where it keeps one) its .hydra/ record.
    written = {p.relative_to(run_dir).parts[0] for p in run_dir.rglob("*")} if run_dir.exists() else set()
    assert written <= {"train.log", ".hydra"}, written


def test_a_sweep_refuses_an_added_typo_in_any_cell(tmp_path, run_script):
    sweep_dir = tmp_path / "sweep"
    proc = run_script("train.py", "-m", "preset=debug", "+train.epoch=1,2", f"hydra.sweep.dir={sweep_dir}",
                      check=False)  # fmt: skip
    assert proc.returncode != 0
    assert "train.epoch (did you mean train.epochs?" in proc.stderr + proc.stdout
    assert not sweep_dir.exists() or not any(sweep_dir.iterdir())


def test_unknown_settings_walks_the_schema():
    cfg = OmegaConf.create({"hydra": {"x": 1}, "seed": 0, "train": {"epochs": 1, "overshooting": {"enabled": True,
                                                                                                 "x": 1}}, "y": 2})
    assert schema.unknown_settings(cfg, schema.TrainJobConf) == ["train.overshooting.x", "y"]
    assert "env.max_episode_steps" in schema.declared_settings(schema.TrainJobConf)
    assert schema.free_groups(schema.TrainJobConf) == []
    assert doctest.testmod(schema).failed == 0


def test_nearest_setting_prefers_the_same_group():
    declared = ["collect.episodes", "train.epochs", "train.seq_len", "eval.episodes"]
    assert nearest_setting("train.epoch", declared) == "train.epochs"
    assert nearest_setting("train.episodes", declared) == "collect.episodes"
    assert nearest_setting("train.zzz", declared) is None


def test_no_check_changes_the_model_it_checks(monkeypatch):
    built = []

    def build_and_keep(*args, **kwargs):
        built.append(checks_build_model(*args, **kwargs))
        return built[-1]

    checks_build_model = checks.build_model
    monkeypatch.setattr(checks, "build_model", build_and_keep)
    cfg = composed("config", "preset=debug", "model=rssm_ensemble", "model.members=2",
                   "planner.uncertainty.halt_threshold=calibrated")  # fmt: skip
    check_train_config(cfg)
    assert built and built[0].calibration == {}
    assert cfg.planner.uncertainty.halt_threshold == "calibrated"


def test_a_calibrated_halt_is_checked_with_a_stand_in_only_for_a_model_to_be_trained():
    cfg = composed("config", "preset=debug", "model=rssm_ensemble", "model.members=2",
                   "planner.uncertainty.halt_threshold=calibrated", "planner.terminal_value=false",
                   "planner.policy_prior=false")  # fmt: skip
    model = checks.build_model(cfg.model, 3, 1)
    spec = checks.build_env(cfg.env).action_spec
    check_planner(cfg, model, spec, cfg.env.id, False, calibrated_later=True)
    assert model.calibration == {}
    # A trained model without thresholds (a checkpoint never calibrated) is refused before any work.
    with pytest.raises(ValueError, match="uncertainty.halt_threshold=calibrated, but the model has no calibrated"):
        check_planner(cfg, model, spec, cfg.env.id, False)
    model.calibration = {"disagreement": 0.5}
    check_planner(cfg, model, spec, cfg.env.id, False)
    assert model.calibration == {"disagreement": 0.5}


@pytest.mark.parametrize(
    "name, override, message",
    [
        ("diagnose", "max_horizon=0", "max_horizon must be a positive integer, got 0"),
        ("diagnose", "warmup=-1", "warmup must be a non-negative integer, got -1"),
        ("diagnose", "device=tpu", "device='tpu'; allowed"),
        ("diagnose", "seed=-1", r"seed must be an integer in \[0, 4294967295\]"),
        ("forecast", "samples=0", "samples must be a positive integer, got 0"),
        ("forecast", "latent_draws=mode", "latent_draws='mode': allowed both, posterior, prior"),
        ("forecast", "start=-1", "start must be a non-negative integer"),
    ],
)
def test_diagnose_and_forecast_settings_are_checked_before_the_checkpoint(name, override, message):
    with pytest.raises(ValueError, match=message):
        CHECKS[name](composed(name, "checkpoint=/no/such/run", override))
    with pytest.raises(FileNotFoundError, match="checkpoint='/no/such/run'"):
        CHECKS[name](composed(name, "checkpoint=/no/such/run"))


def test_forecast_settings_are_checked_against_the_episodes(tmp_path):
    (tmp_path / "checkpoint.pt").write_bytes(b"")
    cfg = composed("forecast", f"checkpoint={tmp_path}", f"data={tmp_path}", "start=5", "horizon=4")
    facts = check_forecast_config(cfg)
    assert facts["checkpoint"] == tmp_path / "checkpoint.pt" and facts["fit"] and facts["calibration"] is None
    model = RSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
    one = TensorDict({"observation": torch.zeros(10, 3), "action": torch.zeros(10, 1),
                      keys.TRAJ_ID: torch.zeros(10, dtype=torch.long)}, [10])  # fmt: skip
    two = torch.cat([one, one.clone().update({keys.TRAJ_ID: torch.ones(10, dtype=torch.long)})])
    assert len(check_forecast_fits(cfg, facts, model, {}, two, {})) == 2
    with pytest.raises(ValueError, match="a known-dynamics model has nothing to forecast"):
        check_forecast_fits(cfg, facts, torch.nn.Linear(1, 1), {}, two, {})
    with pytest.raises(ValueError, match=r"episode=2: the data holds episodes 0..1"):
        check_forecast_fits(composed("forecast", f"checkpoint={tmp_path}", "episode=2"), facts, model, {}, two, {})
    data = one
    with pytest.raises(ValueError, match=r"start=5 \+ horizon=9 must stay inside episode 0"):
        check_forecast_fits(composed("forecast", f"checkpoint={tmp_path}", "start=5", "horizon=9", "calibrate=false"),
                            facts, model, {}, data, {})  # fmt: skip
    with pytest.raises(ValueError, match="calibrate=true fits on half of the episodes"):
        check_forecast_fits(cfg, facts, model, {}, data, {})


def test_the_job_schemas_share_one_declaration_of_the_common_settings():
    jobs = [schema.TrainJobConf, schema.EvaluateJobConf, schema.LabJobConf, schema.DiagnoseJobConf,
            schema.ForecastJobConf]  # fmt: skip
    for job in jobs:
        assert issubclass(job, schema.JobConf)
        own = set(vars(job).get("__annotations__", {}))
        assert not own & {"seed", "device", "threads", "resume", "logger"}, job.__name__
    for job in jobs[:3]:
        assert issubclass(job, schema.PlanningJobConf)
    assert {f.name: f.default for f in dataclasses.fields(schema.LabJobConf)}["progress"] is False
    # The composed configs keep their settings and defaults.
    assert composed("sweep_planner", "checkpoint=x").progress is False
    evaluate = composed("evaluate", "checkpoint=x")
    assert evaluate.progress is True and evaluate.logger.backend == "none" and evaluate.resume is None
    forecast = composed("forecast", "checkpoint=x")
    assert "progress" not in forecast and (forecast.seed, forecast.device, forecast.threads) == (0, "auto", None)
    env = composed("config", "env=cartpole").env
    assert OmegaConf.get_type(env) is schema.EnvConf and env.oracle == "rssm_mpc.models.CartPoleOracle"


@pytest.mark.parametrize(
    "name, override, message",
    [
        ("config", "threads=0", "threads must be a positive integer, got 0"),
        ("config", "train.updates_per_epoch=0", "train.updates_per_epoch must be a positive integer, got 0"),
        ("config", "train.lr=0", "train.lr must be a positive number, got 0"),
        ("config", "train.obs_weight=-1", "train.obs_weight must be a non-negative number, got -1"),
        ("config", "value.gamma=0", r"value.gamma must be in \(0, 1\], got 0"),
        ("config", "diagnose.calibration_quantile=1.5", r"diagnose.calibration_quantile must be in \(0, 1\], got 1.5"),
        ("config", "diagnose.interval=-1", "diagnose.interval must be a non-negative integer, got -1"),
        ("config", "env.max_episode_steps=0", "env.max_episode_steps must be a positive integer, got 0"),
        ("evaluate", "eval.episodes=0", "eval.episodes must be a positive integer, got 0"),
        ("evaluate", "eval.batch_episodes=-1", "eval.batch_episodes must be a positive integer, got -1"),
        ("sweep_planner", "timing_steps=-1", "timing_steps must be a non-negative integer, got -1"),
        ("sweep_planner", "diagnose.stride=0", "diagnose.stride must be a positive integer, got 0"),
    ],
)
def test_the_ranges_a_schema_declares_are_checked(name, override, message):
    checkpoint = [] if name == "config" else ["checkpoint=/no/such/run"]  # refused before the checkpoint is read
    with pytest.raises(ValueError, match=message):
        CHECKS[name](composed(name, *checkpoint, override))


def test_a_declared_range_is_one_the_checks_know_and_nullable_fields_may_be_null():
    with pytest.raises(ValueError, match="check='positiv'; allowed: positive"):
        schema.setting(1, check="positiv")
    rules = {path: (rule, nullable) for path, rule, nullable in schema.setting_rules(schema.TrainJobConf)}
    assert rules["train.updates_per_epoch"] == ("positive", True) and rules["threads"] == ("positive", True)
    assert rules["value.lam"] == ("[0, 1]", False) and "collect.episodes" not in rules  # conditional: by hand
    docs = schema.setting_docs(schema.TrainJobConf)
    assert docs["train.epochs"] == "one epoch samples as many steps as the dataset holds"
    check_train_config(composed("config", "preset=debug", "train.updates_per_epoch=null", "threads=1"))


def test_a_run_saved_before_a_setting_existed_resumes_while_the_setting_keeps_the_old_behaviour():
    from rssm_mpc.jobs.resume import config_differences

    saved = {"env": {"id": "Pendulum-v1"}, "model": {"det_size": 128}, "constraint": {"index": None}}
    now = {"env": {"id": "Pendulum-v1", "from_pixels": False, "image_size": 64},
           "model": {"det_size": 128, "image_shape": None, "cnn_depth": 32},
           "constraint": {"index": None, "tighten": None, "confidence": 0.9}}  # fmt: skip
    assert config_differences(saved, now) == []
    now["env"]["from_pixels"] = True  # a run from the state cannot continue from pixels
    assert config_differences(saved, now) == ["env.from_pixels: '<unset>' in the run, True now"]
