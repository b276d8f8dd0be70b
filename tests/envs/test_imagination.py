import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs.utils import check_env_specs

from rssm_mpc import RSSM, keys
from rssm_mpc.envs import ImaginationEnv


def make():
    model = RSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
    return ImaginationEnv(model, Bounded(-2.0, 2.0, shape=(1,))), model


def test_specs_and_batch_unlocked():
    env, model = make()
    assert not env.batch_locked
    check_env_specs(env)
    assert env.observation_spec[keys.DET_STATE].shape == (8,)
    assert env.observation_spec[keys.STOCH_STATE].shape == (6,)


def test_rollout_from_a_given_latent_state_follows_the_model():
    env, model = make()
    env.sample = False
    h0 = torch.randn(4, 8)
    s0 = model.prior(h0, sample=False).sample
    td = env.reset(env.reset().expand(4).clone().update({keys.DET_STATE: h0, keys.STOCH_STATE: s0}))
    assert torch.equal(td[keys.DET_STATE], h0)
    actions = torch.rand(4, 5, 1) * 4 - 2
    from rssm_mpc.planners import ActionSequence

    env_det = ImaginationEnv(model, env.action_spec, sample=False)
    rollout = env_det.rollout(5, ActionSequence(actions), tensordict=td, auto_reset=False)
    assert rollout.shape == (4, 5)
    direct = model.imagine(h0, s0, actions, sample=False, decode=False)
    assert torch.allclose(rollout[keys.NEXT, keys.REWARD], direct["reward_preds"], atol=1e-6)
    assert torch.allclose(rollout[keys.NEXT, keys.DET_STATE], direct["det_states"], atol=1e-6)
    fast = env_det.imagine(td, actions)
    assert torch.allclose(fast[keys.NEXT, keys.REWARD], direct["reward_preds"], atol=1e-6)


def linear_world_model(obs_dim=3, latent=4, action_dim=1):
    """A torchrl WorldModel from plain linear modules, as in torchrl's docstring (not one of ours)."""
    from tensordict.nn import TensorDictModule
    from torchrl.modules import WorldModel

    class Dynamics(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.linear = torch.nn.Linear(latent + action_dim, latent)

        def forward(self, z, a):
            return torch.tanh(self.linear(torch.cat([z, a], -1)))

    encoder = TensorDictModule(torch.nn.Linear(obs_dim, latent), in_keys=["observation"], out_keys=["latent"])
    dynamics = TensorDictModule(Dynamics(), in_keys=["latent", "action"], out_keys=[("next", "latent")])
    reward = TensorDictModule(torch.nn.Linear(latent, 1), in_keys=[("next", "latent")], out_keys=[("next", "reward")])
    return WorldModel(encoder, dynamics, reward)


@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("planner_name", ["cem", "random_shooting"])
def test_every_planner_plans_over_a_torchrl_world_model(batch, planner_name):
    from rssm_mpc.planners import CEMPlanner, RandomShootingPlanner

    world_model = linear_world_model()
    env = ImaginationEnv(world_model, Bounded(-2.0, 2.0, shape=(1,)))
    assert env.observation_spec["latent"].shape == (4,)  # sized by probing the encoder and dynamics
    check_env_specs(env)
    start = world_model.encode(TensorDict({"observation": torch.randn(batch, 3)}, [batch]))
    fast = env.imagine(start.select("latent").unsqueeze(-1).expand(batch, 6), torch.zeros(batch, 6, 5, 1))
    slow = env.rollout(5, tensordict=env.reset(start.select("latent")), auto_reset=False,
                       policy=lambda td: td.set("action", torch.zeros(batch, 1)))  # fmt: skip
    assert torch.allclose(fast[keys.NEXT, keys.REWARD][:, 0], slow[keys.NEXT, keys.REWARD], atol=1e-6)
    if planner_name == "cem":
        planner = CEMPlanner(env, planning_horizon=4, optim_steps=2, num_candidates=16, top_k=3)
    else:
        planner = RandomShootingPlanner(env, planning_horizon=4, num_candidates=16)
    out = planner(start.select("latent"))
    assert out["action"].shape == (batch, 1) and env.action_spec.is_in(out["action"])


def test_our_model_hands_out_a_torchrl_world_model_that_plans_alike():
    from rssm_mpc.planners import CEMPlanner

    model = RSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
    world_model = model.to_torchrl_world_model(sample=False)
    spec = Bounded(-2.0, 2.0, shape=(1,))
    ours, theirs = (
        ImaginationEnv(model, spec, sample=False),
        ImaginationEnv(world_model, spec, latent_spec=ImaginationEnv(model, spec).observation_spec),
    )
    h0 = torch.randn(2, 8)
    td = TensorDict({keys.DET_STATE: h0, keys.STOCH_STATE: model.prior(h0, sample=False).sample}, [2])
    actions = torch.rand(2, 5, 1) * 4 - 2
    with torch.no_grad():
        a, b = ours.imagine(td, actions), theirs.imagine(td, actions)
    assert torch.allclose(a[keys.NEXT, keys.REWARD], b[keys.NEXT, keys.REWARD], atol=1e-5)
    planner = CEMPlanner(theirs, planning_horizon=3, optim_steps=2, num_candidates=8, top_k=2)
    assert spec.is_in(planner(td)["action"])
