"""Constraints tightened by the model's own expected error: the margin at imagined step k is a quantile of the
model's held-out k-step errors (constraint.tighten=calibrated) or its geometric bound (growth)."""

from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from rssm_mpc import RSSM, keys
from rssm_mpc.data import collect_episodes, make_env, split_episodes
from rssm_mpc.diagnostics import ERROR_LEVELS, calibrate_errors
from rssm_mpc.envs import ImaginationEnv
from rssm_mpc.models import load_checkpoint, save_checkpoint
from rssm_mpc.planners import CEMPlanner
from rssm_mpc.planners.objective import Constraint, constraint_margin


def errors_table(curve_of_level):
    """A calibration whose quantile at level q and horizon k is ``curve_of_level(q, k)`` on every dimension."""
    quantiles = [[[curve_of_level(q, k)] * 3 for k in range(1, 6)] for q in ERROR_LEVELS]
    return {"levels": list(ERROR_LEVELS), "quantiles": quantiles, "samples": 100}


def test_the_margin_is_the_calibrated_quantile_at_each_step_and_grows_as_the_errors_do():
    errors = errors_table(lambda q, k: q * 0.1 * 1.5 ** (k - 1))
    margin = constraint_margin(errors, Constraint(index=2, limit=6.0, tighten="calibrated", confidence=0.9), 7)
    expected = torch.tensor([0.09 * 1.5 ** (k - 1) for k in range(1, 6)] + [0.09 * 1.5**4] * 2)
    assert torch.allclose(margin, expected, rtol=1e-5)  # beyond the calibrated horizon: its last value
    assert bool((margin[1:] >= margin[:-1]).all())
    between = constraint_margin(errors, Constraint(index=2, limit=6.0, tighten="calibrated", confidence=0.905), 1)
    assert float(between[0]) == pytest.approx(0.0905, rel=1e-5)  # interpolated between the recorded levels
    growth = constraint_margin(errors, Constraint(index=2, limit=6.0, tighten="growth", confidence=0.9), 7)
    assert torch.allclose(growth, torch.tensor([0.09 * 1.5 ** (k - 1) for k in range(1, 8)]), rtol=1e-4)


def test_the_calibrated_errors_are_the_quantiles_of_the_held_out_k_step_errors():
    torch.manual_seed(0)
    model = RSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
    episodes = split_episodes(collect_episodes(make_env("Pendulum-v1", seed=0, max_episode_steps=30), 2,
                                               frames_per_batch=60))  # fmt: skip
    errors = calibrate_errors(model, episodes, max_horizon=4, warmup=2, stride=3, sample=False)
    table = torch.tensor(errors["quantiles"])
    assert table.shape == (len(ERROR_LEVELS), 4, 3) and errors["samples"] == 2 * 8
    assert bool((table[1:] >= table[:-1]).all())  # a higher level is a larger error
    # The same errors start by start: filter up to t0, imagine the next 4 actions, compare with o_{t0+1..t0+4}.
    errors_by_start = []
    for episode in episodes:
        obs, act = episode["observation"], episode["action"]
        post = model.observe(obs[None], act[None], sample=False)
        for t0 in range(2, obs.shape[0] - 4, 3):
            h, s = post["det_states"][:, t0], post["stoch_states"][:, t0]
            preds = model.imagine(h, s, act[None, t0 : t0 + 4], sample=False)["obs_preds"][0]
            errors_by_start.append((preds - obs[t0 + 1 : t0 + 5]).abs())
    expected = torch.stack(errors_by_start).double().quantile(0.5, 0)
    assert torch.allclose(table[ERROR_LEVELS.index(0.5)], expected.float(), atol=1e-5)


def planner_on(model, **constraint):
    env = ImaginationEnv(model, Bounded(-2.0, 2.0, shape=(1,)))
    return CEMPlanner(env, planning_horizon=4, optim_steps=2, num_candidates=32, top_k=4,
                      constraint={"index": 2, "limit": 0.5, **constraint})  # fmt: skip


def small_model():
    torch.manual_seed(1)
    return RSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)


def start(model):
    h = torch.randn(2, model.det_size)
    return TensorDict({keys.DET_STATE: h, keys.STOCH_STATE: model.prior(h).sample.detach()}, [2])


