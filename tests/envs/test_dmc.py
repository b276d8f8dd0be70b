"""DeepMind Control tasks (env=dmc), the collecting agent's exploration noise and the actor-alone planner."""

import pytest
import torch
from hydra import compose, initialize_config_dir
from torchrl.data import Bounded

from rssm_mpc import keys
from rssm_mpc.agent import MPCAgent
from rssm_mpc.data.envs import dmc_action_repeat, dmc_id, dmc_time_limit, make_env
from rssm_mpc.envs import ImaginationEnv
from rssm_mpc.jobs.checks import check_env, check_train_config
from rssm_mpc.models import RSSM, LatentActorCritic
from rssm_mpc.planners import CEMPlanner, PolicyPlanner

CONFIGS = str((__import__("pathlib").Path(__file__).resolve().parents[2] / "configs"))


def compose_train(*overrides):
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        return compose("config", overrides=list(overrides))


def test_the_suite_s_action_repeat_and_episode_length_per_domain():
    assert [dmc_action_repeat(d) for d in ("cartpole", "reacher", "cup", "finger", "cheetah", "walker")] == [
        8, 4, 4, 2, 4, 2]  # fmt: skip
    assert dmc_action_repeat("hopper") == 2
    assert dmc_id("cup", "catch") == "dmc/ball_in_cup-catch"
    assert [dmc_time_limit(r) for r in (1, 2, 4, 8)] == [1000, 500, 250, 125]


def test_env_dmc_composes_the_task_its_action_repeat_and_the_online_schedule():
    cfg = compose_train("env=dmc", "env.domain=cup", "env.task=catch")
    assert cfg.env.id == "dmc/ball_in_cup-catch" and cfg.env.action_repeat == 4
    assert cfg.env.max_episode_steps == 250 and cfg.env.name == "dmc_ball_in_cup_catch"
    assert cfg.schedule.name == "online"
    cfg = compose_train("env=dmc", "env.domain=reacher", "env.task=easy", "env.action_repeat=2")
    assert cfg.env.max_episode_steps == 500
    assert compose_train().schedule.name == "one_pass"  # Pendulum keeps the one-pass recipe


@pytest.mark.parametrize("domain,task", [("cartpole", "swingup"), ("reacher", "easy"), ("cup", "catch")])
def test_a_dmc_task_reads_as_one_float_observation_vector_with_repeated_actions(domain, task):
    pytest.importorskip("dm_control")
    repeat = dmc_action_repeat(domain)
    env = make_env(dmc_id(domain, task), seed=0, action_repeat=repeat)
    obs = env.observation_spec[keys.OBSERVATION]
    assert obs.dtype == torch.float32 and len(obs.shape) == 1
    assert isinstance(env.action_spec, Bounded) and env.action_spec.dtype == torch.float32
    rollout = env.rollout(10_000, break_when_any_done=True)
    assert rollout.shape[0] == dmc_time_limit(repeat)  # the suite's 1,000 env steps, in agent steps
    assert bool(rollout[keys.NEXT, "truncated"][-1]) and not bool(rollout[keys.NEXT, keys.TERMINATED].any())
    rewards = rollout[keys.NEXT, keys.REWARD]
    assert float(rewards.min()) >= 0 and float(rewards.max()) <= repeat  # the repeated steps' rewards summed
    env.close()


def test_a_dmc_episode_is_the_same_for_the_same_seed():
    pytest.importorskip("dm_control")
    a = make_env("dmc/cartpole-swingup", seed=3, action_repeat=8).reset()
    b = make_env("dmc/cartpole-swingup", seed=3, action_repeat=8).reset()
    assert torch.equal(a[keys.OBSERVATION], b[keys.OBSERVATION])


def test_an_unknown_dmc_task_and_action_repeat_on_gymnasium_are_refused_before_any_work():
    pytest.importorskip("dm_control")
    with pytest.raises(ValueError, match="no task cartpole-jump; cartpole's tasks: .*swingup"):
        check_env(compose_train("env=dmc", "env.task=jump").env)
    with pytest.raises(ValueError, match="no task kart-swingup; domains: .*cartpole"):
        check_env(compose_train("env=dmc", "env.domain=kart").env)
    with pytest.raises(ValueError, match="env.action_repeat=4: repeating actions is supported on DeepMind Control"):
        check_train_config(compose_train("env.action_repeat=4"))


