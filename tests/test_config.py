"""Config composition and the checks that run before any work starts."""

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import MissingConfigException

from rssm_mpc.jobs.build import build_model, model_kwargs, planner_class
from rssm_mpc.jobs.checks import check_train_config as validate_config

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")


def cfg_with(*overrides):
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def test_defaults_are_the_reference_recipe():
    cfg = cfg_with()
    assert cfg.env.id == "Pendulum-v1"
    assert (cfg.collect.episodes, cfg.train.epochs, cfg.train.batch_size, cfg.train.seq_len) == (100, 200, 32, 50)
    assert cfg.train.lr == pytest.approx(3e-4)
    assert (cfg.model.det_size, cfg.model.num_categoricals, cfg.model.num_classes, cfg.model.hidden_size) == (
        128,
        16,
        16,
        128,
    )
    assert cfg.logger.backend == "wandb" and cfg.logger.mode == "offline"
    assert cfg.device == "auto"


def test_overrides_compose():
    cfg = cfg_with("model.det_size=64", "collect.episodes=20", "train.epochs=5")
    assert (cfg.model.det_size, cfg.collect.episodes, cfg.train.epochs) == (64, 20, 5)


def test_debug_preset_shrinks_and_command_line_still_wins():
    cfg = cfg_with("preset=debug", "train.epochs=3")
    assert cfg.collect.episodes == 3 and cfg.planner.num_candidates == 16
    assert cfg.train.epochs == 3


def test_unknown_env_group_lists_the_choices():
    with pytest.raises(MissingConfigException, match="pendulum"):
        cfg_with("env=pendulm")


def test_env_derived_model_sizes_are_filled_and_checked():
    cfg = cfg_with()
    node = model_kwargs(cfg.model, obs_dim=3, action_dim=1)
    assert node["obs_dim"] == 3 and node["action_dim"] == 1
    model = build_model(cfg.model, 3, 1)
    assert model.obs_dim == 3 and model.det_size == 128
    with pytest.raises(ValueError, match="model.obs_dim=4 does not match"):
        model_kwargs(cfg_with("model.obs_dim=4").model, obs_dim=3, action_dim=1)


@pytest.mark.parametrize(
    "override, message",
    [
        ("env.id=NoSuchEnv-v0", "env.id='NoSuchEnv-v0' is not a registered"),
        ("model.det_size=0", "det_size must be a positive integer"),
        ("model.hidden_size=-8", "hidden_size must be a positive integer"),
        ("train.seq_len=201", r"train.seq_len=201 is longer than an episode"),
        ("train.batch_size=0", "train.batch_size must be a positive integer"),
        ("train.epochs=0", "train.epochs must be a positive integer"),
        ("collect.episodes=-1", "collect.episodes must be a positive integer"),
        ("logger.backend=tensorboard", "logger.backend='tensorboard'; allowed: wandb, csv, none"),
        ("device=tpu", "device='tpu'; allowed"),
        ("diagnose.max_horizon=250", "exceeds an episode"),
        ("train.kl_balance=1.5", r"train.kl_balance must be in \[0, 1\]"),
        ("eval.first_seed=-5", r"eval.first_seed must be an integer in \[0, 4294967295\], got -5"),
        ("seed=-1", r"seed must be an integer in \[0, 4294967295\]"),
        ("value.actor_lr=-1", "value.actor_lr must be a positive number, got -1"),
        ("value.critic_lr=0", "value.critic_lr must be a positive number"),
        ("value.lam=5", r"value.lam must be in \[0, 1\], got 5"),
        ("value.target_tau=3", r"value.target_tau must be in \(0, 1\], got 3"),
        ("value.entropy_weight=-1", "value.entropy_weight must be a non-negative number"),
        ("value.per_member=each", "value.per_member='each'; allowed: auto, true, false"),
        ("train.checkpoint_every=0", "train.checkpoint_every must be a positive integer"),
        ("train.nonfinite=ignore", "train.nonfinite='ignore'; allowed: raise, skip"),
        ("resume=/no/such/run", "resume='/no/such/run': no such run directory"),
        (
            "train.batch_size=100000000",
            r"train.batch_size=100000000 with train.seq_len=50: one update needs at least "
            r"about \d+\.\d GiB \(estimated\), and \d+\.\d GiB of memory is available",
        ),
        ("value.batch_size=1000000000", "value.batch_size=1000000000 with value.horizon=15"),
    ],
)
def test_bad_settings_fail_before_any_work(override, message):
    with pytest.raises((ValueError, FileNotFoundError), match=message):
        validate_config(cfg_with(override))