def test_a_margin_of_zero_plans_draw_for_draw_what_the_plain_constraint_plans():
    model = small_model()
    model.error_calibration = errors_table(lambda q, k: 0.0)
    td = start(model)
    torch.manual_seed(3)
    plain = planner_on(model)(td.clone())[keys.ACTION]
    torch.manual_seed(3)
    tightened = planner_on(model, tighten="calibrated")(td.clone())[keys.ACTION]
    assert torch.equal(plain, tightened)


def test_a_margin_makes_a_candidate_infeasible_that_keeps_the_limit_without_it():
    constraint = Constraint(index=0, limit=1.0)
    predicted = torch.tensor([[[0.7, 0.0, 0.0], [0.8, 0.0, 0.0]]])  # [N=1, H=2, D]: within the limit
    assert float(constraint.excess(predicted).sum()) == 0.0
    margin = torch.tensor([0.2, 0.4])  # the second step's prediction could be 1.2
    assert torch.allclose(constraint.excess(predicted, margin), torch.tensor([[0.0, 0.2]]))


def test_the_planner_reads_the_margin_from_the_model_and_it_survives_a_checkpoint(tmp_path):
    model = small_model()
    model.error_calibration = errors_table(lambda q, k: q * k)
    planner = planner_on(model, tighten="calibrated", confidence=0.5)
    assert torch.allclose(planner.objective.margin, torch.tensor([0.5, 1.0, 1.5, 2.0]))
    save_checkpoint(tmp_path / "m.pt", model)
    loaded, _ = load_checkpoint(tmp_path / "m.pt")
    assert loaded.error_calibration["quantiles"] == model.error_calibration["quantiles"]


@pytest.mark.parametrize(
    "constraint, message",
    [
        ({"tighten": "calibrated", "confidence": 1.0}, r"constraint.confidence must be a number in \(0, 1\), got 1.0"),
        ({"tighten": "calibrated", "confidence": 0}, r"constraint.confidence must be a number in \(0, 1\)"),
        ({"tighten": "robust"}, r"constraint.tighten='robust'; allowed: null, calibrated, growth"),
    ],
)
def test_bad_tightening_settings_are_clear_errors(constraint, message):
    with pytest.raises(ValueError, match=message):
        planner_on(small_model(), **constraint)


def test_tightening_on_a_model_without_calibrated_errors_is_a_clear_error():
    with pytest.raises(ValueError, match=r"constraint.tighten=calibrated reads the model's k-step errors calibrated "
                                         r"on held-out episodes, and this model has none"):  # fmt: skip
        planner_on(small_model(), tighten="calibrated")


def test_a_run_with_a_tightened_constraint_refuses_a_model_that_is_never_calibrated():
    from hydra import compose, initialize_config_dir

    import rssm_mpc.jobs  # noqa: F401
    from rssm_mpc.jobs.checks import check_train_config

    ROOT = Path(__file__).resolve().parents[2]

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        oracle = compose(config_name="config", overrides=["preset=debug", "model=oracle", "constraint.index=2",
                                                          "constraint.limit=6", "constraint.tighten=growth"])
        learned = compose(config_name="config", overrides=["preset=debug", "constraint.index=2", "constraint.limit=6",
                                                           "constraint.tighten=growth", "constraint.confidence=0.95"])
    with pytest.raises(ValueError, match="this model has none"):
        check_train_config(oracle)
    check_train_config(learned)  # its errors are calibrated after training


def test_the_online_loop_refits_the_margin_and_records_the_cost_of_every_training_step(tmp_path, run_script):
    import json

    run_dir = tmp_path / "run"
    run_script("train.py", "preset=debug", "schedule=online", "schedule.env_steps=600", "eval.every=null",
               "eval.episodes=1", "eval.random_baseline=false", "constraint.index=2", "constraint.limit=6",
               "constraint.tighten=calibrated", "logger.backend=none", "threads=1",
               f"hydra.run.dir={run_dir}")  # fmt: skip
    results = json.loads((run_dir / "results.json").read_text())
    cost = results["training_cost"]
    assert cost["steps"] == 600 and len(cost["per_iteration"]) == 2
    assert results["cost_rate"] == cost["violating_steps"] / 600
    from rssm_mpc.data import episode_lengths, load_dataset

    seed, _ = load_dataset(run_dir / "data" / "train")
    speeds = [load_dataset(p)[0] for p in sorted((run_dir / "data" / "online").iterdir())]
    counted = sum(int((d["next", "observation"][:, 2].abs() > 6).sum()) for d in [seed, *speeds])
    assert cost["violating_steps"] == counted and sum(int(episode_lengths(d).sum()) for d in speeds) == 400