def test_a_missing_dm_control_is_named_with_the_command_that_installs_it(monkeypatch):
    import builtins

    real = builtins.__import__

    def no_dm_control(name, *args, **kwargs):
        if name.startswith("dm_control"):
            raise ImportError("No module named 'dm_control'")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_dm_control)
    with pytest.raises(ValueError, match=r'need dm_control .*pip install -e "\.\[dmc\]"'):
        check_env(compose_train("env=dmc").env)


def agent_parts(obs_dim=3):
    torch.manual_seed(0)
    model = RSSM(obs_dim, 2, det_size=16, num_categoricals=4, num_classes=4, hidden_size=16)
    spec = Bounded(low=torch.tensor([-2.0, -0.5]), high=torch.tensor([2.0, 0.5]), shape=(2,))
    return model, spec


def test_exploration_noise_keeps_every_action_in_bounds_and_steps_the_latent_with_it():
    model, spec = agent_parts()
    planner = CEMPlanner(ImaginationEnv(model, spec), planning_horizon=2, optim_steps=1, num_candidates=8, top_k=2)
    agent = MPCAgent(model, planner, exploration_noise=2.0)  # wide noise: many actions would leave the bounds
    td = planner.env.reset().expand(64).clone()
    td.set(keys.OBSERVATION, torch.randn(64, 3))
    out = agent(td)
    action = out[keys.ACTION]
    assert bool((action >= spec.space.low).all() and (action <= spec.space.high).all())
    assert bool((action.abs() == spec.space.high).any())  # clamped, not squashed
    h, s = out[keys.DET_STATE], out[keys.STOCH_STATE]
    assert torch.allclose(out[keys.NEXT, keys.DET_STATE], model.sequence_step(h, s, action))
    quiet = MPCAgent(model, planner)
    assert quiet.exploration_noise == 0.0
    with pytest.raises(ValueError, match="exploration_noise must be a number >= 0"):
        MPCAgent(model, planner, exploration_noise=-0.1)


def test_the_actor_alone_executes_its_mean_with_no_imagined_step():
    model, spec = agent_parts()
    ac = LatentActorCritic(model.det_size, model.stoch_size, spec.space.low, spec.space.high, hidden_size=16)
    actor = ac.policy_module(deterministic=False)  # what the jobs hand the planners (a sampling prior)
    planner = PolicyPlanner(ImaginationEnv(model, spec), 1, policy_module=actor)
    assert planner.imagined_steps == 0
    td = planner.env.reset().expand(5).clone()
    first, second = planner(td.clone())[keys.ACTION], planner(td.clone())[keys.ACTION]
    assert torch.equal(first, second)  # the mean, not a sample
    mean = ac.act(td[keys.DET_STATE], td[keys.STOCH_STATE], True)[0]
    assert torch.allclose(first, mean.clamp(spec.space.low, spec.space.high))
    assert actor.module.deterministic is False  # the module handed in is left as it was
    with pytest.raises(ValueError, match="PolicyPlanner: needs a policy_module"):
        PolicyPlanner(ImaginationEnv(model, spec), 1)


@pytest.mark.parametrize("env_id", ["InvertedPendulum-v5", "HalfCheetah-v5"])
def test_a_mujoco_gymnasium_task_reads_in_float32_through_env_gym(env_id):
    pytest.importorskip("mujoco")
    pytest.importorskip("imageio")
    cfg = compose_train("env=gym", f"env.id={env_id}")
    check_env(cfg.env)  # the simulator is installed and its spaces are supported
    env = make_env(env_id, seed=0, max_episode_steps=int(cfg.env.max_episode_steps))
    assert env.observation_spec[keys.OBSERVATION].dtype == torch.float32  # MuJoCo simulates in float64
    assert env.action_spec.dtype == torch.float32 and isinstance(env.action_spec, Bounded)
    rollout = env.rollout(5)
    assert rollout[keys.OBSERVATION].dtype == torch.float32 and rollout[keys.NEXT, keys.REWARD].dtype == torch.float32
    env.close()


def test_making_a_dmc_task_leaves_the_root_logger_as_it_was():
    # absl (under dm_control) calls logging.basicConfig() on its first message: a handler bound to the sys.stderr of
    # that moment (under pytest, a test's captured stream, closed after it) that would break every later log record.
    pytest.importorskip("dm_control")
    import subprocess
    import sys

    code = ("import logging; from rssm_mpc.data.envs import make_env; "
            "make_env('dmc/cartpole-swingup', seed=0, action_repeat=8).rollout(2); "
            "assert not logging.getLogger().handlers, logging.getLogger().handlers")  # fmt: skip
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, timeout=300)
