"""The RSSM ensemble: one world model to every user, each member its own RSSM; confidence and its uses."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from rssm_mpc import RSSM, CEMPlanner, ELBOLoss, ImaginationEnv, RSSMEnsemble, keys
from rssm_mpc.diagnostics import (
    calibrate_confidence,
    diagnose_compound_error,
    error_bounds,
    forecast,
    forecast_coverage,
    lipschitz_horizon,
    spearman,
    spearman_interval,
)
from rssm_mpc.models import load_checkpoint, save_checkpoint
from rssm_mpc.planners import imagined_return
from rssm_mpc.planners.objective import Uncertainty

OBS, ACT = 3, 1
SIZES = dict(det_size=16, hidden_size=16, num_categoricals=3, num_classes=4)
SIGNALS = ("disagreement", "mutual_information", "prior_entropy")


def ensemble(members=3, seed=0, **kw):
    torch.manual_seed(seed)
    return RSSMEnsemble(OBS, ACT, members=members, **SIZES, **kw).eval()


def episodes(count=3, steps=40, seed=1):
    g = torch.Generator().manual_seed(seed)
    return [
        TensorDict(
            {keys.OBSERVATION: torch.randn(steps, OBS, generator=g), keys.ACTION: torch.rand(steps, ACT, generator=g)},
            [steps],
        )
        for _ in range(count)
    ]


@pytest.mark.parametrize("members", [1, 3])
def test_shapes_and_confidence_entries(members):
    model = ensemble(members)
    assert model.det_size == members * 16 and model.stoch_size == members * 12
    assert model.num_categoricals == members * 3
    h, s = model.initial_state(2)
    latent = model.posterior(h, torch.randn(2, OBS))
    assert latent.sample.shape == (2, members * 12) and latent.probs.shape == (2, members * 3, 4)
    with torch.no_grad():
        out = model.imagine(h[:, None], s[:, None], torch.rand(2, 7, 5, ACT), confidence=True)
    assert out["reward_preds"].shape == (2, 7, 5, 1)
    assert out["det_states"].shape == (2, 7, 5, members * 16)
    assert out["obs_preds"].shape == (2, 7, 5, OBS)
    for name in SIGNALS:
        assert out[name].shape == (2, 7, 5, 1) and bool(torch.isfinite(out[name]).all())
    if members == 1:  # one member neither disagrees with itself nor carries mutual information
        assert float(out["disagreement"].abs().max()) == 0.0 and float(out["mutual_information"].max()) < 1e-5
    # The env writes every signal of every imagined step.
    env = ImaginationEnv(model, Bounded(-1.0, 1.0, (ACT,)))
    start = TensorDict({keys.DET_STATE: h, keys.STOCH_STATE: s}, [2])
    with torch.no_grad():
        rollout = env.imagine(start[:, None].expand(2, 7), torch.rand(2, 7, 5, ACT), confidence=True)
    assert set(SIGNALS) <= set(rollout[keys.NEXT].keys())
    assert rollout[keys.NEXT, "disagreement"].shape == (2, 7, 5, 1)


def test_one_member_reproduces_the_single_rssm():
    torch.manual_seed(0)
    single = RSSM(OBS, ACT, **SIZES).eval()
    model = ensemble(1)
    weights = zip(single.state_dict().values(), model.members_list[0].state_dict().values())
    assert all(torch.equal(a, b) for a, b in weights)
    h, s = single.initial_state(4)
    actions = torch.rand(4, 6, 5, ACT)
    with torch.no_grad():
        torch.manual_seed(1)
        expected = single.imagine(h[:, None], s[:, None], actions)
        torch.manual_seed(1)
        got = model.imagine(h[:, None], s[:, None], actions)
    for key in expected:
        assert torch.equal(expected[key], got[key]), key
    batch = episodes(2, 12)
    td = torch.stack(batch)
    td.set((keys.NEXT, keys.REWARD), torch.randn(2, 12, 1))
    torch.manual_seed(2)
    a = ELBOLoss(single)(td)
    torch.manual_seed(2)
    b = ELBOLoss(model)(td)
    for key in a.keys():
        assert torch.allclose(a[key], b[key]), key


@pytest.mark.parametrize("grad", [False, True])
def test_ensemble_equals_a_loop_over_its_members(grad):
    """Every member imagines what it would alone (same draws), on the fused kernel or the generic rollout."""
    model = ensemble(3)
    h, s = model.initial_state(2)
    h = torch.randn_like(h).tanh()
    actions = torch.rand(2, 9, 5, ACT)
    with torch.set_grad_enabled(grad):
        torch.manual_seed(3)
        got = model.imagine(h[:, None], s[:, None], actions)
        torch.manual_seed(3)
        loop = [
            m.imagine(hm[:, None], sm[:, None], actions)
            for m, hm, sm in zip(model.members_list, model.split_det(h), model.split_stoch(s))
        ]
    assert torch.allclose(got["reward_preds"], torch.stack([o["reward_preds"] for o in loop]).mean(0), atol=1e-5)
    assert torch.allclose(got["det_states"], torch.cat([o["det_states"] for o in loop], -1), atol=1e-5)
    assert torch.equal(got["stoch_states"], torch.cat([o["stoch_states"] for o in loop], -1))
    assert torch.allclose(got["obs_preds"], torch.stack([o["obs_preds"] for o in loop]).mean(0), atol=1e-5)


def test_trajectory_sampling_gives_each_candidate_one_members_prediction():
    model = ensemble(3)
    h, s = model.initial_state(2)
    h = torch.randn_like(h).tanh()
    actions = torch.rand(2, 7, 4, ACT)
    with torch.no_grad():
        per_member = [
            m.imagine(hm[:, None], sm[:, None], actions, sample=False)["reward_preds"]
            for m, hm, sm in zip(model.members_list, model.split_det(h), model.split_stoch(s))
        ]
        model.set_propagation("ts_inf")
        split = model.imagine(h[:, None], s[:, None], actions, sample=False, states=False)["reward_preds"]
        with_states = model.imagine(h[:, None], s[:, None], actions, sample=False)["reward_preds"]
    for n in range(7):
        assert torch.allclose(split[:, n], per_member[n % 3][:, n], atol=1e-5)
        assert torch.allclose(with_states[:, n], per_member[n % 3][:, n], atol=1e-5)
    model.set_propagation("ts1")
    with torch.no_grad():
        ts1 = model.imagine(h[:, None], s[:, None], actions, sample=False)["reward_preds"]
    stacked = torch.stack(per_member)  # every step's reward is one member's
    assert bool(((stacked - ts1).abs() < 1e-5).any(0).all())
    with pytest.raises(ValueError, match="propagation must be one of all, ts_inf, ts1"):
        model.set_propagation("ts2")


@pytest.mark.parametrize("start", ["shared", "per candidate", "unbatched"])
@pytest.mark.parametrize("termination", [False, True])
def test_stacked_trajectory_sampling_equals_the_members_one_by_one(start, termination):
    """ts_inf without states in one loop over the members' stacked weights: draw for draw the samples, and to
    float rounding the rewards (and termination logits), of one member's fused kernel after the other; it
    falls back to them where it cannot run (candidates not a multiple of the members)."""
    model = ensemble(3, termination=termination)
    model.set_propagation("ts_inf")
    lead = {"shared": (2, 1), "per candidate": (2, 6), "unbatched": (1,)}[start]
    h = torch.randn(*lead, model.det_size).tanh()
    with torch.no_grad():
        s = model.prior(h).sample
    actions = torch.rand(2, 6, 5, ACT) if len(lead) == 2 else torch.rand(6, 5, ACT)
    outs = []
    for stacked in (True, False):
        model.fast_ts_inf = stacked
        torch.manual_seed(7)
        with torch.no_grad():
            outs.append(model.imagine(h, s, actions, sample=True, states=False))
    assert model.__dict__["_stacked"]._cache is not None  # the stacked loop ran
    assert set(outs[0]) == set(outs[1]) == ({"reward_preds", "termination_logits"} if termination else {"reward_preds"})
    for key in outs[0]:
        assert outs[0][key].shape == outs[1][key].shape == (*actions.shape[:-1], 1)
        assert torch.allclose(outs[0][key], outs[1][key], atol=1e-5), key
    if start == "per candidate":
        h, s = h[:, :5], s[:, :5]
    model.fast_ts_inf = True
    with torch.no_grad():
        uneven = model.imagine(h, s, actions[..., :5, :, :], sample=False, states=False)["reward_preds"]
        model.fast_ts_inf = False
        expected = model.imagine(h, s, actions[..., :5, :, :], sample=False, states=False)["reward_preds"]
    assert torch.allclose(uneven, expected, atol=1e-6)
    assert "_stacked" not in __import__("pickle").loads(__import__("pickle").dumps(model)).__dict__


def test_fast_path_switches_reach_every_member_and_the_former_names_still_work():
    model = ensemble(3)
    assert model.fast_imagine and model.fast_filter and model.fast_ts_inf and model.stacked_ts_inf
    model.fast_path.enabled = False  # the former name of fast_imagine
    assert not model.fast_imagine and not any(m.fast_imagine for m in model.members_list)
    model.fast_imagine = True
    assert model.fast_path.enabled and all(m.fast_imagine for m in model.members_list)
    model.fast_filter = False
    assert not any(m.fast_filter for m in model.members_list)
    model.stacked_ts_inf = False  # the former name of fast_ts_inf
    assert model.fast_ts_inf is False


def test_bad_settings_are_clear_errors():
    with pytest.raises(ValueError, match="members must be a positive integer, got 0"):
        RSSMEnsemble(OBS, ACT, members=0)
    spec = Bounded(-1.0, 1.0, (ACT,))
    single = ImaginationEnv(RSSM(OBS, ACT, **SIZES), spec)
    with pytest.raises(ValueError, match="'disagreement' signal, which this env's imagination does not give"):
        CEMPlanner(single, 3, optim_steps=1, num_candidates=10, uncertainty={"penalty": 1.0})
    with pytest.raises(ValueError, match="unknown setting"):
        CEMPlanner(single, 3, optim_steps=1, num_candidates=10, uncertainty={"lambda": 1.0})
    with pytest.raises(ValueError, match="no calibrated 'prior_entropy' threshold"):
        CEMPlanner(single, 3, optim_steps=1, num_candidates=10,
                   uncertainty={"signal": "prior_entropy", "halt_threshold": "calibrated"})  # fmt: skip
    with pytest.raises(ValueError, match="propagation applies to an ensemble"):
        CEMPlanner(single, 3, optim_steps=1, num_candidates=10, uncertainty={"propagation": "ts_inf"})


def test_thresholds_round_trip_through_checkpoints(tmp_path):
    model = ensemble(3)
    thresholds = calibrate_confidence(model, episodes(), quantile=0.9)
    assert set(thresholds) == {*SIGNALS, "one_step_error"} and model.calibration == thresholds
    save_checkpoint(tmp_path / "m.pt", model)
    loaded, _ = load_checkpoint(tmp_path / "m.pt")
    assert type(loaded) is RSSMEnsemble and loaded.calibration == thresholds
    # Calibrated thresholds flag the imagined steps beyond them.
    env = ImaginationEnv(loaded, Bounded(-1.0, 1.0, (ACT,)))
    h, s = loaded.initial_state(1)
    with torch.no_grad():
        out = env.imagine(TensorDict({keys.DET_STATE: h, keys.STOCH_STATE: s}, [1]), torch.rand(1, 4, ACT),
                          confidence=True)  # fmt: skip
    flags = out[keys.NEXT, keys.CONFIDENT]
    within = torch.stack([out[keys.NEXT, n] <= thresholds[n] for n in SIGNALS]).all(0)
    assert torch.equal(flags, within)


def _toy_rollout(rewards, signal):
    rewards = torch.tensor(rewards, dtype=torch.float32)[..., None]
    signal = torch.tensor(signal, dtype=torch.float32)[..., None]
    return TensorDict({keys.NEXT: {keys.REWARD: rewards, "disagreement": signal}}, rewards.shape[:2])


def test_penalty_and_halt_change_the_ranking_as_documented():
    # Candidate 0 earns more but the members disagree about it; candidate 1 is sure.
    rollout = _toy_rollout([[1.0, 1.0, 1.0], [0.8, 0.8, 0.8]], [[0.5, 0.5, 0.5], [0.0, 0.0, 0.0]])
    plain = imagined_return(rollout, 1.0)
    assert plain.argmax() == 0
    penalised = imagined_return(rollout, 1.0, uncertainty=Uncertainty(penalty=1.0))
    assert torch.allclose(penalised, torch.tensor([3.0 - 1.5, 2.4]))
    assert penalised.argmax() == 1
    # A bonus (negative penalty) prefers the unsure candidate even more.
    assert imagined_return(rollout, 1.0, uncertainty=Uncertainty(penalty=-1.0)).argmax() == 0
    # MOReL halt: candidate 0 crosses 0.4 at its first step and earns the halt reward from there on.
    halted = imagined_return(rollout, 1.0, uncertainty=Uncertainty(halt_threshold=0.4, halt_reward=-5.0),
                             halt_threshold=0.4)  # fmt: skip
    assert torch.allclose(halted, torch.tensor([-15.0, 2.4]))
    # Halting mid-way: the steps before the crossing keep their rewards.
    later = _toy_rollout([[1.0, 1.0, 1.0]], [[0.0, 0.9, 0.0]])
    assert float(imagined_return(later, 1.0, uncertainty=Uncertainty(halt_threshold=0.4, halt_reward=-5.0),
                                 halt_threshold=0.4)) == pytest.approx(1.0 - 10.0)  # fmt: skip


def test_zero_penalty_reproduces_the_plain_planner_draw_for_draw():
    model = ensemble(3)
    env = ImaginationEnv(model, Bounded(-2.0, 2.0, (ACT,)))
    h, s = model.initial_state(2)
    td = TensorDict({keys.DET_STATE: torch.randn_like(h).tanh(), keys.STOCH_STATE: s}, [2])
    actions = []
    for uncertainty in (None, {"penalty": 0.0}):
        planner = CEMPlanner(env, 4, optim_steps=2, num_candidates=30, uncertainty=uncertainty)
        torch.manual_seed(5)
        with torch.no_grad():
            actions.append(planner(td.clone())[keys.ACTION])
    assert torch.equal(actions[0], actions[1])
    planner = CEMPlanner(env, 4, optim_steps=2, num_candidates=30, uncertainty={"penalty": 50.0})
    torch.manual_seed(5)
    with torch.no_grad():
        penalised = planner(td.clone())[keys.ACTION]
    assert not torch.equal(penalised, actions[0])
    assert bool((penalised.abs() <= 2.0).all())


def test_diagnostic_reports_error_against_each_signal_and_the_reference_curves():
    model = ensemble(3)
    profile = diagnose_compound_error(model, episodes(), max_horizon=4, warmup=2, stride=3)
    for name in SIGNALS:
        entry = profile["confidence"][name]
        assert set(entry["spearman"]) == {1, 2, 3, 4}
        assert len(entry["binned"]["signal"]) == len(entry["binned"]["error"]) == 10
    eps1, growth = profile["single_step_rmse"], profile["growth_rate"]
    curves = profile["reference_curves"]
    assert curves["independent"][4] == pytest.approx(2 * eps1)
    assert curves["lipschitz"][3] == pytest.approx(eps1 * (1 + growth + growth**2))


def test_reference_bounds_answer_exercise_44_3_1():
    # growth 1.25 per step, one-step RMSE 0.04: eps_6 <= 0.04 (1.25^6 - 1) / 0.25
    bound = error_bounds(0.04, 1.25, [6])["lipschitz"][6]
    assert bound == pytest.approx(0.04 * (1.25**6 - 1) / 0.25) and bound == pytest.approx(0.45035, abs=1e-4)
    # eps_2 = 0.04 * 2.25 = 0.09 <= 0.12 < eps_3 = 0.04 * 3.8125 = 0.1525: two steps are trusted.
    assert lipschitz_horizon(0.04, 1.25) == 2
    # Contracting dynamics saturate at eps_1 / (1 - L): 1 / (1 - 0.5) = 2 < 3, so the bound never crosses.
    assert lipschitz_horizon(0.04, 0.5, limit=50) == 50
    assert error_bounds(1.0, 0.5, [60])["lipschitz"][60] == pytest.approx(2.0)
    assert error_bounds(0.1, 1.0, [5])["lipschitz"][5] == pytest.approx(0.5)
    assert error_bounds(0.1, 1.0, [9])["independent"][9] == pytest.approx(0.3)


def test_spearman_matches_the_definition():
    x = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0])
    assert spearman(x, x**3) == pytest.approx(1.0)
    assert spearman(x, -x) == pytest.approx(-1.0)
    assert spearman(torch.tensor([1.0, 1.0, 2.0, 3.0]), torch.tensor([1.0, 2.0, 3.0, 4.0])) == pytest.approx(
        0.9486833, abs=1e-6
    )
    assert math.isnan(spearman(x[:2], x[:2]))


def test_spearman_interval_is_a_bootstrap_of_the_groups():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(60, generator=g)
    y = x + torch.randn(60, generator=g)
    groups = torch.arange(60) // 10  # six "episodes" of ten predictions
    torch.manual_seed(7)
    before = torch.rand(1)
    low, high = spearman_interval(x, y, groups, level=0.8, draws=50, seed=3)
    torch.manual_seed(7)
    assert torch.equal(torch.rand(1), before)  # its own generator: the caller's stream is untouched
    # The same bootstrap by hand: resample the six groups, every pair of a drawn group in.
    picks = torch.Generator().manual_seed(3)
    values = []
    for _ in range(50):
        drawn = torch.randint(6, (6,), generator=picks)
        index = torch.cat([torch.arange(10 * int(d), 10 * int(d) + 10) for d in drawn])
        values.append(spearman(x[index], y[index]))
    expected = torch.quantile(torch.tensor(values, dtype=torch.float64), torch.tensor([0.1, 0.9], dtype=torch.float64))
    assert (low, high) == pytest.approx((float(expected[0]), float(expected[1])), abs=1e-12)
    assert low < spearman(x, y) < high
    assert spearman_interval(x, x**3, groups) == (pytest.approx(1.0), pytest.approx(1.0))  # every draw ranks alike
    # Groups that rank opposite ways give a wide interval around a weak pooled ranking.
    opposite = torch.where(groups % 2 == 0, x, -x) + 10 * groups
    low, high = spearman_interval(x + 10 * groups, opposite, groups)
    assert low < spearman(x + 10 * groups, opposite) < high
    assert all(math.isnan(v) for v in spearman_interval(x, y, torch.zeros(60)))
    with pytest.raises(ValueError, match="need 0 < level < 1 and draws >= 2"):
        spearman_interval(x, y, groups, level=1.5)


def test_forecast_quantiles_and_coverage():
    model = ensemble(3)
    episode = episodes(1, 30)[0]
    obs, act = episode[keys.OBSERVATION], episode[keys.ACTION]
    result = forecast(model, obs[:10], act[:9], act[9:17], samples=8)
    assert result["rollouts"] == 24 and result["mean"].shape == (8, OBS) and result["quantiles"].shape == (5, 8, OBS)
    q = result["quantiles"]
    assert bool((q[1:] >= q[:-1] - 1e-6).all())  # quantiles are ordered
    assert torch.allclose(result["mean"], result["particles"].mean(0))
    coverage = forecast_coverage(model, episodes(), horizon=3, warmup=2, stride=4, samples=4)
    for level in (0.5, 0.9):
        assert set(coverage["coverage"][level]) == {1, 2, 3}
        assert all(0.0 <= v <= 1.0 for v in coverage["coverage"][level].values())
    assert all(coverage["width"][0.9][k] >= coverage["width"][0.5][k] for k in (1, 2, 3))


@pytest.mark.parametrize("latent_draws", ["posterior", "prior"])
def test_forecast_latent_draws_sample_one_latent_and_take_the_others_mode(latent_draws):
    from rssm_mpc.diagnostics import calibrate_forecast

    model = ensemble(2)
    episode = episodes(1, 30)[0]
    obs, act = episode[keys.OBSERVATION], episode[keys.ACTION]
    torch.manual_seed(4)
    result = forecast(model, obs[:10], act[:9], act[9:14], samples=3, latent_draws=latent_draws)
    # By hand: each member filters the history (posterior sampled or its mode), then imagines (prior likewise).
    torch.manual_seed(4)
    history = torch.cat([obs[:10], obs[9:10].expand(5, -1)])
    sequence = act[:14]
    expected = []
    for member in model.members():
        post = member.observe(history.expand(3, *history.shape), sequence.expand(3, *sequence.shape),
                              sample=latent_draws == "posterior")  # fmt: skip
        h, s = post["det_states"][:, 9], post["stoch_states"][:, 9]
        out = member.imagine(h, s, act[9:14].expand(3, 5, -1), sample=latent_draws == "prior")
        expected.append(out["obs_preds"])
    torch.testing.assert_close(result["particles"], torch.cat(expected))
    assert float(result["variance"].max()) > 0  # the sampled latent still spreads the draws
    if latent_draws == "posterior":  # a draw's filtered state carried forward by the prior's mode: one rollout
        again = forecast(model, obs[:10], act[:9], act[9:14], samples=1, latent_draws="posterior")
        assert again["particles"].shape == (2, 5, OBS)
    data = episodes(2, 30)
    settings = dict(horizon=3, warmup=2, stride=4, samples=4)
    fitted = calibrate_forecast(model, data, latent_draws=latent_draws, analogs=0, **settings)
    assert fitted["latent_draws"] == latent_draws
    assert forecast_coverage(model, data, calibration=fitted, latent_draws=latent_draws, **settings)["calibrated"]
    with pytest.raises(ValueError, match=f"fitted with latent_draws='{latent_draws}', not 'both'"):
        forecast_coverage(model, data, calibration=fitted, **settings)
    with pytest.raises(ValueError, match="fitted with latent_draws='both'"):  # a fit without the key drew both
        forecast(model, obs[:10], act[:9], act[9:12], samples=4, latent_draws=latent_draws,
                 calibration={k: v for k, v in fitted.items() if k != "latent_draws"})  # fmt: skip
    with pytest.raises(ValueError, match="latent_draws must be one of both, posterior, prior, got 'mode'"):
        forecast_coverage(model, data, latent_draws="mode", **settings)


def test_calibrated_forecast_intervals_hold_the_truth_at_their_rate_on_the_points_fitted():
    import math

    from rssm_mpc.diagnostics import calibrate_forecast

    model = ensemble(3)
    data = episodes(4, 30)
    settings = dict(horizon=3, warmup=2, stride=2, samples=4)
    torch.manual_seed(0)
    fitted = calibrate_forecast(model, data, **settings)
    n = fitted["starts"]
    assert n == 4 * 13 and len(fitted["factors"]) == 2 and len(fitted["factors"][0]) == 3
    factors = torch.tensor(fitted["factors"])
    assert bool((factors[1] >= factors[0]).all())  # the 90% interval is the wider
    # Each factor is the ceil((n + 1) c)-th smallest normalised residual of the same rollouts.
    from rssm_mpc.diagnostics.forecast import _spread, _start_points

    torch.manual_seed(0)
    scores = []
    for particles, truth, *_ in _start_points(model, data, 3, 2, 2, 4):
        mean, std = _spread(particles)
        scores.append((truth - mean).abs() / std)
    scores = torch.cat(scores).sort(0).values
    for i, level in enumerate((0.5, 0.9)):
        assert torch.allclose(factors[i], scores[math.ceil((n + 1) * level) - 1])
    torch.manual_seed(0)  # the same rollouts: split conformal's guarantee holds exactly on the fitted points
    coverage = forecast_coverage(model, data, calibration=fitted, **settings)
    assert coverage["calibrated"]
    for level in (0.5, 0.9):
        ceiling = math.ceil((n + 1) * level) / n
        assert all(level <= v <= ceiling + 1e-6 for v in coverage["coverage"][level].values())
    # forecast() draws the calibrated mean +- factor * std.
    episode = data[0]
    obs, act = episode[keys.OBSERVATION], episode[keys.ACTION]
    result = forecast(model, obs[:10], act[:9], act[9:12], samples=4, calibration=fitted)
    std = result["particles"].std(0, unbiased=False).clamp_min(1e-6)
    low, high = result["intervals"][0.9]
    assert result["calibrated"] and torch.allclose(high - result["mean"], factors[1] * std, atol=1e-5)
    assert torch.allclose(result["mean"] - low, factors[1] * std, atol=1e-5)
    with pytest.raises(ValueError, match="fitted for 3 steps"):
        forecast(model, obs[:10], act[:9], act[9:14], samples=4, calibration=fitted)
    with pytest.raises(ValueError, match="level 0.8 was not fitted"):
        forecast(model, obs[:10], act[:9], act[9:12], samples=4, calibration=fitted, levels=(0.8,))


def test_a_constraint_ranks_feasible_candidates_first_and_counts_violations():
    from rssm_mpc.evaluation import episode_violations
    from rssm_mpc.planners.objective import Constraint

    limit = Constraint(index=2, limit=6.0)
    returns = torch.tensor([[10.0, 5.0, -3.0, 8.0]])
    cost = torch.tensor([[0.5, 0.0, 0.0, 2.0]])  # candidates 1 and 2 stay within the limit
    score = limit.ranked(returns, cost)
    assert score.argsort(-1, descending=True).tolist() == [[1, 2, 0, 3]]  # feasible by return, then by cost
    assert torch.equal(Constraint(index=2, limit=6.0, mode="penalty", weight=2.0).ranked(returns, cost),
                       returns - 2.0 * cost)  # fmt: skip
    obs = torch.tensor([[[0.0, 0.0, 5.0], [0.0, 0.0, -6.5], [0.0, 0.0, 7.0]]])
    assert torch.allclose(limit.excess(obs), torch.tensor([[0.0, 0.5, 1.0]]))
    rollout = TensorDict({keys.NEXT: {keys.OBSERVATION: obs, keys.DONE: torch.tensor([[[False], [True], [False]]])}},
                         [1, 3])  # fmt: skip
    assert episode_violations(rollout, limit).tolist() == [1]  # the step after the episode's end is not counted
    for bad, message in (({"index": -1, "limit": 6.0}, "constraint.index"), ({"index": 2, "limit": 0}, "limit"),
                         ({"index": 2, "limit": 1.0, "mode": "soft"}, "feasibility or penalty")):  # fmt: skip
        with pytest.raises(ValueError, match=message):
            Constraint.of(bad)
    assert Constraint.of({"index": None, "limit": None}) is None


def test_forecast_ranking_is_the_spearman_of_spread_against_the_mean_error():
    from rssm_mpc.diagnostics import spread_skill_reference
    from rssm_mpc.diagnostics.forecast import _start_points

    model, data = ensemble(3), episodes()
    settings = dict(horizon=3, warmup=2, stride=4, samples=4)
    torch.manual_seed(5)
    coverage = forecast_coverage(model, data, **settings)
    torch.manual_seed(5)
    spread, error, reference, between, within, episode = [], [], [], [], [], []
    picks = torch.Generator().manual_seed(0)
    for particles, truth, *_ in _start_points(model, data, settings["horizon"], 2, 4, 4):
        z, y = model.normalize_observation(particles), model.normalize_observation(truth)
        spread.append(z.std(0, unbiased=False).pow(2).mean(-1).sqrt())
        error.append((z.mean(0) - y).pow(2).mean(-1).sqrt())
        reference.append(torch.stack(spread_skill_reference(z, picks)))
        # Rollouts 4e .. 4e + 3 are member e's: the spread of the members' means, and their mean own spread.
        means = torch.stack([z[4 * e : 4 * e + 4].mean(0) for e in range(3)])
        between.append(means.std(0, unbiased=False).pow(2).mean(-1).sqrt())
        own = torch.stack([z[4 * e : 4 * e + 4].std(0, unbiased=False).pow(2) for e in range(3)])
        within.append(own.mean(0).mean(-1).sqrt())
        episode.append(torch.full(truth.shape[:1], len(episode)))
    spread, error, reference = torch.cat(spread), torch.cat(error), torch.cat(reference, 1)
    between, within, episode = torch.cat(between), torch.cat(within), torch.cat(episode)
    torch.manual_seed(5)
    points = forecast_coverage(model, data, points=True, **settings)["points"]  # each start point's own values
    for name, values in (("spread", spread), ("error", error), ("episode", episode)):
        torch.testing.assert_close(points[name], values, rtol=1e-5, atol=1e-7)
    assert "points" not in coverage
    # The law of total variance: the two parts' squares add up to the whole spread's.
    torch.testing.assert_close(between.pow(2) + within.pow(2), spread.pow(2), rtol=1e-4, atol=1e-8)
    assert set(coverage["ranking"]) == {1, 2, 3}
    for k in (1, 2, 3):
        assert coverage["ranking"][k] == pytest.approx(spearman(spread[:, k - 1], error[:, k - 1]), abs=1e-9)
        assert coverage["spread"][k] == pytest.approx(float(spread[:, k - 1].median()), rel=1e-5)
        for name, values in (("error", error), ("spread", spread)):
            deciles = torch.quantile(values[:, k - 1].double(), torch.tensor([0.1, 0.9], dtype=torch.float64))
            assert coverage[f"{name}_range"][k] == pytest.approx(float(deciles[1] / deciles[0]), rel=1e-5)
        expected = spearman(reference[0, :, k - 1], reference[1, :, k - 1])
        assert coverage["ranking_if_calibrated"][k] == pytest.approx(expected, abs=1e-9)
        for name, values in (("between", between), ("within", within)):
            expected = spearman(values[:, k - 1], error[:, k - 1])
            assert coverage[f"ranking_{name}_members"][k] == pytest.approx(expected, abs=1e-6)
        # The intervals resample the episodes: each start point's own episode, in order.
        for name, values in (("", spread), ("_between_members", between), ("_within_members", within)):
            expected = spearman_interval(values[:, k - 1], error[:, k - 1], episode)
            assert coverage[f"ranking{name}_interval"][k] == pytest.approx(expected, abs=1e-6)
    # One rollout has no spread to rank by.
    single = forecast_coverage(ensemble(1), data, **{**settings, "samples": 1})
    assert all(math.isnan(v) for v in single["ranking"].values())
    assert all(math.isnan(v) for v in single["ranking_if_calibrated"].values())
    assert all(math.isnan(v) for v in single["ranking_between_members"].values())
    assert all(math.isnan(v) for v in single["ranking_within_members"].values())
    assert all(math.isnan(low) and math.isnan(high) for low, high in single["ranking_interval"].values())
    # Members without draws of their own have a disagreement and no own spread; one member, the reverse.
    for members, samples, defined in ((3, 1, "between"), (1, 4, "within")):
        parts = forecast_coverage(ensemble(members), data, **{**settings, "samples": samples})
        for name in ("between", "within"):
            values = parts[f"ranking_{name}_members"].values()
            assert all(math.isnan(v) != (name == defined) for v in values), (members, samples, name)


def test_episode_bootstrap_trains_each_member_only_on_its_own_episodes(tmp_path):
    model = ensemble(2, bootstrap="episodes").train()
    counts = model.bootstrap_counts
    assert counts.shape == (2, 4096) and float(counts.mean()) == pytest.approx(1, abs=0.1)
    model.bootstrap_counts.zero_()
    model.bootstrap_counts[0, 0] = 1.0  # member 0 has only episode 0 in its data, member 1 only episode 1
    model.bootstrap_counts[1, 1] = 2.0
    loss = ELBOLoss(model)
    g = torch.Generator().manual_seed(3)
    windows = TensorDict({
        keys.OBSERVATION: torch.randn(2, 6, OBS, generator=g), keys.ACTION: torch.rand(2, 6, ACT, generator=g),
        keys.NEXT: {keys.REWARD: torch.randn(2, 6, 1, generator=g)},
        keys.TRAJ_ID: torch.tensor([[0] * 6, [1] * 6]),
    }, [2, 6])  # fmt: skip

    def grads(batch):
        model.zero_grad()
        torch.manual_seed(0)
        out = loss(batch)
        sum(out[k] for k in (keys.LOSS_OBS, keys.LOSS_REWARD, keys.LOSS_KL)).backward()
        return [[p.grad.clone() for p in m.parameters() if p.grad is not None] for m in model.members()]

    before = grads(windows)
    changed = windows.clone()
    changed[keys.OBSERVATION][1] += 1.0  # episode 1's window only
    after = grads(changed)
    assert all(torch.equal(a, b) for a, b in zip(before[0], after[0]))  # member 0 never saw it
    assert not all(torch.equal(a, b) for a, b in zip(before[1], after[1]))
    model.bootstrap_counts[1, 1] = 0.0  # no episode of the batch in member 1's data: it learns nothing from it
    silent = grads(windows)[1]
    assert silent and all(not bool(g.any()) for g in silent)
    model.bootstrap_counts[1, 1] = 2.0
    model.eval()  # scoring, not training: every member on the whole batch
    assert not all(torch.equal(a, b) for a, b in zip(grads(windows)[0], grads(changed)[0]))
    model.train()
    # The resample is the model's: saved and loaded with it.
    save_checkpoint(tmp_path / "m.pt", model)
    loaded, _ = load_checkpoint(tmp_path / "m.pt")
    assert loaded.bootstrap == "episodes" and torch.equal(loaded.bootstrap_counts, model.bootstrap_counts)
    with pytest.raises(KeyError, match="episode ids"):
        loss(windows.exclude(keys.TRAJ_ID))


def test_a_subset_is_the_ensemble_of_those_members():
    model = ensemble(3, bootstrap="episodes", propagation="ts_inf")
    model.set_normalization(torch.tensor([0.5, -1.0, 2.0]), torch.tensor([2.0, 1.0, 3.0]), 1.0, 4.0)
    model.calibration = {"disagreement": 0.5}
    torch.manual_seed(11)
    expected = torch.rand(3)
    torch.manual_seed(11)
    part = model.subset([2, 0])
    assert torch.equal(torch.rand(3), expected)  # the caller's random stream is untouched
    assert isinstance(part, RSSMEnsemble) and part.ensemble_size == 2 and part.config["members"] == 2
    assert part.propagation == "ts_inf" and part.bootstrap == "episodes" and not part.training
    assert torch.equal(part.bootstrap_counts, model.bootstrap_counts[[2, 0]])
    assert torch.equal(part.obs_scale, model.obs_scale) and float(part.reward_scale) == 4.0
    assert part.calibration == {}  # the whole ensemble's thresholds do not hold for a subset
    h, s = model.initial_state(2)
    h = torch.randn_like(h).tanh()
    hs, ss = model.split_det(h), model.split_stoch(s)
    actions = torch.rand(2, 4, 5, ACT)
    part.set_propagation("all")
    with torch.no_grad():
        torch.manual_seed(3)
        got = part.imagine(torch.cat([hs[2], hs[0]], -1)[:, None], torch.cat([ss[2], ss[0]], -1)[:, None], actions)
        torch.manual_seed(3)
        loop = [model.members_list[i].imagine(hs[i][:, None], ss[i][:, None], actions) for i in (2, 0)]
    assert torch.allclose(got["reward_preds"], torch.stack([o["reward_preds"] for o in loop]).mean(0), atol=1e-5)
    assert torch.allclose(got["det_states"], torch.cat([o["det_states"] for o in loop], -1), atol=1e-5)
    part.members_list[0].encoder[0].weight.data.add_(1.0)  # a copy: the ensemble keeps its weights
    assert not torch.equal(part.members_list[0].encoder[0].weight, model.members_list[2].encoder[0].weight)
    for bad in ([], [0, 0], [3], [-1]):
        with pytest.raises(ValueError, match=r"subset: indices must be distinct members in 0\.\.2"):
            model.subset(bad)


def test_bootstrap_settings():
    assert ensemble(2, bootstrap=True).bootstrap == "windows"  # older checkpoints' spelling
    assert ensemble(2).bootstrap is False and not hasattr(ensemble(2), "bootstrap_counts")
    with pytest.raises(ValueError, match="bootstrap must be one of false, episodes, windows, got 'epsiodes'"):
        ensemble(2, bootstrap="epsiodes")
    with pytest.raises(ValueError, match="bootstrap must be one of"):
        ensemble(2, bootstrap=0)


def test_spread_skill_reference_is_high_only_where_the_spreads_differ():
    from rssm_mpc.diagnostics import spread_skill_reference

    g = torch.Generator().manual_seed(0)
    scales = torch.logspace(-2, 1, 400)[:, None, None]  # 400 starts, spreads over three decades
    varied = torch.randn(32, 400, 2, 3, generator=g) * scales
    equal = torch.randn(32, 400, 2, 3, generator=g)
    for particles, low, high in ((varied, 0.8, 1.0), (equal, -0.15, 0.15)):
        spread, error = spread_skill_reference(particles, torch.Generator().manual_seed(1))
        assert spread.shape == error.shape == (400, 2)
        assert low < spearman(spread[:, 0], error[:, 0]) < high
    # By hand for one start: the held-out rollout is the truth, the others are the forecast.
    three = torch.tensor([[[[0.0, 0.0]]], [[[3.0, 4.0]]], [[[6.0, 8.0]]]])  # R=3, one start, H=1, D=2
    pick = int(torch.randint(3, (1,), generator=torch.Generator().manual_seed(7)))
    others = torch.cat([three[:pick], three[pick + 1 :]])
    spread, error = spread_skill_reference(three, torch.Generator().manual_seed(7))
    assert torch.allclose(error, (others.mean(0) - three[pick]).pow(2).mean(-1).sqrt()[0])
    assert torch.allclose(spread, others.std(0, unbiased=False).pow(2).mean(-1).sqrt()[0])
    with pytest.raises(ValueError, match="at least two rollouts"):
        spread_skill_reference(three[:1])


@torch.no_grad()
def test_filter_residual_ranks_the_errors_from_the_filtered_state_at_each_start():
    from rssm_mpc.diagnostics import filter_residual

    model, data = ensemble(3), episodes()
    settings = dict(horizon=3, warmup=2, stride=4, samples=2, latent_draws="prior")  # the filter's mode
    coverage = forecast_coverage(model, data, points=True, **settings)
    # By hand: each member's filtered mode at the starts, decoded, averaged over the members, against obs[t0].
    by_hand, features = [], []
    for episode in data:
        obs, act = episode[keys.OBSERVATION], episode[keys.ACTION]
        starts = torch.arange(2, obs.shape[0] - 3, 4)
        decoded = []
        for member in model.members():
            post = member.observe(obs[None], act[None], sample=False)
            decoded.append(member.decode(post["det_states"][0, starts], post["stoch_states"][0, starts]))
        z = model.normalize_observation(torch.stack(decoded).mean(0)) - model.normalize_observation(obs[starts])
        by_hand.append(z.pow(2).mean(-1).sqrt())
        features.append(torch.cat([model.normalize_observation(obs[starts]), z], -1))
    by_hand = torch.cat(by_hand)
    points = coverage["points"]
    assert torch.allclose(points["filter_residual"], by_hand, atol=1e-5)
    assert torch.allclose(points["analog_features"], torch.cat(features), atol=1e-5)
    for k in (1, 2, 3):
        assert coverage["ranking_filter_residual"][k] == pytest.approx(spearman(by_hand, points["error"][:, k - 1]))
        low, high = coverage["ranking_filter_residual_interval"][k]
        assert low <= high
    assert coverage["filter_residual"] == pytest.approx(float(by_hand.median()), rel=1e-5)
    # One draw of one model: the residual of its decoded state; a perfect decode has none.
    obs = torch.randn(5, OBS)
    assert torch.allclose(filter_residual(model, obs[None], obs), torch.zeros(5))
    # The diagnostic ranks by it too, in its own normalised units (the modes: deterministic).
    profile = diagnose_compound_error(model, data, max_horizon=3, warmup=2, stride=4, sample=False)
    entry = profile["confidence"]["filter_residual"]
    scale = torch.tensor(profile["normalisation_scale"])
    residuals = []
    for episode in data:
        obs, act = episode[keys.OBSERVATION], episode[keys.ACTION]
        post = model.observe(obs[None], act[None], sample=False)
        starts = torch.arange(2, obs.shape[0] - 3, 4)
        decoded = model.decode(post["det_states"][0, starts], post["stoch_states"][0, starts])
        residuals.append(((decoded - obs[starts]) / scale).pow(2).mean(-1).sqrt())
    assert entry["median"][1] == pytest.approx(float(torch.cat(residuals).median()), rel=1e-5)
    assert set(entry["spearman"]) == {1, 2, 3} and len(entry["binned"]["signal"]) == len(entry["binned"]["error"]) > 0
    # A known-dynamics model has no filter to misread the present: no such entry.
    assert "filter_residual" not in diagnose_compound_error(OracleStub(), data, max_horizon=3, warmup=2)["confidence"]


class OracleStub:
    """The least a diagnostic needs of a non-learned model: the present is observed exactly."""

    learned = False
    device = torch.device("cpu")

    def observe(self, obs, actions, sample=True):
        return {"det_states": obs, "stoch_states": obs[..., :0]}

    def imagine(self, h, s, actions, sample=True):
        return {"obs_preds": h[:, None].expand(-1, actions.shape[1], -1)}

    def decode(self, h, s):
        return h


def test_the_expected_error_fit_recovers_a_known_mix_and_scales_the_forecast():
    from rssm_mpc.diagnostics import calibrate_forecast, expected_error
    from rssm_mpc.diagnostics.forecast import _fit_expected_error

    g = torch.Generator().manual_seed(0)
    residual = torch.rand(400, generator=g) + 0.1
    spread = torch.rand(400, 2, generator=g) + 0.1
    # Step 1: a quarter residual at the medians; step 2: the residual only.
    r_med, s_med = residual.median(), spread.median(0).values
    a1, b1 = 0.25 * 4.0 / r_med**2, 0.75 * 4.0 / s_med[0] ** 2
    error = torch.stack([(a1 * residual**2 + b1 * spread[:, 0] ** 2).sqrt(), 3.0 * residual], 1)
    fit = _fit_expected_error(residual, spread, error)
    assert fit["residual_share"] == pytest.approx([0.25, 1.0])
    assert fit["residual_weight"][0] == pytest.approx(float(a1), rel=1e-6)
    assert fit["spread_weight"][0] == pytest.approx(float(b1), rel=1e-6)
    assert fit["residual_weight"][1] == pytest.approx(9.0, rel=1e-6) and fit["spread_weight"][1] == 0.0
    assert torch.allclose(expected_error({"expected_error": fit}, residual, spread), error, rtol=1e-5)
    with pytest.raises(ValueError, match="no expected-error weights"):
        expected_error({"factors": []}, residual, spread)
    # On a model: fitted with the intervals; forecast() gives it per step, from its own spread and residual.
    model, data = ensemble(3), episodes(4, 30)
    fitted = calibrate_forecast(model, data, horizon=3, warmup=2, stride=2, samples=4, analogs=0)
    assert "analogs" not in fitted
    weights = fitted["expected_error"]
    assert len(weights["residual_weight"]) == len(weights["spread_weight"]) == 3
    assert all(a >= 0 for a in weights["residual_weight"]) and all(b >= 0 for b in weights["spread_weight"])
    obs, act = data[0][keys.OBSERVATION], data[0][keys.ACTION]
    result = forecast(model, obs[:10], act[:9], act[9:12], samples=4, calibration=fitted)
    z = model.normalize_observation(result["particles"])
    assert torch.allclose(result["spread"], z.std(0, unbiased=False).pow(2).mean(-1).sqrt(), atol=1e-6)
    a, b = torch.tensor(weights["residual_weight"]), torch.tensor(weights["spread_weight"])
    by_hand = (a * result["filter_residual"] ** 2 + b * result["spread"] ** 2).sqrt()
    assert torch.allclose(result["expected_error"], by_hand)
    # Its ranking and scale on checked episodes; a fit from before it still gives intervals, without it.
    coverage = forecast_coverage(model, data, horizon=3, warmup=2, stride=2, samples=4, calibration=fitted)
    assert set(coverage["ranking_expected_error"]) == set(coverage["expected_error_ratio"]) == {1, 2, 3}
    old = {key: value for key, value in fitted.items() if key != "expected_error"}
    assert "expected_error" not in forecast(model, obs[:10], act[:9], act[9:12], samples=4, calibration=old)
    assert "ranking_expected_error" not in forecast_coverage(model, data, horizon=3, warmup=2, stride=2, samples=4,
                                                             calibration=old)  # fmt: skip


def test_analogs_are_the_nearest_fitted_points_and_leave_a_points_own_episode_out():
    from rssm_mpc.diagnostics.forecast import _analog_log_error

    g = torch.Generator().manual_seed(1)
    features = torch.randn(40, 4, generator=g, dtype=torch.float64)
    log_error = torch.randn(40, 3, generator=g, dtype=torch.float64)
    episode = torch.arange(40) // 10
    scale = [1.0, 1.0, 0.5, 2.0]
    analogs = {"neighbours": 3, "scale": scale, "features": features.tolist(), "log_error": log_error.tolist(),
               "episode": episode.tolist()}  # fmt: skip
    queries = torch.randn(2, 5, 4, generator=g, dtype=torch.float64)
    got = _analog_log_error(analogs, queries)
    assert got.shape == (2, 5, 3)
    s = torch.tensor(scale, dtype=torch.float64)
    for q, out in zip(queries.reshape(-1, 4), got.reshape(-1, 3)):
        dist = ((features / s - q / s) ** 2).sum(-1).sqrt()
        assert torch.allclose(out, log_error[dist.argsort()[:3]].mean(0))
    own = _analog_log_error(analogs, features, episode)  # each fitted point's analogs from the other episodes
    for i in (0, 17, 39):
        dist = ((features / s - features[i] / s) ** 2).sum(-1).sqrt()
        dist[episode == episode[i]] = float("inf")
        assert torch.allclose(own[i], log_error[dist.argsort()[:3]].mean(0))


def test_the_analogs_find_where_the_model_errs_that_the_spread_does_not_say():
    """Errors that depend on the state only: the residual-and-spread estimate cannot rank them, the analogs
    can (their weight fitted near 1), and the expected error then ranks errors on new points."""
    from rssm_mpc.diagnostics import expected_error, spearman
    from rssm_mpc.diagnostics.forecast import _fit_analogs, _fit_expected_error

    g = torch.Generator().manual_seed(2)

    def points(n):
        state = torch.rand(n, 1, generator=g) * 2 - 1
        misread = torch.randn(n, 1, generator=g) * 0.1
        residual, spread = misread.abs()[:, 0], torch.rand(n, 2, generator=g) + 0.5
        error = torch.exp(2 * state + 0.05 * torch.randn(n, 1, generator=g)).expand(n, 2)
        return residual, spread, error, torch.cat([state, misread], 1)

    residual, spread, error, features = points(600)
    fit = {"expected_error": _fit_expected_error(residual, spread, error)}
    analogs = _fit_analogs(fit, residual, spread, error, features, torch.arange(600) // 100, 10)
    assert analogs["neighbours"] == 10 and len(analogs["features"]) == 600 and len(analogs["weights"]) == 2
    assert all(0.8 < c2 < 1.2 for _, _, c2 in analogs["weights"])
    new = points(300)
    plain = expected_error(fit, *new[:2])
    with_analogs = expected_error({**fit, "analogs": analogs}, *new[:2], new[3])
    assert abs(spearman(plain[:, 0], new[2][:, 0])) < 0.2
    assert spearman(with_analogs[:, 0], new[2][:, 0]) > 0.9
    assert float((new[2] / with_analogs).median()) == pytest.approx(1.0, abs=0.1)  # and its scale holds
    with pytest.raises(ValueError, match="pass the start points' features"):
        expected_error({**fit, "analogs": analogs}, *new[:2])
    with pytest.warns(UserWarning, match="too few for analogs=10"):
        assert _fit_analogs(fit, residual, spread, error, features, torch.zeros(600, dtype=torch.long), 10) is None


def test_forecasts_read_their_analogs():
    from rssm_mpc.diagnostics import analog_features, calibrate_forecast, expected_error, filter_residual

    model, data = ensemble(3), episodes(4, 30)
    fitted = calibrate_forecast(model, data, horizon=3, warmup=2, stride=2, samples=4)
    analogs = fitted["analogs"]
    assert analogs["neighbours"] == 10 and len(analogs["features"]) == fitted["starts"] == 4 * 13
    assert sorted(set(analogs["episode"])) == [0, 1, 2, 3] and len(analogs["weights"]) == 3
    obs, act = data[0][keys.OBSERVATION], data[0][keys.ACTION]
    torch.manual_seed(5)
    result = forecast(model, obs[:10], act[:9], act[9:12], samples=4, calibration=fitted)
    features = result["analog_features"]
    assert features.shape == (2 * OBS,)
    assert torch.allclose(features[:OBS], model.normalize_observation(obs[9]))
    assert float(features[OBS:].pow(2).mean().sqrt()) == pytest.approx(result["filter_residual"], rel=1e-5)
    residual = torch.tensor(result["filter_residual"])
    assert torch.allclose(result["expected_error"], expected_error(fitted, residual, result["spread"], features))
    plain = expected_error({**fitted, "analogs": None}, residual, result["spread"])
    assert not torch.allclose(result["expected_error"], plain)
    # The features by hand: the decoded filtered state's mean against the observation (filter_residual's parts).
    nowcast = torch.randn(6, 2, OBS)
    got = analog_features(model, nowcast, obs[:2])
    z = model.normalize_observation
    assert torch.allclose(got, torch.cat([z(obs[:2]), z(nowcast).mean(0) - z(obs[:2])], -1))
    assert torch.allclose(got[:, OBS:].pow(2).mean(-1).sqrt(), filter_residual(model, nowcast, obs[:2]))
    coverage = forecast_coverage(model, data, horizon=3, warmup=2, stride=2, samples=4, calibration=fitted)
    assert set(coverage["ranking_expected_error"]) == {1, 2, 3}
    with pytest.warns(UserWarning, match="too few for analogs"):
        assert "analogs" not in calibrate_forecast(model, data[:1], horizon=3, warmup=2, stride=2, samples=4)
    for bad in (-1, True, 2.5):
        with pytest.raises(ValueError, match="analogs must be an integer"):
            calibrate_forecast(model, data, horizon=3, analogs=bad)