def test_valid_config_reports_the_env_dims():
    facts = validate_config(cfg_with("preset=debug"))
    assert (facts["obs_dim"], facts["action_dim"]) == (3, 1)


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["planner=cem", "planner.top_k=600"], "planner.top_k=600 elites cannot exceed planner.num_candidates=500"),
        (["planner.top_k=100"], "planner.top_k=100 elites cannot exceed planner.num_candidates=90"),
        (["planner.horizon=0"], "planner.horizon must be a positive integer"),
        (["planner.iterations=-1"], "planner.iterations must be a positive integer"),
        (["planner.dtype=float16"], "planner.dtype='float16'; allowed: auto, float32, bfloat16"),
        (["model=oracle", "planner.horizon=auto"], "planner.horizon=auto needs a learned model"),
        (
            ["train.overshooting.enabled=true", "train.overshooting.distance=50"],
            "must be smaller than train.seq_len=50",
        ),
    ],
)
def test_bad_planner_and_overshooting_settings(overrides, message):
    with pytest.raises(ValueError, match=message):
        validate_config(cfg_with(*overrides))


def test_planner_group_choices():
    # Pendulum plans with iCEM by default (its env file picks it); the command line wins; CartPole keeps CEM.
    default = cfg_with().planner
    assert (default.name, default.num_candidates, default.top_k, default.return_best) == ("icem", 90, "auto", False)
    assert (default.policy_prior, default.policy_samples) == ("auto", "auto")
    reference = cfg_with("planner=cem").planner
    assert (reference.name, reference.num_candidates, reference.iterations) == ("cem", 500, 5)
    assert cfg_with("env=cartpole").planner.name == "cem"
    assert cfg_with("planner=mppi", "env=pendulum").planner.name == "mppi"
    rs = cfg_with("planner=random_shooting").planner
    assert rs._target_ == "rssm_mpc.planners.RandomShootingPlanner" and rs.num_candidates == 500
    assert "iterations" not in rs and "top_k" not in rs  # its own planner, not a CEM setting
    assert cfg_with("planner.horizon=auto").planner.horizon == "auto"


def test_env_time_limit_is_applied():
    from rssm_mpc.jobs.build import build_env

    env = build_env(cfg_with("env.max_episode_steps=30").env, seed=0)
    assert env.rollout(100).shape == (30,)


def test_cartpole_composes_its_own_windows_termination_and_oracle():
    cfg = cfg_with("env=cartpole")
    assert (cfg.env.id, cfg.env.max_episode_steps, cfg.train.seq_len) == ("CartPole-v1", 500, 10)
    facts = validate_config(cfg)
    assert facts["action_dim"] == 2 and facts["action_spec"].domain == "discrete"
    model = build_model(cfg.model, facts["obs_dim"], facts["action_dim"])
    assert model.predicts_termination and model.reward_net[-1].out_features == 2
    oracle = cfg_with("env=cartpole", "model=oracle")
    assert type(build_model(oracle.model, 4, 2)).__name__ == "CartPoleOracle"
    pendulum = cfg_with()
    assert not build_model(pendulum.model, 3, 1).predicts_termination
    assert type(build_model(cfg_with("model=oracle").model, 3, 1)).__name__ == "PendulumOracle"


@pytest.mark.parametrize(
    "overrides, message",
    [
        (
            ["env=cartpole", "planner.init_std=0.5"],
            r"planner.init_std=0.5 applies to continuous actions; "
            r"this env's actions are discrete \(OneHot, 2 choices\)",
        ),
        (["env=cartpole", "planner.min_std=0.1"], r"planner.min_std=0.1 applies to continuous actions"),
        (
            ["env=cartpole", "planner.terminal_value=true"],
            r"planner.terminal_value=True: the learned terminal value's actor samples continuous",
        ),
        (["env=cartpole", "planner.min_prob=0.7"], r"planner.min_prob must be in \[0, 1/2\)"),
        (
            ["planner=cem", "planner.min_prob=0.1"],
            r"planner.min_prob=0.1 applies to discrete actions; this env's actions are continuous",
        ),
        (["planner.terminal_value=maybe"], "planner.terminal_value='maybe'; allowed: auto, true, false"),
    ],
)
def test_settings_for_the_other_action_space_fail_clearly(overrides, message):
    with pytest.raises(ValueError, match=message):
        validate_config(cfg_with(*overrides))


