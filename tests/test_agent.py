"""The MPC agent as a torchrl policy: rollouts, collectors, the latent-state time convention."""

import torch
from torchrl.collectors import Collector

from rssm_mpc import RSSM, keys
from rssm_mpc.agent import MPCAgent
from rssm_mpc.data import make_env
from rssm_mpc.envs import ImaginationEnv
from rssm_mpc.evaluation import evaluate_policy
from rssm_mpc.planners import CEMPlanner


def small_agent(env):
    model = RSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
    planner = CEMPlanner(ImaginationEnv(model, env.action_spec), 3, 2, 16, 4)
    return MPCAgent(model, planner), model


def test_rollout_on_a_gym_env_encodes_then_plans_then_steps():
    env = make_env("Pendulum-v1", seed=0)
    agent, model = small_agent(env)
    rollout = env.rollout(12, policy=agent)
    assert rollout.shape == (12,)
    assert env.action_spec.is_in(rollout[keys.ACTION])
    # The state used at step t encodes o_t; the next step starts from h_{t+1} = f(h_t, s_t, a_t).
    h0 = torch.zeros(1, 8)
    assert torch.equal(rollout[keys.DET_STATE][0], h0[0])
    for t in range(11):
        h, s, a = rollout[keys.DET_STATE][t], rollout[keys.STOCH_STATE][t], rollout[keys.ACTION][t]
        assert torch.allclose(
            rollout[keys.DET_STATE][t + 1], model.sequence_step(h[None], s[None], a[None])[0], atol=1e-6
        )
        expected_s = model.posterior(h[None], rollout[keys.OBSERVATION][t][None], sample=False).sample[0]
        assert torch.allclose(s, expected_s)


def test_with_the_primer_the_latent_state_travels_in_the_tensordict():
    from torchrl.envs import TransformedEnv

    env = make_env("Pendulum-v1", seed=0)
    agent, model = small_agent(env)
    env = TransformedEnv(env, agent.primer())
    rollout = env.rollout(6, policy=agent)
    for t in range(5):
        h, s, a = rollout[keys.DET_STATE][t], rollout[keys.STOCH_STATE][t], rollout[keys.ACTION][t]
        assert torch.allclose(
            rollout[keys.DET_STATE][t + 1], model.sequence_step(h[None], s[None], a[None])[0], atol=1e-6
        )
    # The warm start travels too: the plan stored at t is the one read at t+1.
    assert torch.equal(rollout["cem_plan"][1:], rollout[keys.NEXT, "cem_plan"][:-1])


def test_agent_restarts_its_latent_state_at_an_episode_start():
    env = make_env("Pendulum-v1", seed=0)
    agent, model = small_agent(env)
    td = env.reset()
    td.set(keys.DET_STATE, torch.ones(8))
    td.set(keys.STEP_COUNT, torch.zeros(1, dtype=torch.long))
    agent(td)
    assert torch.equal(td[keys.DET_STATE], torch.zeros(8))


def test_collector_with_the_agent_as_policy():
    env = make_env("Pendulum-v1", seed=0)
    agent, _ = small_agent(env)
    collector = Collector(env, policy=agent, frames_per_batch=30, total_frames=30)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.shape == (30,)
    assert keys.DET_STATE in batch.keys() and env.action_spec.is_in(batch[keys.ACTION])
    # The latent state is carried from step to step, not restarted.
    assert batch[keys.DET_STATE][1:].abs().sum() > 0


def test_batched_evaluation_uses_the_same_seeded_starts():
    a = evaluate_policy("Pendulum-v1", None, episodes=3, first_seed=5, max_steps=5)
    env = make_env("Pendulum-v1", seed=0)
    agent, _ = small_agent(env)
    b = evaluate_policy("Pendulum-v1", agent, episodes=3, first_seed=5, max_steps=5)
    assert a["seeds"] == b["seeds"] == [5, 6, 7]
    assert len(a["returns"]) == len(b["returns"]) == 3
    # Same seeds, same first observations: re-run and compare the starts directly.
    from rssm_mpc.evaluation import make_eval_env

    first = make_eval_env("Pendulum-v1", [5, 6, 7]).reset()[keys.OBSERVATION]
    again = make_eval_env("Pendulum-v1", [5, 6, 7]).reset()[keys.OBSERVATION]
    assert torch.equal(first, again) and not torch.equal(first[0], first[1])


def test_evaluation_keeps_the_callers_thread_count():
    """Closing torchrl's batched env raises torch's thread count; a job told threads=1 must stay at one."""
    import torch

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        evaluate_policy("Pendulum-v1", None, episodes=2, first_seed=0, max_steps=3)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_evaluation_reports_non_finite_returns_as_a_failure():
    import pytest

    from rssm_mpc.evaluation import evaluate_policy

    def broken(tensordict):
        return tensordict.set("action", torch.full((*tensordict.batch_size, 1), float("nan")))

    with pytest.raises(FloatingPointError, match=r"seeds \[1000, 1001\] have non-finite returns"):
        evaluate_policy("Pendulum-v1", broken, episodes=2, first_seed=1000, max_steps=3)
