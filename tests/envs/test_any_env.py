"""Any gymnasium task with Box observations and Box or Discrete actions (env=gym env.id=<id>): sizes, bounds and
time limit read from the task; what is not supported refused before any work, naming what is."""

import importlib.util
import json
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

import rssm_mpc.jobs  # noqa: F401  (registers the schemas and the env resolvers)
from rssm_mpc.data.envs import check_env_spaces, env_name
from rssm_mpc.jobs.checks import check_train_config

ROOT = Path(__file__).resolve().parents[2]
TOYS = Path(__file__).resolve().parents[1]  # tests/toy_envs.py registers the toy tasks


@pytest.fixture(autouse=True)
def toy_envs_importable(monkeypatch):
    monkeypatch.syspath_prepend(str(TOYS))


def cfg_with(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def test_the_generic_env_reads_its_name_and_time_limit_from_the_id():
    cfg = cfg_with("env=gym", "env.id=MountainCarContinuous-v0")
    assert cfg.env.name == "mountaincarcontinuous_v0" and cfg.env.max_episode_steps == 999
    assert cfg.env.oracle is None and cfg.planner.name == "cem"
    facts = check_train_config(cfg_with("env=gym", "env.id=Acrobot-v1", "preset=debug"))
    assert facts["obs_dim"] == 6 and facts["action_dim"] == 3 and facts["action_spec"].domain == "discrete"
    assert env_name("toy_envs:ToyPoint-v0") == "toypoint_v0"


def test_a_file_measured_on_one_task_refuses_another_id():
    with pytest.raises(ValueError, match="env=pendulum holds the settings measured on Pendulum-v1.*env=gym env.id="):
        check_train_config(cfg_with("env.id=MountainCarContinuous-v0"))


@pytest.mark.parametrize(
    "env_id, message",
    [
        ("toy_envs:ToyPointImage-v0", r"image observations \(Box of shape \(8, 8, 3\)\) are not supported"),
        ("toy_envs:ToyPointMulti-v0", r"MultiDiscrete actions of shape \(2,\) are not supported"),
        ("FrozenLake-v1", r"Discrete observations are not supported; supported: observations: a flat Box"),
    ],
)
def test_unsupported_spaces_are_refused_naming_what_is_supported(env_id, message):
    with pytest.raises(ValueError, match=message):
        check_env_spaces(env_id)
    with pytest.raises(ValueError, match=message):
        check_train_config(cfg_with("env=gym", f"env.id={env_id}", "preset=debug"))


@pytest.mark.skipif(importlib.util.find_spec("Box2D") is not None, reason="Box2D is installed here")
def test_a_missing_simulator_is_named_with_the_command_that_installs_it():
    with pytest.raises(ValueError, match=r"its simulator is not installed.*install it with: pip install swig && pip "
                                         r"install \"gymnasium\[box2d\]\""):  # fmt: skip
        check_train_config(cfg_with("env=gym", "env.id=LunarLanderContinuous-v3", "preset=debug"))


@pytest.mark.parametrize("env_id, action_dim", [("ToyPoint-v0", 1), ("ToyPointDiscrete-v0", 3)])
def test_a_task_without_a_file_of_its_own_runs_end_to_end(tmp_path, run_script, env_id, action_dim):
    # scripts/train.py's command line in this process (conftest's run_script; toy_envs importable, as above).
    run_script("train.py", "env=gym", f"env.id=toy_envs:{env_id}", "preset=debug", "threads=1", "logger.backend=none",
               f"hydra.run.dir={tmp_path}")  # fmt: skip
    results = json.loads((tmp_path / "results.json").read_text())
    resolved = results["resolved"]
    assert resolved["max_episode_steps"] == 40 and resolved["obs_dim"] == 2 and resolved["action_dim"] == action_dim
    assert resolved["action_space"] == ("discrete" if "Discrete" in env_id else "continuous")
    assert results["run_name"].startswith(env_name(env_id) + "__")
    assert len(results["planned_returns"]) == 2 and len(results["random_returns"]) == 2
