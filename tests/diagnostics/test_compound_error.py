"""The diagnostic on synthetic models whose answer is known."""

import math

import pytest
import torch
from tensordict import TensorDict

from rssm_mpc import keys
from rssm_mpc.diagnostics import diagnose_compound_error, growth_rate, recommended_horizon


class DriftingModel:
    """Knows the true trajectory; its k-step prediction is off by ``eps * g**(k-1)`` in every dimension.

    The latent state is the time index (h) and the episode id (s), so ``imagine`` can look the truth up.
    """

    device = torch.device("cpu")

    def __init__(self, episodes, eps=0.01, growth=1.2):
        self.obs = [e[keys.OBSERVATION] for e in episodes]
        self.eps, self.growth = eps, growth

    def observe(self, obs, actions, sample=True):
        index = next(i for i, o in enumerate(self.obs) if o.shape == obs.shape[1:] and torch.equal(o, obs[0]))
        t = torch.arange(obs.shape[1], dtype=torch.float32)
        return {"det_states": t[None, :, None], "stoch_states": torch.full((1, obs.shape[1], 1), float(index))}

    def imagine(self, h, s, actions, sample=True):
        horizon = actions.shape[1]
        preds = []
        for t0, ep in zip(h[:, 0].long(), s[:, 0].long()):
            truth = self.obs[ep][t0 + 1 : t0 + 1 + horizon]
            err = self.eps * self.growth ** torch.arange(horizon, dtype=torch.float32)
            preds.append(truth + err[:, None])
        return {"obs_preds": torch.stack(preds)}


def episodes(n=4, length=60, dim=3):
    torch.manual_seed(0)
    return [
        TensorDict(
            {keys.OBSERVATION: torch.randn(length, dim).cumsum(0), keys.ACTION: torch.zeros(length, 1)}, [length]
        )
        for _ in range(n)
    ]


def test_known_growth_rate_and_per_step_error():
    eps = episodes()
    model = DriftingModel(eps, eps=0.01, growth=1.2)
    profile = diagnose_compound_error(model, eps, max_horizon=10, warmup=5, stride=3, scale=torch.ones(3))
    assert profile["growth_rate"] == pytest.approx(1.2, rel=1e-4)
    for k in range(1, 11):
        assert profile["mean_errors"][k] == pytest.approx(0.01 * 1.2 ** (k - 1), rel=1e-4)
    # The window metric averages 1..k: it grows more slowly than the error at step k.
    assert profile["window_mean_errors"][10] < profile["mean_errors"][10]
    # Many start points per episode, all counted.
    assert profile["samples_per_horizon"] == 4 * len(range(5, 60 - 10, 3))


def test_recommended_horizon_is_the_last_under_three_times_the_first():
    # 1.2^6 = 2.99 < 3 <= 1.2^7 = 3.58: horizon 7 is the last with error <= 3x (k-1 = 6).
    eps = episodes()
    profile = diagnose_compound_error(DriftingModel(eps, growth=1.2), eps, max_horizon=12, scale=torch.ones(3))
    assert profile["recommended_max_horizon"] == 7
    assert recommended_horizon({1: 1.0, 2: 2.9, 3: 3.1, 4: 2.0}) == 2
    assert recommended_horizon({1: 1.0, 2: 1.5}) == 2  # never exceeded: the longest tested
    assert math.isnan(growth_rate([1, 2], [1.0, 2.0]))


def test_normalisation_counts_dimensions_alike():
    eps = episodes()
    model = DriftingModel(eps, eps=0.5, growth=1.0)
    profile = diagnose_compound_error(model, eps, max_horizon=3, scale=torch.tensor([1.0, 10.0, 100.0]))
    expected = (0.5 / 1 + 0.5 / 10 + 0.5 / 100) / 3
    assert profile["mean_errors"][1] == pytest.approx(expected, rel=1e-5)
    assert profile["mean_errors_raw"][1] == pytest.approx(0.5, rel=1e-5)


def test_short_trajectories_are_skipped_and_said_so():
    eps = episodes(n=3, length=60) + episodes(n=2, length=12)
    model = DriftingModel(eps)
    with pytest.warns(UserWarning, match="skipped 2 of 5 trajectories shorter than"):
        profile = diagnose_compound_error(model, eps, max_horizon=10, warmup=5)
    assert profile["episodes_used"] == 3 and profile["episodes_skipped"] == 2


def test_empty_or_too_short_input_is_a_clear_error():
    with pytest.raises(ValueError, match="no trajectories"):
        diagnose_compound_error(DriftingModel([]), [], max_horizon=5)
    short = episodes(n=1, length=8)
    with pytest.raises(ValueError, match="every trajectory is shorter"), pytest.warns(UserWarning):
        diagnose_compound_error(DriftingModel(short), short, max_horizon=5, warmup=5)


def test_on_a_real_rssm(pendulum_episodes):
    from rssm_mpc import RSSM
    from rssm_mpc.data import split_episodes

    model = RSSM(3, 1, det_size=16, num_categoricals=4, num_classes=4, hidden_size=16)
    profile = diagnose_compound_error(model, split_episodes(pendulum_episodes), max_horizon=5)
    assert sorted(profile["mean_errors"]) == [1, 2, 3, 4, 5]
    assert profile["baseline_mean_errors"][1] < profile["baseline_mean_errors"][5]


def test_non_finite_errors_are_never_trusted():
    assert recommended_horizon({1: 0.1, 2: 0.2, 3: float("nan"), 4: float("nan")}) == 2
    assert recommended_horizon({1: 0.1, 2: float("inf")}) == 1
    assert recommended_horizon({1: float("nan"), 2: 0.1, 3: 0.1}) == 1
