"""Planning over a world model of torchrl's own DreamerV3 parts, and torchrl's losses on our RSSM."""

import doctest
import re
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs.utils import check_env_specs
from torchrl.objectives import DreamerV3ModelLoss, WorldModelLoss

import rssm_mpc.models.torchrl_world_models as torchrl_world_models
from rssm_mpc import RSSM, keys
from rssm_mpc.envs import ImaginationEnv
from rssm_mpc.models import CartPoleOracle, DreamerV3SequenceView, dreamer_v3_world_model
from rssm_mpc.planners import (
    CEMGradientPlanner,
    CEMPlanner,
    GradientPlanner,
    ICEMPlanner,
    MPPIPlanner,
    RandomShootingPlanner,
)

API_DOC = Path(__file__).resolve().parents[2] / "docs" / "api.md"
SECTION = "## Planning over torchrl's own world models"
OBS, ACT, STOCH, DET, BINS = 3, 1, 2 * 4, 8, 15
SPEC = Bounded(-2.0, 2.0, shape=(ACT,))
PLANNERS = {
    "cem": (CEMPlanner, dict(optim_steps=2, num_candidates=16, top_k=3)),
    "icem": (ICEMPlanner, dict(optim_steps=2, num_candidates=16, top_k=3)),
    "mppi": (MPPIPlanner, dict(optim_steps=2, num_candidates=16, top_k=4)),
    "random_shooting": (RandomShootingPlanner, dict(num_candidates=16)),
    "gradient": (GradientPlanner, dict(optim_steps=2, num_candidates=3)),
    "cem_gradient": (CEMGradientPlanner, dict(optim_steps=2, num_candidates=8, top_k=2)),
}


def tiny(**kw):
    sizes = dict(det_size=DET, num_categoricals=2, num_classes=4, hidden_size=8, mlp_depth=1, reward_bins=BINS)
    return dreamer_v3_world_model(OBS, ACT, **{**sizes, **kw})


def observed(parts, obs, init=True):
    """The posterior latent state of ``obs`` (an episode's first observation when ``init``)."""
    batch = obs.shape[:1]
    td = parts.latent_spec.zero(batch).update(
        {
            keys.OBSERVATION: obs,
            keys.PREVIOUS_ACTION: torch.zeros(*batch, ACT),
            "is_init": torch.full((*batch, 1), init),
        }
    )
    with torch.no_grad():
        return parts.world_model.encode(td).select("state", "belief")


def window(batch=4, horizon=5, termination=False):
    """A ``[B, T]`` window in torchrl's layout, with a reward the observation and action explain."""
    torch.manual_seed(0)
    obs = torch.randn(batch, horizon + 1, OBS)
    action = torch.rand(batch, horizon, ACT) * 4 - 2
    nxt = {keys.OBSERVATION: obs[:, 1:], keys.REWARD: obs[:, :-1, :1] * action}
    if termination:
        nxt[keys.TERMINATED] = obs[:, 1:, 1:2] > 1.0
    return TensorDict({keys.OBSERVATION: obs[:, :-1], keys.ACTION: action, keys.NEXT: nxt}, [batch, horizon])


def train(loss, data, steps=15, lr=1e-2):
    """``steps`` Adam steps on the summed ``loss_*`` terms; the totals before each step."""
    optimizer = torch.optim.Adam(loss.parameters(), lr=lr)
    totals = []
    for _ in range(steps):
        out = loss(data)
        terms = out[0] if isinstance(out, tuple) else out
        total = sum(value.sum() for key, value in terms.items() if key.startswith("loss_"))
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        totals.append(float(total.detach()))
    return totals


@pytest.mark.parametrize("name", list(PLANNERS))
def test_every_planner_plans_over_torchrl_dreamer_v3_world_model(name):
    torch.manual_seed(0)
    parts = tiny()
    env = ImaginationEnv(parts.world_model, SPEC, latent_spec=parts.latent_spec)
    cls, kwargs = PLANNERS[name]
    planner = cls(env, planning_horizon=4, **kwargs)
    start = observed(parts, torch.randn(3, OBS))
    with torch.no_grad():
        action = planner(start.clone())[keys.ACTION]
    assert action.shape == (3, ACT) and SPEC.is_in(action) and torch.isfinite(action).all()
    assert planner.imagined_steps > 0


