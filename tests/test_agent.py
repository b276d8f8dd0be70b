"""The MPC agent as a torchrl policy: rollouts, collectors, the latent-state time convention."""

import pytest
import torch
from torchrl.collectors import Collector

from rssm_mpc import RSSM, keys
from rssm_mpc.agent import MPCAgent
from rssm_mpc.data import make_env
from rssm_mpc.envs import ImaginationEnv
from rssm_mpc.evaluation import evaluate_policy
from rssm_mpc.planners import PLAN_KEY, CEMPlanner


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
    assert torch.equal(rollout[PLAN_KEY][1:], rollout[keys.NEXT, PLAN_KEY][:-1])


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


class _ActionMagnitudeRSSM(RSSM):
    """An RSSM whose only confidence signal is the action's magnitude: the gate's decisions are known exactly."""

    @property
    def confidence_signals(self):
        return frozenset({"prior_entropy"})

    def imagine(self, h, s, actions, sample=True, decode=True, states=True, confidence=False):
        out = super().imagine(h, s, actions, sample=sample, decode=decode, states=states)
        if confidence:
            out["prior_entropy"] = actions.abs().amax(-1, keepdim=True)
        return out


def safe_agent(env, threshold, one_step_error=1e9, steps=4):
    from rssm_mpc import SafeMPCAgent

    model = _ActionMagnitudeRSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
    model.calibration = {"prior_entropy": threshold, "one_step_error": one_step_error}
    planner = CEMPlanner(ImaginationEnv(model, env.action_spec), 3, 2, 16, 4)
    return SafeMPCAgent(model, planner, steps=steps)


def _planned(agent, action):
    """Make the planner propose ``action`` whatever it imagines."""
    agent.planner.plan = lambda td: (torch.full((*td.batch_size, 1), action), torch.zeros(*td.batch_size, 3, 1))


def test_the_gate_passes_confident_actions_through_unchanged():
    env = make_env("Pendulum-v1", seed=0)
    agent = safe_agent(env, threshold=10.0)
    torch.manual_seed(3)
    rollout = env.rollout(8, policy=agent)
    assert torch.equal(rollout[keys.ACTION], rollout[keys.PLANNED_ACTION])
    assert not bool(rollout[keys.SAFE_MODE].any()) and agent.interventions == 0
    # The gate's own draws leave the random stream alone: the plain agent's run is the same, step for step.
    torch.manual_seed(3)
    plain = make_env("Pendulum-v1", seed=0).rollout(8, policy=MPCAgent(agent.model, agent.planner))
    assert torch.equal(plain[keys.ACTION], rollout[keys.ACTION])


def test_a_flagged_action_is_replaced_by_a_smaller_step_toward_the_reference():
    env = make_env("Pendulum-v1", seed=0)
    agent = safe_agent(env, threshold=0.6)
    _planned(agent, 2.0)
    # From the reference 0 (the centre, at the episode start): 2 -> 1 -> 0.5 passes (k = 2).
    td = agent(env.reset())
    assert float(td[keys.ACTION]) == 0.5 and float(td[keys.PLANNED_ACTION]) == 2.0
    assert bool(td[keys.SAFE_MODE]) and float(td["prior_entropy"]) == 2.0 and agent.interventions == 1
    # Its outcome counts as predicted right (one_step_error threshold huge): 0.5 is the next reference,
    # so the next flagged plan of 2 steps from 0.5: 2 -> 1.25 -> 0.875 -> 0.6875 -> 0.59375 passes (k = 4).
    td = agent(env.step(td)["next"].clone())
    assert float(td[keys.ACTION]) == 0.59375


def test_the_reference_is_executed_when_no_smaller_step_passes_and_kept_when_outcomes_surprise():
    env = make_env("Pendulum-v1", seed=0)
    agent = safe_agent(env, threshold=-1.0, one_step_error=-1.0)  # nothing is ever confident or right
    _planned(agent, -1.5)
    td = env.reset()
    for _ in range(3):
        td = agent(td)
        assert float(td[keys.ACTION]) == 0.0 and bool(td[keys.SAFE_MODE])
        td = env.step(td)["next"].clone()
    assert agent.interventions == 3


