"""The termination diagnostic."""

import pytest


def test_termination_diagnostic_counts_hits_and_false_alarms():

    from rssm_mpc.data import collect_episodes, make_env, split_episodes
    from rssm_mpc.diagnostics import diagnose_termination
    from rssm_mpc.models import CartPoleOracle

    episodes = split_episodes(collect_episodes(make_env("CartPole-v1", seed=0), episodes=5, frames_per_batch=100))
    out = diagnose_termination(CartPoleOracle(), episodes)  # known dynamics: every failure, no false alarm
    assert out["terminations"] == 5 and out["recall"] == 1.0 and out["false_alarm_rate"] == 0.0
    assert out["transitions"] == sum(len(e) for e in episodes)
    with pytest.raises(ValueError, match="does not predict termination"):
        from rssm_mpc import RSSM

        diagnose_termination(RSSM(4, 2), episodes)