def test_imagination_steps_the_prior_and_depends_on_the_start_state():
    torch.manual_seed(0)
    parts = tiny(recurrent_model="block_gru", num_blocks=2)
    env = ImaginationEnv(parts.world_model, SPEC, latent_spec=parts.latent_spec)
    check_env_specs(env)
    assert env.observation_spec["state"].shape == (STOCH,) and env.observation_spec["belief"].shape == (DET,)
    a, b = observed(parts, torch.randn(2, OBS)), observed(parts, 3 * torch.randn(2, OBS))
    actions = torch.rand(2, 6, 5, ACT) * 4 - 2  # [B, N candidates, H, act], as a planner asks
    with torch.no_grad():
        torch.manual_seed(1)
        fast = env.imagine(a.unsqueeze(1).expand(2, 6), actions)
        torch.manual_seed(1)
        again = env.imagine(a.unsqueeze(1).expand(2, 6), actions)
        torch.manual_seed(1)
        other = env.imagine(b.unsqueeze(1).expand(2, 6), actions)
    reward = fast[keys.NEXT, keys.REWARD]
    assert reward.shape == (2, 6, 5, 1) and torch.isfinite(reward).all()
    assert fast[keys.NEXT, "state"].reshape(2, 6, 5, 2, 4).sum(-1).eq(1).all()  # one-hot prior draws
    assert torch.equal(reward, again[keys.NEXT, keys.REWARD])
    assert not torch.allclose(reward, other[keys.NEXT, keys.REWARD])
    # The batched fast path and torchrl's rollout give the same imagined rewards.
    first = actions[:, 0]
    with torch.no_grad():
        torch.manual_seed(2)
        fast = env.imagine(a, first)
        torch.manual_seed(2)
        policy = _Replay(first)
        slow = env.rollout(5, policy, tensordict=env.reset(a.clone()), auto_reset=False)
    assert torch.allclose(fast[keys.NEXT, keys.REWARD], slow[keys.NEXT, keys.REWARD], atol=1e-6)


class _Replay:
    """A policy replaying ``[B, H, act]`` actions step by step."""

    def __init__(self, actions):
        self.actions, self.step = actions, 0

    def __call__(self, td):
        td.set(keys.ACTION, self.actions[:, self.step])
        self.step += 1
        return td


def test_mpc_step_plans_from_the_posterior_of_the_observation():
    torch.manual_seed(0)
    parts = tiny()
    env = ImaginationEnv(parts.world_model, SPEC, latent_spec=parts.latent_spec)
    planner = CEMPlanner(env, planning_horizon=4, optim_steps=2, num_candidates=16, top_k=3)
    obs = torch.randn(2, OBS)
    start = observed(parts, obs)
    assert start["state"].reshape(2, 2, 4).sum(-1).eq(1).all()
    # An episode start discards the previous latent state and action.
    with torch.no_grad():
        stale = parts.latent_spec.rand((2,)).update(
            {keys.OBSERVATION: obs, keys.PREVIOUS_ACTION: torch.ones(2, ACT), "is_init": torch.ones(2, 1, dtype=bool)}
        )
        assert torch.allclose(parts.world_model.encode(stale)["belief"], start["belief"])

    def plan(latent):
        torch.manual_seed(3)
        with torch.no_grad():
            return planner(latent.clone())[keys.ACTION]

    first = plan(start)
    assert torch.equal(first, plan(start))
    assert not torch.allclose(first, plan(observed(parts, obs + 2.0)))
    # The next step filters the next observation from this latent state and the executed action.
    step = {keys.OBSERVATION: torch.randn(2, OBS), keys.PREVIOUS_ACTION: first, "is_init": torch.zeros(2, 1).bool()}
    nxt = start.clone().update(step)
    grid = nxt.unsqueeze(0).expand(3, 2).clone()  # the same step, for a [3, 2] batch
    with torch.no_grad():
        belief = parts.world_model.encode(nxt)["belief"]
    assert not torch.allclose(belief, start["belief"])
    assert SPEC.is_in(plan(nxt.select("state", "belief")))
    # Observations of any batch shape are filtered alike (torch.nn.GRUCell itself takes one batch dimension).
    with torch.no_grad():
        assert torch.allclose(parts.world_model.encode(grid)["belief"], belief.expand(3, 2, DET), atol=1e-6)


def test_continue_head_ends_imagined_episodes():
    torch.manual_seed(0)
    parts = tiny(continue_head=True)
    env = ImaginationEnv(parts.world_model, SPEC, latent_spec=parts.latent_spec)
    check_env_specs(env)
    with torch.no_grad():
        out = env.imagine(observed(parts, torch.randn(4, OBS)), torch.zeros(4, 6, ACT))
    done, terminated = out[keys.NEXT, keys.DONE], out[keys.NEXT, keys.TERMINATED]
    assert done.dtype == torch.bool and done.shape == (4, 6, 1) and torch.equal(done, terminated)
    planner = CEMPlanner(env, planning_horizon=4, optim_steps=2, num_candidates=16, top_k=3)
    with torch.no_grad():
        assert SPEC.is_in(planner(observed(parts, torch.randn(4, OBS)))[keys.ACTION])


def test_dreamer_v3_model_loss_trains_the_world_model_the_planner_uses():
    torch.manual_seed(0)
    parts = tiny(continue_head=True)
    data = window(termination=True).update(parts.latent_spec.zero((4, 5)))
    loss = DreamerV3ModelLoss(parts.loss_model, num_reward_bins=BINS, free_bits=0.0, lambda_continue=1.0)
    loss.set_keys(pixels="observation", reco_pixels="reco_observation")
    terms, _ = loss(data.clone())
    assert set(terms.keys()) == {"loss_model_kl", "loss_model_reco", "loss_model_reward", "loss_model_continue"}
    env = ImaginationEnv(parts.world_model, SPEC, latent_spec=parts.latent_spec)
    start, actions = observed(parts, torch.randn(3, OBS)), torch.zeros(3, 4, ACT)

    def imagined():
        torch.manual_seed(5)
        with torch.no_grad():
            return env.imagine(start, actions)[keys.NEXT, keys.REWARD]

    before = imagined()
    totals = train(loss, data)
    assert totals[-1] < 0.8 * totals[0], totals
    assert not torch.allclose(before, imagined())  # the planning world model shares the trained parameters


