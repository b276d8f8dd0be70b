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


def test_cartpole_oracle_matches_gymnasium_step_and_termination():
    """Random states (many near the thresholds) and random actions: next state, reward and termination."""
    from rssm_mpc.models import CartPoleOracle

    env = gym.make("CartPole-v1").unwrapped
    oracle = CartPoleOracle()
    rng = np.random.default_rng(0)
    terminations = 0
    for _ in range(400):
        env.reset(seed=0)
        state = rng.uniform([-2.6, -3.0, -0.25, -3.0], [2.6, 3.0, 0.25, 3.0]).astype(np.float32)
        env.state = state.astype(np.float64)
        action = int(rng.integers(2))
        obs, reward, terminated, *_ = env.step(action)
        s = oracle.posterior(None, torch.as_tensor(state, dtype=torch.float64)[None]).sample
        a = torch.nn.functional.one_hot(torch.tensor([action]), 2).double()
        h = oracle.sequence_step(s, s, a)
        assert np.allclose(oracle.decode(h, oracle.prior(h).sample)[0].numpy(), obs, atol=1e-6)
        assert oracle.reward(s, s, a).item() == reward
        assert bool(oracle.termination_logit(s, s, a).item() > 0) == terminated
        terminations += terminated
    assert 50 < terminations < 350  # both outcomes were exercised


def test_cartpole_oracle_imagination_reports_failures():
    from rssm_mpc.models import CartPoleOracle

    oracle = CartPoleOracle()
    s = torch.tensor([[0.0, 0.0, 0.19, 1.0], [0.0, 0.0, 0.0, 0.0]])
    push_right = torch.nn.functional.one_hot(torch.ones(2, 6, dtype=torch.long), 2).float()
    out = oracle.imagine(s, s, push_right)
    assert out["termination_logits"].shape == (2, 6, 1)
    # Pushing right under a pole already falling right ends the episode within the horizon; from rest it does not.
    assert (out["termination_logits"][0] > 0).any() and not (out["termination_logits"][1] > 0).any()
