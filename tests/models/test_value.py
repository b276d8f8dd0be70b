import pytest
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


def _members(count, det=8, stoch=6):
    torch.manual_seed(0)
    from rssm_mpc.models.value import MemberActorCritics

    return MemberActorCritics(count, det, stoch, [-2.0], [2.0], hidden_size=16, value_scale=10.0)


def test_per_member_value_is_the_members_mean_on_their_own_states():
    acs = _members(3)
    assert (acs.det_size, acs.stoch_size, acs.action_dim) == (24, 18, 1)
    h, s = torch.randn(4, 7, 24), torch.randn(4, 7, 18)
    expected = torch.stack(
        [ac.value(h[..., 8 * e : 8 * (e + 1)], s[..., 6 * e : 6 * (e + 1)]) for e, ac in enumerate(acs.members_list)]
    ).mean(0)
    assert acs.value(h, s).shape == (4, 7, 1)
    torch.testing.assert_close(acs.value(h, s), expected)
    td = TensorDict({keys.DET_STATE: h, keys.STOCH_STATE: s}, [4, 7])
    torch.testing.assert_close(acs.value_module()(td)[keys.VALUE], expected)
    # A member's critic moves the mean by a third of its own change.
    with torch.no_grad():
        acs.members_list[1].critic[-1].bias.add_(0.3)
    torch.testing.assert_close(acs.value(h, s), expected + 0.1 * 10.0)


def test_per_member_policy_gives_row_i_member_i_mod_e():
    acs = _members(3)
    h, s = torch.randn(2, 5, 24), torch.randn(2, 5, 18)
    action, log_std = acs.act(h, s, deterministic=True)
    assert action.shape == (2, 5, 1) and log_std.shape == (2, 5)
    for row in range(5):
        e = row % 3
        own, own_log_std = acs.members_list[e].act(
            h[:, row, 8 * e : 8 * (e + 1)], s[:, row, 6 * e : 6 * (e + 1)], deterministic=True
        )
        torch.testing.assert_close(action[:, row], own)
        torch.testing.assert_close(log_std[:, row], own_log_std)
    # Fewer rows than members, and a state without a batch dimension (member 0).
    torch.testing.assert_close(acs.act(h[:, :2], s[:, :2], True)[0], action[:, :2])
    first = acs.members_list[0].act(h[0, 0, :8], s[0, 0, :6], True)[0]
    torch.testing.assert_close(acs.act(h[0, 0], s[0, 0], True)[0], first)
    td = TensorDict({keys.DET_STATE: h, keys.STOCH_STATE: s}, [2, 5])
    assert (acs.policy_module(deterministic=False)(td)[keys.ACTION].abs() <= 2).all()


def test_one_member_is_the_single_actor_critic():
    acs = _members(1)
    torch.manual_seed(0)
    single = LatentActorCritic(8, 6, [-2.0], [2.0], hidden_size=16, value_scale=10.0)
    h, s = torch.randn(5, 8), torch.randn(5, 6)
    torch.testing.assert_close(acs.value(h, s), single.value(h, s))
    torch.testing.assert_close(acs.act(h, s, True)[0], single.act(h, s, True)[0])


def test_per_member_actor_critics_round_trip_through_checkpoints(tmp_path):
    from rssm_mpc import load_checkpoint, save_checkpoint

    acs = _members(3)
    save_checkpoint(tmp_path / "value.pt", acs, metadata={"gamma": 0.99})
    loaded = load_checkpoint(tmp_path / "value.pt")[0]
    h, s = torch.randn(5, 24), torch.randn(5, 18)
    assert type(loaded) is type(acs) and len(loaded.members_list) == 3
    torch.testing.assert_close(loaded.value(h, s), acs.value(h, s))
    torch.testing.assert_close(loaded.act(h, s, True)[0], acs.act(h, s, True)[0])
    with pytest.raises(ValueError, match="members must be a positive integer"):
        _members(0)
    with pytest.raises(ValueError, match=r"a joint state of sizes 24\+18 \(3 members\), got 16\+18"):
        acs.value(torch.randn(5, 16), s)


def test_value_per_member_setting():
    from omegaconf import OmegaConf

    from rssm_mpc import RSSM, RSSMEnsemble
    from rssm_mpc.jobs.phases import value_per_member

    sizes = dict(det_size=8, hidden_size=8, num_categoricals=2, num_classes=2)
    ensemble, one, single = RSSMEnsemble(3, 1, members=2, **sizes), RSSMEnsemble(3, 1, members=1, **sizes), RSSM(3, 1)
    for setting, expected in (("auto", (True, False, False)), (True, (True, False, False)), (False, (False,) * 3)):
        cfg = OmegaConf.create({"per_member": setting})
        assert tuple(value_per_member(cfg, m) for m in (ensemble, one, single)) == expected


def test_data_of_run_finds_a_split_in_the_run_or_in_the_dataset_it_loaded(tmp_path):
    import json

    from rssm_mpc.jobs.rundir import data_of_run, heldout_data_of_run

    own, loaded = tmp_path / "own", tmp_path / "loaded"
    (own / "data" / "train").mkdir(parents=True)
    assert data_of_run(own, "train") == own / "data" / "train"
    loaded.mkdir()
    (loaded / "results.json").write_text(json.dumps({"data": {"loaded_from": str(own / "data")}}))
    assert data_of_run(loaded, "train") == own / "data" / "train"
    assert heldout_data_of_run(loaded) == own / "data" / "heldout"
    with pytest.raises(FileNotFoundError, match="has no data/heldout and names no dataset"):
        data_of_run(own, "heldout")
    going = tmp_path / "going"  # no results yet: the run's composed config names the dataset
    (going / ".hydra").mkdir(parents=True)
    (going / ".hydra" / "config.yaml").write_text(f"collect:\n  load_from: {own / 'data'}\n")
    assert data_of_run(going, "train") == own / "data" / "train"
    with pytest.raises(ValueError, match="split must be train or heldout"):
        data_of_run(own, "test")
