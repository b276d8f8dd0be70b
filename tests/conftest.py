import warnings

import pytest
import torch

warnings.filterwarnings("ignore", category=UserWarning, module="torchrl")


@pytest.fixture(autouse=True)
def _seed_and_threads():
    torch.manual_seed(0)
    torch.set_num_threads(1)
    yield


@pytest.fixture(scope="session")
def pendulum_episodes():
    """Five random Pendulum episodes (1000 frames), collected once per test session."""
    from rssm_mpc.data import collect_episodes, make_env

    torch.manual_seed(0)
    return collect_episodes(make_env("Pendulum-v1", seed=0), 5, frames_per_batch=500)
