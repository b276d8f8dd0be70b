import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import PendulumEnv
from torchrl.envs.utils import step_mdp
from torchrl.modules.planners import CEMPlanner as TorchRLCEMPlanner

from rssm_mpc import RSSM, keys
from rssm_mpc.envs import ImaginationEnv
from rssm_mpc.planners import PLAN_KEY, CEMPlanner


def imagination_env():
    model = RSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
    from torchrl.data import Bounded

    return ImaginationEnv(model, Bounded(-2.0, 2.0, shape=(1,))), model


def start_td(env, model, batch):
    if isinstance(env, ImaginationEnv):
        h, s = model.initial_state(batch)
        s = model.prior(h).sample
        return TensorDict({keys.DET_STATE: torch.randn(batch, model.det_size), keys.STOCH_STATE: s}, [batch])
    return env.reset(env.gen_params(batch_size=[batch]))


ENVS = {"imagination": imagination_env, "model-free PendulumEnv": lambda: (PendulumEnv(), None)}


@pytest.mark.parametrize("env_name", list(ENVS))
@pytest.mark.parametrize("batch", [1, 3, 5])
@pytest.mark.parametrize("fast", [True, False])
def test_action_in_spec_and_no_input_key_changes(env_name, batch, fast):
    env, model = ENVS[env_name]()
    planner = CEMPlanner(env, planning_horizon=4, optim_steps=2, num_candidates=16, top_k=3, use_fast_path=fast)
    td = start_td(env, model, batch)
    before = td.clone()
    out = planner(td)
    action = out[keys.ACTION]
    assert action.shape == (batch, 1)
    assert env.action_spec.is_in(action)
    assert torch.isfinite(action).all()
    for key in before.keys(True, True):
        assert torch.equal(out[key], before[key]), key
    new_keys = set(out.keys(True, True)) - set(before.keys(True, True))
    assert new_keys == {keys.ACTION, (keys.NEXT, PLAN_KEY)}


def test_fast_path_and_rollout_agree_on_returns():
    from torchrl.data import Bounded

    model = RSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
    env = ImaginationEnv(model, Bounded(-2.0, 2.0, shape=(1,)), sample=False)  # deterministic imagination
    value = lambda td: td.set(keys.VALUE, td[keys.DET_STATE].sum(-1, keepdim=True))  # noqa: E731
    fast = CEMPlanner(env, planning_horizon=3, optim_steps=1, num_candidates=6, top_k=2, value_module=value)
    slow = CEMPlanner(
        env, planning_horizon=3, optim_steps=1, num_candidates=6, top_k=2, value_module=value, use_fast_path=False
    )
    assert fast.objective.use_fast_path and not slow.objective.use_fast_path
    start = start_td(env, model, 2).unsqueeze(-1).expand(2, 6)
    actions = torch.rand(2, 6, 3, 1) * 4 - 2
    assert torch.allclose(fast.evaluate(start, actions), slow.evaluate(start, actions), atol=1e-5)


def test_warm_start_shifts_the_plan_and_restarts_with_the_episode():
    env = PendulumEnv()
    planner = CEMPlanner(env, planning_horizon=5, optim_steps=2, num_candidates=32, top_k=4, momentum=0.0)
    td = env.reset(env.gen_params(batch_size=[2]))
    mean_plan = torch.arange(10.0).reshape(2, 5, 1) / 10
    td.set(PLAN_KEY, mean_plan)
    init = planner.initial_plan(td)
    assert torch.equal(init.reshape(2, 5, 1), mean_plan)
    out = planner(td)
    plan = out[keys.NEXT, PLAN_KEY]
    # The stored plan is the refined mean shifted by one step, padded with the action-range centre.
    assert plan.shape == (2, 5, 1) and torch.equal(plan[:, -1], torch.zeros(2, 1))
    nxt = step_mdp(env.step(out))
    assert torch.equal(nxt[PLAN_KEY], plan)
    # An episode start (step_count == 0) drops the previous plan for that element only.
    nxt.set(keys.STEP_COUNT, torch.tensor([[0], [7]]))
    init = planner.initial_plan(nxt)
    assert torch.equal(init[0], torch.zeros(5, 1)) and torch.equal(init[1], plan[1])


def test_top_k_one_gives_finite_actions():
    env = PendulumEnv()
    planner = CEMPlanner(env, planning_horizon=3, optim_steps=3, num_candidates=8, top_k=1)
    out = planner(env.reset(env.gen_params(batch_size=[4])))
    assert torch.isfinite(out[keys.ACTION]).all() and torch.isfinite(out[keys.NEXT, PLAN_KEY]).all()


def test_nan_returns_never_rank():
    env, model = imagination_env()
    planner = CEMPlanner(env, planning_horizon=2, optim_steps=1, num_candidates=8, top_k=1)

    def poisoned(start, actions):
        returns = -actions.abs().sum((-1, -2))
        returns[..., 0] = float("nan")
        returns[..., 1] = float("inf")
        return returns

    planner.evaluate = poisoned
    action, _ = planner.plan(start_td(env, model, 1))
    assert torch.isfinite(action).all()


def test_accepts_torchrl_constructor_arguments():
    env = PendulumEnv()
    args = dict(
        planning_horizon=3,
        optim_steps=2,
        num_candidates=10,
        top_k=2,
        reward_key=("next", "reward"),
        action_key="action",
    )
    ours, theirs = CEMPlanner(env, **args), TorchRLCEMPlanner(env, **args)
    td = env.reset(env.gen_params(batch_size=[2]))
    assert ours(td.clone())["action"].shape == theirs(td.clone())["action"].shape


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(top_k=20, num_candidates=10), "top_k=20 elites cannot exceed num_candidates=10"),
        (dict(planning_horizon=0), "planning_horizon must be a positive integer"),
        (dict(planning_horizon=-2), "planning_horizon must be a positive integer"),
        (dict(optim_steps=0), "optim_steps must be a positive integer"),
        (dict(momentum=1.0), "momentum must be in"),
    ],
)
def test_configuration_errors(kwargs, message):
    args = dict(planning_horizon=3, optim_steps=2, num_candidates=10, top_k=2)
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        CEMPlanner(PendulumEnv(), **args)


def test_planner_as_the_policy_warm_starts_through_its_primer():
    from torchrl.envs import TransformedEnv

    base = PendulumEnv()
    planner = CEMPlanner(base, planning_horizon=4, optim_steps=2, num_candidates=16, top_k=4)
    env = TransformedEnv(base, planner.primer())
    rollout = env.rollout(4, policy=planner)
    assert torch.equal(rollout[PLAN_KEY][1:], rollout[keys.NEXT, PLAN_KEY][:-1])
    assert rollout[PLAN_KEY][1:].abs().sum() > 0


def test_action_sequence_replays_multidimensional_actions():
    from rssm_mpc.planners import ActionSequence

    actions = torch.arange(2 * 3 * 2 * 3.0).reshape(2, 3, 2, 3)  # [batch, H, *action_shape=(2, 3)]
    policy = ActionSequence(actions, action_ndim=2)
    td = TensorDict({}, [2])
    for k in range(3):
        assert torch.equal(policy(td)[keys.ACTION], actions[:, k])
