"""Every planner of the family on the shared base: the contracts, and what each one's rule promises."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, OneHot
from torchrl.envs import PendulumEnv

from rssm_mpc import RSSM, keys
from rssm_mpc.envs import ImaginationEnv
from rssm_mpc.models import CartPoleOracle
from rssm_mpc.planners import (
    PLAN_KEY,
    CEMGradientPlanner,
    CEMPlanner,
    GradientPlanner,
    ICEMPlanner,
    MPPIPlanner,
    RandomShootingPlanner,
    colored_noise,
    gradient_ascent,
    mppi_weights,
)

SMALL = {
    "cem": (CEMPlanner, dict(optim_steps=2, num_candidates=16, top_k=3)),
    "random_shooting": (RandomShootingPlanner, dict(num_candidates=16)),
    "icem": (ICEMPlanner, dict(optim_steps=3, num_candidates=16, top_k=3)),
    "mppi": (MPPIPlanner, dict(optim_steps=2, num_candidates=16, top_k=4)),
    "gradient": (GradientPlanner, dict(optim_steps=2, num_candidates=3)),
    "cem_gradient": (CEMGradientPlanner, dict(optim_steps=2, num_candidates=8, top_k=2)),
}


def imagination_env():
    model = RSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
    return ImaginationEnv(model, Bounded(-2.0, 2.0, shape=(1,))), model


def start(env, model, batch):
    if model is None:
        return env.reset(env.gen_params(batch_size=[batch]))
    h = torch.randn(batch, model.det_size)
    return TensorDict({keys.DET_STATE: h, keys.STOCH_STATE: model.prior(h).sample.detach()}, [batch])


@pytest.mark.parametrize("beta", [0.5, 1.0, 2.0, 3.0])
def test_colored_noise_has_the_requested_power_law_and_unit_variance(beta):
    torch.manual_seed(0)
    x = colored_noise(beta, 4000, 64).double()
    power = (torch.fft.rfft(x, dim=-1).abs() ** 2).mean(0)[1:]
    freqs = torch.fft.rfftfreq(64)[1:]
    slope = np.polyfit(np.log(freqs.numpy()), np.log(power.numpy()), 1)[0]
    assert abs(slope + beta) <= 0.3
    assert abs(float(x.var()) - 1.0) < 0.05


def test_icem_population_decays_and_kept_elites_are_shifted_into_the_next_step():
    env = PendulumEnv()
    planner = ICEMPlanner(env, planning_horizon=5, optim_steps=4, num_candidates=40, top_k=5, population_decay=1.5)
    assert [planner.population(i) for i in range(4)] == [40, 26, 17, 11]  # max(2K, N / 1.5^i)
    seen = []
    evaluate = planner.evaluate
    planner.evaluate = lambda s, a: seen.append(a.clone()) or evaluate(s, a)
    td = env.reset(env.gen_params(batch_size=[2]))
    with torch.no_grad():
        out = planner(td)
    keep = planner.n_keep
    sizes = [a.shape[1] for a in seen]
    assert sizes == [40 + keep, 26 + keep, 17 + keep, 11 + keep + 1]  # kept elites, and the mean at the last
    plan = out[keys.NEXT, PLAN_KEY]  # [2, 1 + keep, H, 1]: the shifted mean, then the shifted kept elites
    assert plan.shape == (2, 1 + keep, 5, 1)
    nxt = td.clone().set(PLAN_KEY, plan)
    seen.clear()
    with torch.no_grad():
        planner(nxt)
    carried = seen[0][:, 40 : 40 + keep]  # the first iteration's extra candidates: the elites, one step on
    assert torch.allclose(carried[:, :, :-2], plan[:, 1:, 1:-1].clamp(-2, 2))


def test_mppi_weights_never_overflow():
    returns = torch.tensor([[1e6, 1e6 - 1.0, -1e6, float("nan")], [float("-inf")] * 4])
    w = mppi_weights(returns, temperature=0.5)
    assert torch.isfinite(w).all() and torch.allclose(w.sum(-1), torch.ones(2))
    assert w[0, 0] > w[0, 1] > w[0, 2] >= 0 and w[0, 3] == 0 and torch.allclose(w[1], torch.full((4,), 0.25))
    planner = MPPIPlanner(PendulumEnv(), planning_horizon=3, optim_steps=2, num_candidates=8, top_k=4)
    planner.evaluate = lambda s, a: 1e6 * (1 + a.sum((-1, -2)))  # enormous returns
    with torch.no_grad():
        out = planner(PendulumEnv().reset(PendulumEnv().gen_params(batch_size=[2])))
    assert torch.isfinite(out[keys.ACTION]).all()


def test_gradient_ascent_improves_the_imagined_return_and_stays_in_bounds():
    env = PendulumEnv()
    planner = GradientPlanner(env, planning_horizon=5, optim_steps=10, num_candidates=6, lr=0.3)
    td = env.reset(env.gen_params(batch_size=[2]))
    torch.manual_seed(0)
    initial = torch.rand(2, 6, 5, 1) * 4 - 2
    begin = planner.evaluate(planner.start_state(td, 6), initial)
    best, returns, bad = gradient_ascent(planner, planner.start_state(td, 6), initial, 10, 0.3)
    assert bad == 0 and (returns >= begin - 1e-5).all() and (returns > begin + 1e-3).float().mean() > 0.8
    assert (best.abs() <= 2.0).all()


@pytest.mark.parametrize("name", list(SMALL))
def test_a_planner_fed_a_nan_model_returns_the_previous_plans_finite_action_and_flags_it(name):
    env, model = imagination_env()
    with torch.no_grad():
        for p in model.parameters():
            p.fill_(float("nan"))
    cls, kwargs = SMALL[name]
    planner = cls(env, planning_horizon=4, **kwargs)
    td = start(env, model, 2)
    td.set(PLAN_KEY, torch.full((2, *planner._plan_shape), 0.5))
    with pytest.warns(RuntimeWarning, match="no finite imagined return"), torch.no_grad():
        out = planner(td)
    if not planner.warm_start:  # random shooting keeps no plan: the centre of the bounds
        assert torch.equal(out[keys.ACTION], torch.zeros(2, 1)) and planner.fallbacks == 2
        return
    assert torch.equal(out[keys.ACTION], torch.full((2, 1), 0.5)) and planner.fallbacks == 2
    # The next warm start is the previous plan shifted, finite.
    plan = out[keys.NEXT, PLAN_KEY]
    assert plan.shape == (2, *planner._plan_shape) and torch.isfinite(plan).all()
    torch.testing.assert_close(plan[..., :3, :], torch.full_like(plan[..., :3, :], 0.5))
    # At an episode start there is no previous plan: the centre of the bounds.
    fresh = start(env, model, 1)
    with torch.no_grad():
        assert torch.equal(planner(fresh)[keys.ACTION], torch.zeros(1, 1)) and planner.fallbacks == 3


@pytest.mark.parametrize("name", ["cem", "random_shooting", "mppi"])
def test_a_discrete_planner_fed_a_nan_value_falls_back_to_the_previous_plans_choice(name):
    env = ImaginationEnv(CartPoleOracle(), OneHot(2, dtype=torch.int64))
    cls, kwargs = SMALL[name]
    nan_value = lambda td: td.set(keys.VALUE, torch.full((*td.batch_size, 1), float("nan")))  # noqa: E731
    planner = cls(env, planning_horizon=4, value_module=nan_value, **kwargs)
    s = torch.zeros(2, 4)
    td = TensorDict({keys.DET_STATE: s.clone(), keys.STOCH_STATE: s}, [2])
    td.set(PLAN_KEY, torch.tensor([[0.2, 0.8]]).expand(2, 4, 2).clone())
    with pytest.warns(RuntimeWarning), torch.no_grad():
        out = planner(td)
    # CEM warm-starts from the plan (choice 1); random shooting keeps none (the uniform centre: choice 0).
    choice = [[0, 1]] if planner.warm_start else [[1, 0]]
    assert torch.equal(out[keys.ACTION], torch.tensor(choice * 2)) and planner.fallbacks == 2


def constant_policy(value):
    return lambda td: td.set(keys.ACTION, torch.full((*td.batch_size, 1), value))


@pytest.mark.parametrize("name", ["cem", "random_shooting", "icem", "mppi", "cem_gradient"])
def test_a_policy_prior_share_of_zero_draws_what_the_plain_planner_draws(name):
    cls, kwargs = SMALL[name]
    env = PendulumEnv()
    td = env.reset(env.gen_params(batch_size=[2]))
    actions = []
    for extra in ({}, {"policy_module": constant_policy(1.5), "policy_samples": 0}):
        torch.manual_seed(3)
        with torch.no_grad():
            actions.append(cls(env, planning_horizon=4, **kwargs, **extra)(td.clone())[keys.ACTION])
    assert torch.equal(actions[0], actions[1])


def test_the_policy_prior_proposes_its_share_of_the_candidates():
    env = PendulumEnv()
    planner = CEMPlanner(env, 4, 1, 16, 2, policy_module=constant_policy(1.5), policy_samples=3)
    seen = []
    planner.evaluate = lambda s, a: seen.append(a.clone()) or a.sum((-1, -2))
    with torch.no_grad():
        planner(env.reset(env.gen_params(batch_size=[2])))
    assert torch.equal(seen[0][:, -3:], torch.full((2, 3, 4, 1), 1.5))
    assert planner.imagined_steps == 16 * 4 * 1 + 3 * 4
    with pytest.raises(ValueError, match="policy_samples=3 needs a policy_module"):
        CEMPlanner(env, 4, 1, 16, 2, policy_samples=3)


def test_icem_chooses_its_policy_share_where_it_is_left_to_it():
    env = PendulumEnv()
    prior = constant_policy(1.5)
    # 90, 72, 57 candidates, K=9: the full share fits; without a prior there is none.
    assert ICEMPlanner(env, 5, 3, 90, 9, policy_module=prior, policy_samples=None).policy_samples == 32
    assert ICEMPlanner(env, 5, 3, 90, 9, policy_samples=None).policy_samples == 0
    # 16, 12, 10 candidates, K=2: the last iteration keeps K draws of its own.
    small = ICEMPlanner(env, 5, 3, 16, 2, policy_module=prior, policy_samples=None)
    assert small.policy_samples == small.population(2) - 2 == 8
    with torch.no_grad():
        out = small(env.reset(env.gen_params(batch_size=[3])))
    assert out[keys.ACTION].shape == (3, 1) and bool((out[keys.ACTION].abs() <= 2).all())


def test_per_member_policy_proposals_come_from_every_members_actor_on_an_ensemble():
    from rssm_mpc import MemberActorCritics, RSSMEnsemble

    torch.manual_seed(0)
    model = RSSMEnsemble(3, 1, members=3, det_size=8, hidden_size=8, num_categoricals=2, num_classes=3).eval()
    env = ImaginationEnv(model, Bounded(-2.0, 2.0, shape=(1,)))
    acs = MemberActorCritics(3, 8, 6, [-2.0], [2.0], hidden_size=8)
    wanted = torch.tensor([-1.5, 0.5, 1.0])
    with torch.no_grad():  # member e's actor acts wanted[e] wherever it is
        for e, ac in enumerate(acs.members_list):
            ac.actor[-1].weight.zero_()
            ac.actor[-1].bias[0] = torch.atanh(wanted[e] / 2)
    planner = CEMPlanner(env, 4, 1, 16, 2, value_module=acs.value_module(),
                         policy_module=acs.policy_module(deterministic=True), policy_samples=5)  # fmt: skip
    seen = []
    evaluate = planner.evaluate
    planner.evaluate = lambda s, a: seen.append(a.clone()) or evaluate(s, a)
    with torch.no_grad():
        out = planner(start(env, model, 2))
    proposed = seen[0][:, -5:]  # [2, 5, H, 1]: proposal j is member j mod 3's action at every step
    torch.testing.assert_close(proposed, wanted[torch.arange(5) % 3].view(1, 5, 1, 1).expand(2, 5, 4, 1))
    assert torch.isfinite(out[keys.ACTION]).all() and (out[keys.ACTION].abs() <= 2).all()