class _LimitedRSSM(_ActionMagnitudeRSSM):
    """Confidence as above; the predicted angular speed of every step is ``20 |a_k - 0.2|`` (limit 3: feasible
    for ``0.05 <= a <= 0.35``)."""

    def imagine(self, h, s, actions, sample=True, decode=True, states=True, confidence=False):
        out = super().imagine(h, s, actions, sample=sample, decode=decode, states=states, confidence=confidence)
        if decode:
            obs = torch.zeros(*actions.shape[:-1], 3)
            obs[..., 2] = 20 * (actions[..., 0] - 0.2).abs()
            out["obs_preds"] = obs
        return out


def limited_agent(env, threshold, planned, rest=0.2):
    from rssm_mpc import SafeMPCAgent

    model = _LimitedRSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
    model.calibration = {"prior_entropy": threshold, "one_step_error": 1e9}
    planner = CEMPlanner(ImaginationEnv(model, env.action_spec), 3, 2, 16, 4, constraint={"index": 2, "limit": 3.0})
    agent = SafeMPCAgent(model, planner, steps=4)
    agent.planner.plan = lambda td: (torch.full((*td.batch_size, 1), planned), torch.full((*td.batch_size, 3, 1), rest))
    return agent


def test_under_a_constraint_the_gate_takes_the_first_step_that_is_also_feasible():
    env = make_env("Pendulum-v1", seed=0)
    # Confidence alone would take 0.5 (2 -> 1 -> 0.5); its predicted speed 6 breaks the limit, 0.25's (1) does not.
    td = limited_agent(env, threshold=0.6, planned=2.0)(env.reset())
    assert float(td[keys.ACTION]) == 0.25 and bool(td[keys.SAFE_MODE])


def test_under_a_constraint_the_gate_keeps_a_feasible_plan_when_no_smaller_step_is_feasible():
    env = make_env("Pendulum-v1", seed=0)
    # Planned 0.25 is feasible but flagged (threshold 0.04); 0.125, 0.0625 are feasible, not confident; 0.03125,
    # 0.015625 and the reference 0 are confident but infeasible: the first feasible candidate is the plan itself.
    td = limited_agent(env, threshold=0.04, planned=0.25)(env.reset())
    assert float(td[keys.ACTION]) == 0.25 and not bool(td[keys.SAFE_MODE])
    # Every candidate infeasible (the rest of the plan breaks the limit): the gate takes the one of least excess.
    td = limited_agent(env, threshold=0.04, planned=0.25, rest=1.0)(env.reset())
    assert float(td[keys.ACTION]) == 0.25


class _CumulativeRSSM(_ActionMagnitudeRSSM):
    """Confidence as above; the predicted angular speed after step ``k`` is ``10 (a_0 + .. + a_k)``."""

    def imagine(self, h, s, actions, sample=True, decode=True, states=True, confidence=False):
        out = super().imagine(h, s, actions, sample=sample, decode=decode, states=states, confidence=confidence)
        if decode:
            obs = torch.zeros(*actions.shape[:-1], 3)
            obs[..., 2] = 10 * actions[..., 0].cumsum(-1)
            out["obs_preds"] = obs
        return out


def test_under_a_constraint_the_gate_checks_the_rest_of_the_plan_after_each_step():
    from rssm_mpc import SafeMPCAgent

    env = make_env("Pendulum-v1", seed=0)
    model = _CumulativeRSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
    model.calibration = {"prior_entropy": 0.6, "one_step_error": 1e9}
    planner = CEMPlanner(ImaginationEnv(model, env.action_spec), 3, 2, 16, 4, constraint={"index": 2, "limit": 3.0})
    agent = SafeMPCAgent(model, planner, steps=4)
    agent.planner.plan = lambda td: (torch.full((*td.batch_size, 1), 2.0), torch.full((*td.batch_size, 3, 1), 0.1))
    # Speeds over the plan's 3 steps: 0.25 -> 2.5, 3.5, 4.5 and 0.125 -> 1.25, 2.25, 3.25 break the limit only
    # after their first step; the reference 0 -> 0, 1, 2 keeps it (a first-step check would take 0.25).
    td = agent(env.reset())
    assert float(td[keys.ACTION]) == 0.0 and bool(td[keys.SAFE_MODE])


