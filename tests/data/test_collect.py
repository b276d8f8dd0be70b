import json

import pytest
import torch

from rssm_mpc import keys
from rssm_mpc.data import check_env_id, collect_episodes, load_dataset, make_env, save_dataset, split_episodes


def test_collects_whole_episodes_in_the_documented_layout(pendulum_episodes):
    data = pendulum_episodes
    assert data.shape == (1000,)
    assert data[keys.TRAJ_ID].unique().tolist() == [0, 1, 2, 3, 4]
    episodes = split_episodes(data)
    assert [e.shape[0] for e in episodes] == [200] * 5
    for ep in episodes:
        assert ep[keys.NEXT, keys.DONE][-1].item() and not ep[keys.NEXT, keys.DONE][:-1].any()
        # observation[t+1] is next.observation[t]: one time convention.
        assert torch.equal(ep[keys.OBSERVATION][1:], ep[keys.NEXT, keys.OBSERVATION][:-1])
    assert data[keys.ACTION].abs().max() <= 2.0


def test_seeded_collection_is_reproducible():
    torch.manual_seed(3)
    a = collect_episodes(make_env("Pendulum-v1", seed=3), 1, frames_per_batch=200)
    torch.manual_seed(3)
    b = collect_episodes(make_env("Pendulum-v1", seed=3), 1, frames_per_batch=200)
    assert torch.equal(a[keys.OBSERVATION], b[keys.OBSERVATION])
    assert torch.equal(a[keys.ACTION], b[keys.ACTION])


def test_dataset_round_trip_with_provenance(tmp_path, pendulum_episodes):
    path = save_dataset(pendulum_episodes, tmp_path / "data", {"env_id": "Pendulum-v1", "env_seed": 0})
    data, info = load_dataset(path)
    assert torch.equal(data[keys.OBSERVATION], pendulum_episodes[keys.OBSERVATION])
    assert info["env_id"] == "Pendulum-v1" and info["episodes"] == 5 and info["frames"] == 1000
    assert "torchrl" in info["versions"] and "saved_at" in info
    assert json.loads((path / "provenance.json").read_text())["env_seed"] == 0
    with pytest.raises(FileExistsError):
        save_dataset(pendulum_episodes, path, {})


def test_unknown_env_id_is_a_clear_error():
    with pytest.raises(ValueError, match="env.id='Pendulum-v9' is not a registered"):
        check_env_id("Pendulum-v9")


def test_rollout_episodes_keeps_each_rows_first_episode_in_the_collectors_layout(tmp_path):
    from tensordict import TensorDict

    from rssm_mpc.evaluation import rollout_episodes

    done = torch.zeros(2, 5, 1, dtype=torch.bool)
    done[0, 2] = True  # row 0 ends at step 2 (its env went on after a reset); row 1 runs to the end
    rollout = TensorDict(
        {
            keys.OBSERVATION: torch.arange(30.0).reshape(2, 5, 3),
            keys.ACTION: torch.ones(2, 5, 1),
            keys.NEXT: TensorDict({keys.DONE: done, keys.REWARD: torch.ones(2, 5, 1)}, [2, 5]),
        },
        [2, 5],
    )
    flat = rollout_episodes(rollout)
    assert flat.shape == (8,)
    assert flat.get(keys.TRAJ_ID).tolist() == [0, 0, 0, 1, 1, 1, 1, 1]
    assert torch.equal(flat[keys.OBSERVATION][:3], rollout[0, :3][keys.OBSERVATION])
    assert torch.equal(flat[keys.OBSERVATION][3:], rollout[1][keys.OBSERVATION])
    save_dataset(flat, tmp_path / "episodes", {"split": "evaluation"})
    loaded, _ = load_dataset(tmp_path / "episodes")
    assert [len(e) for e in split_episodes(loaded)] == [3, 5]
