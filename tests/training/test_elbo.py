import torch

from rssm_mpc import RSSM, ELBOLoss, keys
from rssm_mpc.data import make_sequence_buffer
from rssm_mpc.training import balanced_kl, data_statistics, train_world_model


def test_loss_terms_are_finite_scalars(pendulum_episodes):
    model = RSSM(3, 1, det_size=16, num_categoricals=4, num_classes=4, hidden_size=16)
    batch = pendulum_episodes[:100].reshape(2, 50)
    out = ELBOLoss(model)(batch)
    for key in (keys.LOSS_OBS, keys.LOSS_REWARD, keys.LOSS_KL, "kl"):
        assert out[key].shape == () and torch.isfinite(out[key]), key
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    total.backward()
    assert all(p.grad is not None for p in model.parameters())


def test_kl_balance_and_free_bits():
    post = torch.tensor([[0.7, 0.3]]).log().unsqueeze(0)  # [1, C=1, K=2]
    prior = torch.tensor([[0.5, 0.5]]).log().unsqueeze(0)
    loss, kl = balanced_kl(post.exp(), post, prior, balance=0.8, free_nats=0.0)
    expected = (0.7 * (torch.tensor(0.7).log() - torch.tensor(0.5).log()) + 0.3 * (torch.tensor(0.3).log() - torch.tensor(0.5).log()))
    assert torch.allclose(kl, expected.reshape(1)) and torch.allclose(loss, expected)
    # Below the free bits the loss is constant: no gradient.
    prior_param = prior.clone().requires_grad_(True)
    loss, _ = balanced_kl(post.exp(), post, prior_param, free_nats=1.0)
    loss.backward()
    assert torch.allclose(loss, torch.tensor(1.0)) and prior_param.grad.abs().sum() == 0


def test_loss_decreases_on_a_small_dataset(pendulum_episodes):
    model = RSSM(3, 1, det_size=32, num_categoricals=8, num_classes=8, hidden_size=32)
    model.set_normalization(**data_statistics(pendulum_episodes))
    buffer = make_sequence_buffer(pendulum_episodes, batch_size=8, seq_len=20)
    history = train_world_model(ELBOLoss(model), buffer, epochs=6, updates=10, lr=3e-3, progress=False)
    assert len(history) == 6
    assert {"obs_loss", "reward_loss", "kl_loss", "total_loss", "kl", "epoch"} <= set(history[0])
    assert history[-1]["obs_loss"] < 0.5 * history[0]["obs_loss"]
    assert history[-1]["reward_loss"] < history[0]["reward_loss"]