def test_a_surprising_outcome_flags_the_next_plan_even_when_the_signal_is_confident():
    env = make_env("Pendulum-v1", seed=0)
    for surprise, expected in ((True, 0.25), (False, 0.5)):
        agent = safe_agent(env, threshold=10.0, one_step_error=-1.0)  # every plan confident, every outcome a surprise
        agent.surprise = surprise
        _planned(agent, 0.5)
        td = agent(env.reset())  # an episode's first step: nothing seen yet, the plan passes
        assert float(td[keys.ACTION]) == 0.5 and not bool(td[keys.SAFE_MODE])
        # The outcome surprised the model: the reference stays the centre and the plan gives way to the first
        # smaller step (0.25), which is confident; without the surprise check the plan passes.
        td = agent(env.step(td)["next"].clone())
        assert float(td[keys.ACTION]) == expected and bool(td[keys.SAFE_MODE]) == surprise


def test_the_safe_agent_refuses_a_model_without_calibrated_thresholds():
    import pytest

    from rssm_mpc import SafeMPCAgent

    env = make_env("Pendulum-v1", seed=0)
    model = RSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
    planner = CEMPlanner(ImaginationEnv(model, env.action_spec), 3, 2, 16, 4)
    with pytest.raises(ValueError, match="no calibrated 'prior_entropy' and one_step_error thresholds"):
        SafeMPCAgent(model, planner)
    with pytest.raises(ValueError, match="'disagreement' signal, which RSSM does not give"):
        SafeMPCAgent(model, planner, signal="disagreement")


def test_an_action_change_limit_holds_for_every_executed_step_and_is_counted():
    from torchrl.envs import TransformedEnv

    from rssm_mpc.evaluation import episode_violations
    from rssm_mpc.planners.objective import Constraint

    env = make_env("Pendulum-v1", seed=0)
    model = RSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
    limit = {"action_change": 0.1}
    planner = CEMPlanner(ImaginationEnv(model, env.action_spec), 3, 2, 16, 4, init_std=2.0, constraint=limit)
    agent = MPCAgent(model, planner)
    for rollout_env in (env, TransformedEnv(make_env("Pendulum-v1", seed=0), agent.primer())):
        agent.reset()
        rollout = rollout_env.rollout(15, policy=agent)
        actions = rollout[keys.ACTION][:, 0]
        assert bool(torch.isnan(rollout[keys.PREVIOUS_ACTION][0]).all())  # no limit on an episode's first action
        assert torch.equal(rollout[keys.PREVIOUS_ACTION][1:, 0], actions[:-1])
        assert float((actions[1:] - actions[:-1]).abs().max()) <= 0.1 + 1e-6
        assert int(episode_violations(rollout[None], Constraint.of(limit))) == 0
    # What the count sees: a jump of 0.5 between two steps is one violation, the first action none.
    jumps = rollout.clone()[None]
    jumps[keys.ACTION][0, :, 0] = torch.tensor([1.0] + [0.5] * 14)
    assert int(episode_violations(jumps, Constraint.of(limit))) == 1
    # The planner alone: the action it returns moves at most 0.1 from previous_action.
    td = env.reset()
    h, s = model.initial_state(())
    td.update({keys.DET_STATE: h, keys.STOCH_STATE: s, keys.PREVIOUS_ACTION: torch.tensor([1.5])})
    assert abs(float(planner(td.clone())[keys.ACTION]) - 1.5) <= 0.1 + 1e-6


def test_constraint_excess_on_action_changes():
    import pytest

    from rssm_mpc.planners.objective import Constraint

    c = Constraint(action_change=0.5)
    seq = torch.tensor([[[0.0], [1.0], [1.2], [-0.2]]])  # changes 1.0, 0.2, 1.4
    assert torch.allclose(c.change_excess(seq), torch.tensor([[0.0, 0.5, 0.0, 0.9]]))
    assert torch.allclose(c.change_excess(seq, torch.tensor([[1.0]])), torch.tensor([[0.5, 0.5, 0.0, 0.9]]))
    assert torch.allclose(c.change_excess(seq, torch.tensor([[float("nan")]])), c.change_excess(seq))
    assert torch.equal(c.limit_change(torch.tensor([2.0, -2.0, 0.1]), torch.tensor([0.0, 0.0, float("nan")])),
                       torch.tensor([0.5, -0.5, 0.1]))  # fmt: skip
    assert not bool(c.excess(seq).any())  # no observation limit
    both = Constraint(index=2, limit=6.0, action_change=0.5)
    assert both.describe() == "|observation[2]| <= 6, |a_t - a_(t-1)| <= 0.5"
    assert torch.equal(c.limit_sequence(seq), torch.tensor([[[0.0], [0.5], [1.0], [0.5]]]))
    with pytest.raises(ValueError, match="action_change must be null or a number > 0"):
        Constraint(action_change=0.0)
    with pytest.raises(ValueError, match="set both constraint.index and constraint.limit"):
        Constraint(index=2, action_change=0.5)