@pytest.mark.parametrize(
    "override, message",
    [
        ("train.epochs=abc", "Value 'abc' of type 'str' could not be converted to Integer"),
        ("seed=abc", "Value 'abc' of type 'str' could not be converted to Integer"),
        ("eval.random_baseline=maybe", "Value 'maybe' is not a valid bool"),
        ("train.epoch=5", "Could not override 'train.epoch'"),
    ],
)
def test_the_schema_rejects_wrong_types_and_unknown_keys_at_composition(override, message):
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException) as err:
        cfg_with(override)
    assert message in str(err.value.__cause__ or err.value) or message in repr(err.value)


def test_every_job_config_composes_with_its_schema():
    from omegaconf import OmegaConf

    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        for name, overrides in [("evaluate", ["checkpoint=x"]), ("sweep_planner", ["checkpoint=x"]),
                                ("diagnose", ["checkpoint=x"])]:  # fmt: skip
            cfg = compose(config_name=name, overrides=overrides)
            assert OmegaConf.get_type(cfg).__name__.endswith("JobConf"), name


def test_planner_dtype_applies_while_planning_only():
    """planner.dtype sets the model's fast-path precision for the planning it wraps; the diagnostics and the
    actor-critic outside it keep the model's own."""
    import torch

    from rssm_mpc import RSSM
    from rssm_mpc.jobs.build import planning_precision

    model = RSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
    assert model.fast_path.matmul_dtype is None
    with planning_precision(model, "bfloat16"):
        assert model.fast_path.matmul_dtype == torch.bfloat16
    assert model.fast_path.matmul_dtype is None
    with planning_precision(torch.nn.Linear(2, 2), "bfloat16"):  # a model without a fast path: nothing to set
        pass


def test_episodes_of_another_env_are_refused_by_the_diagnostic_before_it_runs():
    import torch
    from tensordict import TensorDict

    from rssm_mpc import RSSM
    from rssm_mpc.jobs.diagnose import check_data_fits_model

    model = RSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
    cartpole = TensorDict({"observation": torch.zeros(10, 4), "action": torch.zeros(10, 2)}, [10])
    message = r"\(CartPole-v1\) have 4-dim observations and 2-dim actions; .*\(Pendulum-v1\)"
    with pytest.raises(ValueError, match=message):
        check_data_fits_model(model, {"env": {"id": "Pendulum-v1"}}, cartpole, {"env_id": "CartPole-v1"}, Path("d"))
    pendulum = TensorDict({"observation": torch.zeros(10, 3), "action": torch.zeros(10, 1)}, [10])
    check_data_fits_model(model, {}, pendulum, {}, Path("d"))


PLANNERS = sorted(p.stem for p in (Path(CONFIGS) / "planner").glob("*.yaml"))


@pytest.mark.parametrize("planner", PLANNERS)
def test_every_planner_config_composes_and_passes_the_checks(planner):
    assert validate_config(cfg_with("preset=debug", f"planner={planner}"))["action_dim"] == 1


@pytest.mark.parametrize("planner", PLANNERS)
def test_every_planner_config_plans_cartpole_or_says_it_plans_continuous_actions_only(planner):
    if planner_class(cfg_with(f"planner={planner}").planner).supports_discrete:
        validate_config(cfg_with("env=cartpole", f"planner={planner}"))
        return
    with pytest.raises(ValueError, match="continuous actions"):
        validate_config(cfg_with("env=cartpole", f"planner={planner}"))


def test_mppi_composes_on_cartpole_with_its_discrete_settings():
    validate_config(cfg_with("env=cartpole", "planner=mppi"))
    with pytest.raises(ValueError, match="max_std=1.0 applies to continuous actions"):
        validate_config(cfg_with("env=cartpole", "planner=mppi", "planner.max_std=1.0"))


def test_policy_prior_needs_a_learned_continuous_model():
    validate_config(cfg_with("planner.policy_prior=true"))
    with pytest.raises(ValueError, match="planner.policy_prior=true: the policy prior is the terminal value's actor"):
        validate_config(cfg_with("model=oracle", "planner.policy_prior=true"))


