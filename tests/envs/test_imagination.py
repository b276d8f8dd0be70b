import torch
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