def test_dreamer_v3_model_loss_trains_every_part_of_our_rssm():
    torch.manual_seed(0)
    model = RSSM(OBS, ACT, det_size=8, num_categoricals=3, num_classes=4, hidden_size=16, termination=True)
    loss = DreamerV3ModelLoss(DreamerV3SequenceView(model), reward_two_hot=False, free_bits=0.0, lambda_continue=1.0)
    loss.set_keys(pixels="observation", reco_pixels="reco_observation")
    data = window(termination=True)
    terms, out = loss(data.clone())
    assert out[keys.NEXT, keys.PRIOR_LOGITS].shape == (4, 5, 3, 4)
    assert out[keys.NEXT, "reco_observation"].shape == (4, 5, OBS)
    sum(value.sum() for value in terms.values()).backward()
    untrained = [name for name, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert untrained == []
    model.zero_grad()
    totals = train(loss, data)
    assert totals[-1] < 0.9 * totals[0], totals


def test_dreamer_v3_model_loss_needs_reward_logits_for_its_two_hot_reward():
    loss = DreamerV3ModelLoss(DreamerV3SequenceView(RSSM(OBS, ACT, det_size=8, hidden_size=8)))
    loss.set_keys(pixels="observation", reco_pixels="reco_observation")
    with pytest.warns(DeprecationWarning), pytest.raises(ValueError, match="logits over 255 bins, got trailing dim 1"):
        loss(window())


def test_world_model_loss_trains_what_one_step_reaches_and_no_more():
    """What docs/api.md states about WorldModelLoss on our RSSM, measured."""
    torch.manual_seed(0)
    model = RSSM(OBS, ACT, det_size=8, num_categoricals=3, num_classes=4, hidden_size=16, termination=True)
    data = window(termination=True)
    with torch.no_grad():  # det_state h_t of each transition, from a filter pass
        h = model.observe(data[keys.OBSERVATION], data[keys.ACTION])["det_states"]
    transitions = data.set(keys.DET_STATE, h).reshape(-1)
    transitions[keys.NEXT, keys.DONE] = transitions[keys.NEXT, keys.TERMINATED]
    world_model = model.to_torchrl_world_model()
    loss = WorldModelLoss(world_model, losses=["reward", "reconstruction"])
    loss.set_keys(reconstructed_observation="reco_observation")
    sum(loss(transitions).values()).backward()
    untrained = {name.split(".")[0] for name, p in model.named_parameters() if p.grad is None}
    assert untrained == {"transition_in", "gru", "prior_net"}
    model.zero_grad()
    totals = train(loss, transitions)
    assert totals[-1] < 0.9 * totals[0], totals
    with pytest.raises(AttributeError, match="'NoneType' object has no attribute 'shape'"):
        WorldModelLoss(world_model, losses=["latent"])(transitions)
    done = WorldModelLoss(world_model, losses=["done"])(transitions)["loss_done"]
    assert not done.requires_grad


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(det_size=0), "det_size must be a positive int"),
        (dict(reward_bins=1), "reward_bins must be an int of at least 2"),
        (dict(unimix=1.0), r"unimix must be in \[0, 1\)"),
        (dict(mlp_depth=-1), "mlp_depth must be a non-negative int"),
        (dict(recurrent_model="lstm"), "recurrent_model must be 'gru' or 'block_gru'"),
        (dict(recurrent_model="block_gru", num_blocks=3), "det_size a multiple of num_blocks, got 8 and 3"),
    ],
)
def test_misuse_of_the_builder_says_what_is_wrong(kwargs, match):
    with pytest.raises(ValueError, match=match):
        tiny(**kwargs)


def test_misuse_of_the_sequence_view_says_what_is_wrong():
    with pytest.raises(TypeError, match="expected a LatentDynamicsModel, got Linear"):
        DreamerV3SequenceView(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="CartPoleOracle is not learned"):
        DreamerV3SequenceView(CartPoleOracle())
    view = DreamerV3SequenceView(RSSM(OBS, ACT, det_size=8, hidden_size=8))
    with pytest.raises(ValueError, match=r"reads \[B, T\] windows; got a tensordict of batch size \(20,\)"):
        view(window().reshape(-1))


def test_docstring_example_runs():
    result = doctest.testmod(torchrl_world_models, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0


def test_api_doc_section_examples_run():
    """The runnable examples of docs/api.md's section on torchrl's world models run as written."""
    section = API_DOC.read_text().split(SECTION, 1)
    assert len(section) == 2, f"docs/api.md has no section {SECTION!r}"
    section = re.split(r"\n## ", section[1], maxsplit=1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 2, "the section's examples: planning from the posterior, and training with the losses"
    for block in blocks:
        exec(compile(block, str(API_DOC), "exec"), {})