def test_an_automatic_policy_prior_follows_the_terminal_value():
    from rssm_mpc.jobs.build import uses_policy_prior

    auto = cfg_with().planner
    assert uses_policy_prior(auto, available=True) and not uses_policy_prior(auto, available=False)
    assert not uses_policy_prior(cfg_with("planner.policy_prior=false").planner, available=True)
    # Where the run has no actor (known dynamics, no terminal value), auto is off rather than an error.
    validate_config(cfg_with("model=oracle"))
    validate_config(cfg_with("planner.terminal_value=false"))
    with pytest.raises(ValueError, match="planner.policy_prior='maybe'; allowed: auto, true, false"):
        validate_config(cfg_with("planner.policy_prior=maybe"))
    # MPPI's default is auto too (TD-MPC2's policy samples); CartPole's discrete MPPI has no actor: off, no error.
    mppi = cfg_with("planner=mppi").planner
    assert mppi.policy_prior == "auto" and uses_policy_prior(mppi, available=True)
    validate_config(cfg_with("env=cartpole", "planner=mppi"))


def test_ensemble_model_composes_and_builds():
    cfg = cfg_with("model=rssm_ensemble", "model.members=3")
    model = build_model(cfg.model, 3, 1)
    assert type(model).__name__ == "RSSMEnsemble" and model.ensemble_size == 3 and model.det_size == 3 * 128
    validate_config(cfg)


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["model=rssm_ensemble", "model.members=0"], "members must be a positive integer, got 0"),
        (["model=rssm_ensemble", "model.propagation=ts9"], "propagation must be one of all, ts_inf, ts1"),
        (["model=rssm_ensemble", "model.bootstrap=episode"], "bootstrap must be one of false, episodes, windows"),
        (["planner.uncertainty.penalty=1.0"], "'disagreement' signal, which this env's imagination does not give"),
        (["model=oracle", "planner.uncertainty.penalty=1.0", "planner.uncertainty.signal=prior_entropy"],
         "'prior_entropy' signal, which this env's imagination does not give"),
        (["planner.uncertainty.signal=entropy", "planner.uncertainty.penalty=1.0"],
         "uncertainty.signal must be one of disagreement, mutual_information, prior_entropy"),
        (["planner.uncertainty.propagation=ts_inf"], "propagation applies to an ensemble"),
        (["collect.exploration_bonus=1.0"], "collect.exploration_bonus=1.0: the bonus is the ensemble's disagreement"),
        (["collect.random_action_scale=0"], "collect.random_action_scale must be in \\(0, 1\\]"),
        (["env=cartpole", "collect.random_action_scale=0.5"], "actions are discrete"),
    ],
)
def test_uncertainty_settings_fail_before_any_work(overrides, message):
    with pytest.raises(ValueError, match=message):
        validate_config(cfg_with(*overrides))


def test_uncertainty_settings_that_need_a_trained_model_pass_the_checks():
    # A calibrated halt on a model still to be trained: its thresholds come after training.
    validate_config(cfg_with("model=rssm_ensemble", "planner.uncertainty.halt_threshold=calibrated"))
    validate_config(cfg_with("planner.uncertainty.signal=prior_entropy", "planner.uncertainty.penalty=0.1"))
    validate_config(cfg_with("model=rssm_ensemble", "collect.exploration_bonus=1.0", "collect.planner_rounds=1",
                             "planner.uncertainty.propagation=ts_inf"))  # fmt: skip


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["constraint.index=7", "constraint.limit=6"], r"constraint.index=7: Pendulum-v1's observations have 3 "
                                                       r"dimensions \(allowed: 0..2\)"),
        (["constraint.index=2"], "set both constraint.index and constraint.limit"),
        (["constraint.action_change=-1"], "constraint.action_change must be null or a number > 0"),
        (["constraint.action_change=0.5", "env=cartpole"], "action_change limits continuous actions"),
        (["constraint.index=2", "constraint.limit=6", "constraint.mode=soft"], "feasibility or penalty"),
    ],
)
def test_constraint_settings_fail_before_any_work(overrides, message):
    with pytest.raises(ValueError, match=message):
        validate_config(cfg_with(*overrides))


def test_an_action_change_limit_alone_is_a_valid_constraint():
    validate_config(cfg_with("constraint.action_change=0.5"))


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["agent.safe=true", "model=oracle"], "a known-dynamics model has no confidence signal"),
        (["agent.safe=true", "agent.signal=disagreement"], "agent.signal='disagreement': RSSM gives prior_entropy"),
        (["agent.safe=true", "env=cartpole"], "need continuous actions"),
        (["agent.safe=true", "agent.steps=0"], "agent.steps"),
    ],
)
def test_safe_agent_settings_fail_before_any_work(overrides, message):
    with pytest.raises(ValueError, match=message):
        validate_config(cfg_with(*overrides))
