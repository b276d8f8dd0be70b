import torch
from tensordict import TensorDict

from rssm_mpc import keys
from rssm_mpc.models.value import LatentActorCritic


def test_actor_critic_modules_and_bounds():
    ac = LatentActorCritic(8, 6, [-2.0, 0.0], [2.0, 1.0], hidden_size=16, value_scale=10.0)
    td = TensorDict({keys.DET_STATE: torch.randn(5, 8), keys.STOCH_STATE: torch.randn(5, 6)}, [5])
    ac.value_module()(td)
    assert td[keys.VALUE].shape == (5, 1)
    ac.policy_module()(td)
    action = td[keys.ACTION]
    assert action.shape == (5, 2)
    assert (action[:, 0].abs() <= 2).all() and ((action[:, 1] >= 0) & (action[:, 1] <= 1)).all()
    # The target critic starts equal to the critic and follows it by Polyak averaging.
    h, s = td[keys.DET_STATE], td[keys.STOCH_STATE]
    assert torch.allclose(ac.value(h, s), ac.value(h, s, target=True))
    with torch.no_grad():
        for p in ac.critic.parameters():
            p.add_(1.0)
    before = ac.value(h, s, target=True)
    ac.update_target(0.5)
    assert not torch.allclose(before, ac.value(h, s, target=True))


def test_actor_critic_training_improves_the_imagined_return():
    from rssm_mpc import RSSM
    from rssm_mpc.training.actor_critic import lambda_returns, train_actor_critic

    rewards, values = torch.ones(1, 3), torch.zeros(1, 4)
    assert torch.allclose(lambda_returns(rewards, values, gamma=1.0, lam=1.0), torch.tensor([[3.0, 2.0, 1.0]]))
    torch.manual_seed(0)
    model = RSSM(3, 1, det_size=8, num_categoricals=2, num_classes=2, hidden_size=8)
    ac = LatentActorCritic(8, 4, [-2.0], [2.0], hidden_size=16)
    h = torch.randn(64, 8)
    s = model.prior(h).sample.detach()
    history = train_actor_critic(
        model, ac, h, s, updates=60, horizon=4, batch_size=32, log_every=20, progress=False, actor_lr=3e-3
    )
    assert len(history) == 3
    assert history[-1]["imagined_return"] > history[0]["imagined_return"]
    assert all(p.requires_grad for p in model.parameters()), "the world model is left trainable"
