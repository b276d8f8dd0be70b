import gymnasium as gym
import numpy as np
import torch

from rssm_mpc.models import PendulumOracle


def test_pendulum_oracle_matches_gymnasium_step():
    env = gym.make("Pendulum-v1")
    oracle = PendulumOracle()
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    h, _ = oracle.initial_state(1)
    for _ in range(100):
        action = rng.uniform(-2.5, 2.5, size=(1,)).astype(np.float32)  # beyond the bounds: clipped alike
        s = oracle.posterior(h, torch.as_tensor(obs)[None]).sample
        a = torch.as_tensor(action)[None]
        predicted_reward = oracle.reward(h, s, a)
        h = oracle.sequence_step(h, s, a)
        predicted_obs = oracle.decode(h, oracle.prior(h).sample)
        obs, reward, *_ = env.step(action)
        assert np.allclose(predicted_reward.item(), reward, atol=1e-4)
        assert np.allclose(predicted_obs[0].numpy(), obs, atol=1e-4)


def test_oracle_imagine_has_the_world_model_shapes():
    oracle = PendulumOracle()
    h, s = oracle.initial_state(6)
    out = oracle.imagine(h, s, torch.zeros(6, 4, 1))
    assert out["obs_preds"].shape == (6, 4, 3) and out["reward_preds"].shape == (6, 4, 1)


def test_reward_only_imagination_skips_the_states():
    oracle = PendulumOracle()
    h, s = oracle.initial_state(3)
    actions = torch.rand(3, 4, 1) * 4 - 2
    full, rewards_only = oracle.imagine(h, s, actions), oracle.imagine(h, s, actions, states=False)
    assert set(rewards_only) == {"reward_preds"}
    assert torch.equal(full["reward_preds"], rewards_only["reward_preds"])
