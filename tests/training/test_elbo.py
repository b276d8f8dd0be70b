import pytest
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
    expected = 0.7 * (torch.tensor(0.7).log() - torch.tensor(0.5).log()) + 0.3 * (
        torch.tensor(0.3).log() - torch.tensor(0.5).log()
    )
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


def test_latent_overshooting_term(pendulum_episodes):
    from rssm_mpc.training.elbo import latent_overshooting

    model = RSSM(3, 1, det_size=16, num_categoricals=4, num_classes=4, hidden_size=16)
    batch = pendulum_episodes[:60].reshape(3, 20)
    out = ELBOLoss(model, overshooting_distance=4, overshooting_weight=0.5)(batch)
    assert keys.LOSS_OVERSHOOT in out.keys() and torch.isfinite(out[keys.LOSS_OVERSHOOT])
    assert keys.LOSS_OVERSHOOT not in ELBOLoss(model)(batch).keys()

    obs, actions = batch[keys.OBSERVATION], batch[keys.ACTION]
    post = model.observe(obs, actions)
    targets = post["posterior_logits"].detach().requires_grad_(True)
    calls = []
    prior = model.prior
    model.prior = lambda h, sample=True: calls.append(h.shape) or prior(h, sample)
    loss = latent_overshooting(model, post["det_states"], post["stoch_states"], targets.exp(), targets, actions, 4)
    model.prior = prior
    loss.backward()
    # One prior call per rollout step: the sample continuing the rollout is the penalised distribution's.
    assert [shape[1] for shape in calls] == [19, 19, 19, 19]  # every start rolls D steps; landings past T are dropped
    assert targets.grad is None, "the landing-step posterior must be a fixed target"
    assert model.gru.weight_hh.grad is not None and model.prior_net[0].weight.grad is not None


def test_overshooting_distance_must_fit_the_window(pendulum_episodes):
    import pytest

    model = RSSM(3, 1, det_size=8, num_categoricals=2, num_classes=2, hidden_size=8)
    with pytest.raises(ValueError, match="distance must be in"):
        ELBOLoss(model, overshooting_distance=10)(pendulum_episodes[:20].reshape(2, 10))


def test_termination_term_for_models_that_predict_it():
    from rssm_mpc.data import collect_episodes, make_env

    data = collect_episodes(make_env("CartPole-v1", seed=0), episodes=6, frames_per_batch=100)
    window = next(d for d in [data[i : i + 8] for i in range(len(data) - 8)] if d[keys.NEXT, keys.TERMINATED].any())
    batch = window.reshape(1, 8)
    model = RSSM(4, 2, det_size=16, num_categoricals=4, num_classes=4, hidden_size=16, termination=True)
    out = ELBOLoss(model)(batch)
    assert out[keys.LOSS_TERMINATION].shape == () and torch.isfinite(out[keys.LOSS_TERMINATION])
    out[keys.LOSS_TERMINATION].backward()
    assert model.reward_net[-1].weight.grad[1].abs().sum() > 0  # the termination output is trained
    assert keys.LOSS_TERMINATION not in ELBOLoss(
        RSSM(4, 2, det_size=16, num_categoricals=4, num_classes=4, hidden_size=16)
    )(batch)


def test_a_non_finite_loss_stops_training_naming_the_epoch_and_the_term(pendulum_episodes):
    model = RSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
    loss = ELBOLoss(model)
    calls = {"n": 0}

    def poisoned(batch):
        out = loss(batch)
        calls["n"] += 1
        if calls["n"] > 2:  # from the second epoch on
            out[keys.LOSS_KL] = out[keys.LOSS_KL] * float("nan")
        return out

    poisoned.parameters = loss.parameters
    poisoned.train = loss.train
    poisoned.eval = loss.eval
    buffer = make_sequence_buffer(pendulum_episodes, batch_size=2, seq_len=10)
    with pytest.raises(FloatingPointError, match=r"training diverged in epoch 2: .*kl_loss.*last finite epoch was 1"):
        train_world_model(poisoned, buffer, epochs=3, updates=2, progress=False)
