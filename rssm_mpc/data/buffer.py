"""A replay buffer that samples windows of consecutive steps within one episode."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import SliceSampler

from rssm_mpc import keys


def episode_lengths(data: TensorDictBase) -> torch.Tensor:
    """Length of each episode in a flat collected tensordict."""
    return torch.unique_consecutive(data.get(keys.TRAJ_ID), return_counts=True)[1]


def make_sequence_buffer(
    data: TensorDictBase | None,
    batch_size: int,
    seq_len: int,
    capacity: int | None = None,
    device: torch.device | str = "cpu",
) -> TensorDictReplayBuffer:
    """A buffer whose ``sample()`` returns ``[batch_size, seq_len]`` windows.

    Windows never cross an episode boundary (``torchrl``'s
    :class:`~torchrl.data.replay_buffers.SliceSampler` on the episode id),
    and episodes shorter than ``seq_len`` are never sampled.

    Args:
        data: flat ``[frames]`` tensordict from
            :func:`~rssm_mpc.data.collect_episodes` (``None``: start empty).
        batch_size: windows per sample.
        seq_len: steps per window.
        capacity: storage size in frames (default: the size of ``data``). Make
            it larger to append data later with :func:`extend_buffer`.
        device: where the storage lives (and samples come out).
    """
    if not isinstance(batch_size, int) or batch_size <= 0:
        raise ValueError(f"train.batch_size must be a positive integer, got {batch_size!r}")
    if not isinstance(seq_len, int) or seq_len < 2:
        raise ValueError(f"train.seq_len must be an integer >= 2 (one transition), got {seq_len!r}")
    if data is not None:
        longest = int(episode_lengths(data).max())
        if seq_len > longest:
            raise ValueError(f"train.seq_len={seq_len} is longer than the longest collected episode ({longest} steps)")
    if capacity is None:
        if data is None:
            raise ValueError("make_sequence_buffer: give data or a capacity")
        capacity = data.shape[0]
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(capacity, device=device),
        sampler=SliceSampler(slice_len=seq_len, traj_key=keys.TRAJ_ID, strict_length=True),
        batch_size=batch_size * seq_len,
    )
    buffer.seq_len = seq_len
    if data is not None:
        extend_buffer(buffer, data)
    return buffer


def extend_buffer(buffer: TensorDictReplayBuffer, data: TensorDictBase) -> None:
    """Append episodes, renumbering their ids so they never merge with stored ones."""
    data = data.clone(False)
    ids = data.get(keys.TRAJ_ID)
    if len(buffer) > 0:
        stored = buffer.storage[: len(buffer)].get(keys.TRAJ_ID)
        data.set(keys.TRAJ_ID, ids - ids.min() + stored.max() + 1)
    buffer.extend(data)


def sample_windows(buffer: TensorDictReplayBuffer) -> TensorDictBase:
    """One ``[batch_size, seq_len]`` sample from a :func:`make_sequence_buffer` buffer."""
    flat = buffer.sample()
    return flat.reshape(-1, buffer.seq_len)