def test_the_safe_agent_under_limits_works_with_every_planner_and_keeps_its_actions_inside_them():
    from torchrl.envs import SerialEnv

    from rssm_mpc import SafeMPCAgent
    from rssm_mpc.planners import GradientPlanner, ICEMPlanner, MPPIPlanner

    limits = {"index": 2, "limit": 6.0, "action_change": 0.3}
    makers = {
        "cem": lambda e: CEMPlanner(e, 3, 2, 16, 4, constraint=limits),
        "icem": lambda e: ICEMPlanner(e, 3, 2, 16, 4, constraint=limits),  # its warm start keeps elites too
        "mppi": lambda e: MPPIPlanner(e, 3, 2, 16, 4, constraint=limits),
        "gradient": lambda e: GradientPlanner(e, 3, optim_steps=2, num_candidates=4, constraint=limits),
    }
    spec = make_env("Pendulum-v1", seed=0).action_spec
    env = SerialEnv(3, lambda: make_env("Pendulum-v1", seed=0))
    try:
        for name, make in makers.items():
            env.set_seed(0)  # the same three starts for every planner
            model = _ActionMagnitudeRSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
            model.calibration = {"prior_entropy": 1.0, "one_step_error": 1e9}
            rollout = env.rollout(6, policy=SafeMPCAgent(model, make(ImaginationEnv(model, spec))))
            actions = rollout[keys.ACTION][..., 0]
            assert float(actions.abs().max()) <= 2.0, name  # Pendulum's bounds
            assert float((actions[:, 1:] - actions[:, :-1]).abs().max()) <= 0.3 + 1e-6, name
    finally:
        # Once, at the end: closing torchrl's batched env raises torch's thread count (see
        # test_evaluation_keeps_the_callers_thread_count), and the planners after it would run on every core.
        env.close()


def test_with_a_tightened_constraint_the_gate_replaces_a_confident_plan_that_fails_the_margin():
    from rssm_mpc import SafeMPCAgent
    from rssm_mpc.diagnostics import ERROR_LEVELS

    env = make_env("Pendulum-v1", seed=0)
    model = _LimitedRSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
    model.calibration = {"prior_entropy": 10.0, "one_step_error": 1e9}  # every candidate confident
    # A margin of 1 at every step: the limit 3 is kept in imagination only with a predicted speed <= 2.
    model.error_calibration = {"levels": list(ERROR_LEVELS), "quantiles": [[[1.0] * 3] * 3] * len(ERROR_LEVELS)}
    # The plan 0.32 predicts the speed 2.4 at its first step (then 0 for the rest of the plan, 0.2).
    for tighten, expected in ((None, 0.32), ("calibrated", 0.16)):
        constraint = {"index": 2, "limit": 3.0, "tighten": tighten}
        planner = CEMPlanner(ImaginationEnv(model, env.action_spec), 3, 2, 16, 4, constraint=constraint)
        agent = SafeMPCAgent(model, planner, steps=4)
        agent.planner.plan = lambda td: (torch.full((*td.batch_size, 1), 0.32),
                                         torch.full((*td.batch_size, 3, 1), 0.2))  # fmt: skip
        td = agent(env.reset())
        # Plain: the confident plan (2.4 <= 3) runs. Tightened: 2.4 + 1 > 3 fails, 0.16 (0.8 + 1 <= 3) passes.
        assert float(td[keys.ACTION]) == pytest.approx(expected)
        assert bool(td[keys.SAFE_MODE]) is (tighten is not None)
