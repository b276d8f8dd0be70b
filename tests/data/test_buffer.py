import pytest
import torch
from tensordict import TensorDict

from rssm_mpc import keys
from rssm_mpc.data import extend_buffer, make_sequence_buffer, sample_windows


def fake_episodes(lengths):
    """Flat collected layout: per frame its episode id and step index."""
    ids = torch.cat([torch.full((n,), i) for i, n in enumerate(lengths)])
    steps = torch.cat([torch.arange(n) for n in lengths])
    n = ids.numel()
    return TensorDict(
        {
            keys.OBSERVATION: torch.stack([ids.float(), steps.float()], -1),
            keys.ACTION: torch.zeros(n, 1),
            keys.STEP_COUNT: steps[:, None],
            keys.TRAJ_ID: ids,
            keys.NEXT: {keys.REWARD: torch.zeros(n, 1), keys.DONE: torch.zeros(n, 1, dtype=torch.bool)},
        },
        [n],
    )


def assert_within_episodes(batch):
    ids, steps = batch[keys.TRAJ_ID], batch[keys.STEP_COUNT][..., 0]
    assert (ids == ids[:, :1]).all(), "a window crosses an episode boundary"
    assert (steps.diff(dim=1) == 1).all(), "a window skips or repeats steps"


def test_windows_have_the_requested_shape_and_never_cross_episodes():
    data = fake_episodes([30, 7, 25, 12, 40])  # short ones (7, 12) cannot hold a window of 15
    buffer = make_sequence_buffer(data, batch_size=8, seq_len=15)
    for _ in range(50):
        batch = sample_windows(buffer)
        assert batch.shape == (8, 15)
        assert_within_episodes(batch)
        assert not set(batch[keys.TRAJ_ID][:, 0].tolist()) & {1, 3}


def test_real_pendulum_windows(pendulum_episodes):
    buffer = make_sequence_buffer(pendulum_episodes, batch_size=32, seq_len=50)
    batch = sample_windows(buffer)
    assert batch.shape == (32, 50)
    assert_within_episodes(batch)
    assert batch[keys.OBSERVATION].shape == (32, 50, 3)
    assert batch[keys.NEXT, keys.REWARD].shape == (32, 50, 1)


def test_appended_episodes_keep_their_own_ids():
    first = fake_episodes([20])
    buffer = make_sequence_buffer(first, batch_size=4, seq_len=10, capacity=100)
    second = fake_episodes([20, 20])  # ids restart at 0, as a new collector's do
    extend_buffer(buffer, second)
    stored = buffer.storage[: len(buffer)][keys.TRAJ_ID]
    assert stored.unique().tolist() == [0, 1, 2]
    for _ in range(30):
        assert_within_episodes(sample_windows(buffer))


def test_bad_sampler_settings_are_clear_errors():
    data = fake_episodes([30, 30])
    with pytest.raises(ValueError, match="seq_len=31 is longer than the longest collected episode"):
        make_sequence_buffer(data, batch_size=4, seq_len=31)
    with pytest.raises(ValueError, match="train.batch_size"):
        make_sequence_buffer(data, batch_size=0, seq_len=10)
    with pytest.raises(ValueError, match="train.seq_len"):
        make_sequence_buffer(data, batch_size=4, seq_len=1)
