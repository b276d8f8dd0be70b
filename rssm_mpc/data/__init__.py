"""Environments, episode collection, datasets and sequence replay buffers."""

from rssm_mpc.data.buffer import episode_lengths, extend_buffer, make_sequence_buffer, sample_windows
from rssm_mpc.data.collect import (
    DatasetError,
    ScaledRandomPolicy,
    collect_episodes,
    load_dataset,
    package_versions,
    read_provenance,
    save_dataset,
    split_episodes,
)
from rssm_mpc.data.envs import check_env_id, make_env

__all__ = [
    "DatasetError",
    "ScaledRandomPolicy",
    "check_env_id",
    "collect_episodes",
    "episode_lengths",
    "extend_buffer",
    "load_dataset",
    "make_env",
    "make_sequence_buffer",
    "package_versions",
    "read_provenance",
    "sample_windows",
    "save_dataset",
    "split_episodes",
]
