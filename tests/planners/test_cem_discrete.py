"""The CEM planner on discrete action specs: one class, chosen from the spec."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, OneHot

from rssm_mpc import RSSM, keys
from rssm_mpc.envs import ImaginationEnv
from rssm_mpc.models import CartPoleOracle
from rssm_mpc.planners import PLAN_KEY, CEMPlanner, MPPIPlanner


def cartpole_env():
    return ImaginationEnv(CartPoleOracle(), OneHot(2, dtype=torch.int64))


def start(batch, theta=0.0, theta_dot=0.0):
    s = torch.zeros(batch, 4)
    s[:, 2], s[:, 3] = theta, theta_dot
    return TensorDict({keys.DET_STATE: s.clone(), keys.STOCH_STATE: s}, [batch])


@pytest.mark.parametrize("batch", [1, 5])
@pytest.mark.parametrize("fast", [True, False])
def test_discrete_actions_are_members_of_the_spec(batch, fast):
    env = cartpole_env()
    planner = CEMPlanner(env, planning_horizon=6, optim_steps=3, num_candidates=32, top_k=4, use_fast_path=fast)
    td = start(batch)
    before = td.clone()
    out = planner(td)
    action = out[keys.ACTION]
    assert action.shape == (batch, 2) and action.dtype == torch.int64
    assert env.action_spec.is_in(action) and (action.sum(-1) == 1).all()
    for key in before.keys(True, True):
        assert torch.equal(out[key], before[key])
    plan = out[keys.NEXT, PLAN_KEY]
    assert plan.shape == (batch, 6, 2) and torch.allclose(plan.sum(-1), torch.ones(batch, 6))
    assert (plan >= planner.min_prob - 1e-6).all()


def test_discrete_planner_avoids_a_predicted_failure():
    """The pole falls right: every 10-step sequence that starts pushing left fails (7% of those that push right
    survive), which the planner can only see through the termination mask."""
    planner = CEMPlanner(cartpole_env(), planning_horizon=10, optim_steps=5, num_candidates=200, top_k=20)
    torch.manual_seed(0)
    action = planner(start(4, theta=0.1, theta_dot=1.2))[keys.ACTION]
    assert (action[:, 1] == 1).all()


def test_discrete_warm_start_shifts_the_plan_and_restarts_with_the_episode():
    planner = CEMPlanner(cartpole_env(), planning_horizon=5, optim_steps=2, num_candidates=16, top_k=4)
    td = start(2)
    previous = torch.tensor([[0.9, 0.1]]).expand(2, 5, 2).clone()
    previous[:, 1] = torch.tensor([0.2, 0.8])
    td.set(PLAN_KEY, previous)
    td.set(keys.STEP_COUNT, torch.tensor([[3], [0]]))
    mean = planner.initial_plan(td)
    assert torch.allclose(mean[0], previous[0])  # continuing episode: the previous plan
    assert torch.allclose(mean[1], torch.full((5, 2), 0.5))  # new episode: uniform
    next_plan = planner(td.clone())[keys.NEXT, PLAN_KEY]
    assert torch.allclose(next_plan[:, -1], torch.full((2, 2), 0.5))  # the new last step starts uniform


def test_categorical_spec_gets_indices():
    model = RSSM(4, 3, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
    env = ImaginationEnv(model, OneHot(3))
    env.action_spec = Categorical(3)
    planner = CEMPlanner(env, planning_horizon=3, optim_steps=2, num_candidates=8, top_k=2, use_fast_path=False)
    assert planner.space.discrete_actions(torch.tensor([2, 0])).tolist() == [2, 0]


def test_settings_of_the_other_action_space_are_clear_errors():
    with pytest.raises(ValueError, match="init_std=0.5 applies to continuous actions"):
        CEMPlanner(cartpole_env(), 5, 2, 16, 4, init_std=0.5)
    with pytest.raises(ValueError, match=r"min_prob must be in \[0, 1/2\)"):
        CEMPlanner(cartpole_env(), 5, 2, 16, 4, min_prob=0.6)
    pendulum = ImaginationEnv(
        RSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8), Bounded(-2.0, 2.0, (1,))
    )
    with pytest.raises(ValueError, match="min_prob=0.1 applies to discrete actions"):
        CEMPlanner(pendulum, 5, 2, 16, 4, min_prob=0.1)


def test_predicted_termination_probabilities_weight_the_rewards():
    """Rewards count with the predicted probability that the episode still runs; the hard flags alone would not tell
    a 40% risk from none."""

    class RiskyEnv(ImaginationEnv):
        def imagine(self, tensordict, actions, states=True):
            shape = (*tensordict.batch_size, actions.shape[len(tensordict.batch_size)])
            logit = torch.full((*shape, 1), -30.0)
            logit[..., 0, :] = torch.logit(torch.tensor(0.4))  # a 40% risk at the first step
            flags = logit > 0
            return TensorDict(
                {
                    keys.NEXT: {
                        keys.REWARD: torch.ones(*shape, 1),
                        keys.TERMINATION_LOGIT: logit,
                        keys.DONE: flags,
                        keys.TERMINATED: flags,
                    }
                },
                batch_size=shape,
            )

    env = RiskyEnv(CartPoleOracle(), OneHot(2, dtype=torch.int64))
    planner = CEMPlanner(env, planning_horizon=3, optim_steps=1, num_candidates=4, top_k=2, gamma=1.0)
    returns = planner.evaluate(start(1).unsqueeze(-1).expand(1, 4), torch.zeros(1, 4, 3, 2, dtype=torch.int64))
    assert torch.allclose(returns, torch.full((1, 4), 1.0 + 0.6 + 0.6), atol=1e-4)


def test_a_planner_that_plans_continuous_actions_only_says_so():
    from rssm_mpc.planners import PlannerBase

    class ContinuousOnly(PlannerBase):
        supports_discrete = False
        imagined_steps = 0

        def plan(self, tensordict):
            raise AssertionError("not reached")

    with pytest.raises(
        ValueError, match="ContinuousOnly plans over continuous actions only; this env's actions are discrete"
    ):
        ContinuousOnly(cartpole_env(), 5)


@pytest.mark.parametrize("batch", [1, 5])
def test_discrete_mppi_gives_members_of_the_spec_and_a_distribution_per_step(batch):
    planner = MPPIPlanner(cartpole_env(), planning_horizon=6, optim_steps=3, num_candidates=32, top_k=4)
    td = start(batch)
    before = td.clone()
    out = planner(td)
    action = out[keys.ACTION]
    assert action.shape == (batch, 2) and cartpole_env().action_spec.is_in(action) and (action.sum(-1) == 1).all()
    for key in before.keys(True, True):
        assert torch.equal(out[key], before[key])
    plan = out[keys.NEXT, PLAN_KEY]
    assert plan.shape == (batch, 6, 2) and torch.allclose(plan.sum(-1), torch.ones(batch, 6))
    assert (plan >= planner.min_prob - 1e-6).all()


def test_discrete_mppi_avoids_a_predicted_failure():
    """As for CEM: only pushing right keeps some 10-step futures alive, seen through the termination mask."""
    planner = MPPIPlanner(cartpole_env(), planning_horizon=10, optim_steps=5, num_candidates=200, top_k=20)
    torch.manual_seed(0)
    action = planner(start(4, theta=0.1, theta_dot=1.2))[keys.ACTION]
    assert (action[:, 1] == 1).all()


def test_discrete_mppi_weights_tied_elites_alike():
    """Every sequence ties (no failure within the horizon): the refit stays near uniform, it does not pick a few."""
    planner = MPPIPlanner(cartpole_env(), planning_horizon=3, optim_steps=1, num_candidates=400, top_k=10)
    torch.manual_seed(0)
    plan = planner(start(1))[keys.NEXT, PLAN_KEY]
    assert (plan[0, :2] - 0.5).abs().max() < 0.1
