import pytest
import torch
from tensordict import TensorDict

from rssm_mpc import RSSM, keys
from rssm_mpc.models import sample_one_hot
from rssm_mpc.models.fused import class_sampler

OBS, ACT = 3, 2


def small(**kw):
    return RSSM(OBS, ACT, det_size=8, num_categoricals=3, num_classes=4, hidden_size=16, **kw)


def test_defaults_are_the_reference_sizes():
    m = RSSM(3, 1)
    assert (m.det_size, m.num_categoricals, m.num_classes, m.stoch_size) == (128, 16, 16, 256)
    assert m.gru.hidden_size == 128


@pytest.mark.parametrize("batch", [1, 3, (2, 5)])
def test_step_shapes(batch):
    m = small()
    h, s = m.initial_state(batch)
    lead = (batch,) if isinstance(batch, int) else batch
    assert h.shape == (*lead, 8) and s.shape == (*lead, 12)
    obs = torch.randn(*lead, OBS)
    s, probs, logits = m.posterior(h, obs)
    assert s.shape == (*lead, 12) and probs.shape == (*lead, 3, 4) and logits.shape == (*lead, 3, 4)
    assert torch.allclose(probs.sum(-1), torch.ones(()))
    assert torch.allclose(logits.exp(), probs, atol=1e-6)
    h2 = m.sequence_step(h, s, torch.randn(*lead, ACT))
    assert h2.shape == h.shape
    s2, _, _ = m.prior(h2)
    assert s2.shape == s.shape
    assert m.reward(h2, s2, torch.randn(*lead, ACT)).shape == (*lead, 1)
    assert m.decode(h2, s2).shape == (*lead, OBS)


def test_stochastic_state_is_one_hot_per_categorical():
    m = small()
    h, _ = m.initial_state(7)
    s = m.prior(h).sample.view(7, 3, 4)
    assert torch.equal(s.sum(-1), torch.ones(7, 3))
    assert set(s.unique().tolist()) <= {0.0, 1.0}


def test_unimix_keeps_every_class_possible():
    m = small(unimix=0.01)
    with torch.no_grad():
        m.prior_net[-1].bias.fill_(0)
        m.prior_net[-1].bias[0] = 50.0  # nearly deterministic before the mix
    h, _ = m.initial_state(2)
    probs = m.prior(h).probs
    assert float(probs.detach().min()) >= 0.01 / 4 - 1e-7


@pytest.mark.parametrize("n,horizon", [(1, 1), (5, 4)])
def test_imagine_shapes(n, horizon):
    m = small()
    h, s = m.initial_state(n)
    out = m.imagine(h, s, torch.randn(n, horizon, ACT))
    assert out["obs_preds"].shape == (n, horizon, OBS)
    assert out["reward_preds"].shape == (n, horizon, 1)
    assert out["det_states"].shape == (n, horizon, 8)
    assert out["stoch_states"].shape == (n, horizon, 12)
    assert "obs_preds" not in m.imagine(h, s, torch.randn(n, horizon, ACT), decode=False)


def test_imagine_matches_the_single_steps():
    """imagine = reward(z_k, a_k), then h_{k+1} = step, s_{k+1} = prior mode."""
    m = small()
    h, s = m.initial_state(2)
    s = m.posterior(h, torch.randn(2, OBS), sample=False).sample
    actions = torch.randn(2, 3, ACT)
    out = m.imagine(h, s, actions, sample=False)
    for k in range(3):
        assert torch.allclose(out["reward_preds"][:, k], m.reward(h, s, actions[:, k]))
        h = m.sequence_step(h, s, actions[:, k])
        s = m.prior(h, sample=False).sample
        assert torch.allclose(out["det_states"][:, k], h)
        assert torch.allclose(out["obs_preds"][:, k], m.decode(h, s))


def test_normalisation_is_applied_inside():
    m = small()
    h, s = m.initial_state(4)
    before = m.decode(h, s)
    m.set_normalization(torch.full((OBS,), 2.0), torch.full((OBS,), 3.0), -5.0, 4.0)
    assert torch.allclose(m.decode(h, s), before * 3.0 + 2.0, atol=1e-6)
    with pytest.raises(ValueError, match="obs_scale"):
        m.set_normalization(torch.zeros(OBS), torch.zeros(OBS))


@pytest.mark.parametrize("name", ["det_size", "num_categoricals", "num_classes", "hidden_size", "obs_dim"])
@pytest.mark.parametrize("value", [0, -3])
def test_non_positive_sizes_are_rejected(name, value):
    kwargs = dict(obs_dim=3, action_dim=1)
    kwargs[name] = value
    with pytest.raises(ValueError, match=name):
        RSSM(**kwargs)


def test_sample_one_hot_frequencies_and_gradient():
    probs = torch.tensor([0.1, 0.2, 0.7]).expand(20000, 3)
    freq = sample_one_hot(probs).mean(0)
    assert torch.allclose(freq, probs[0], atol=0.02)
    logits = torch.randn(4, 3, requires_grad=True)
    sample = sample_one_hot(logits.softmax(-1))
    (sample * torch.arange(3.0)).sum().backward()
    assert logits.grad is not None and logits.grad.abs().sum() > 0
    assert torch.equal(sample_one_hot(torch.tensor([[0.2, 0.5, 0.3]]), sample=False), torch.tensor([[0.0, 1.0, 0.0]]))


def test_tensordict_modules_read_and_write_documented_keys():
    m = small()
    h, _ = m.initial_state(5)
    td = TensorDict({keys.DET_STATE: h, keys.OBSERVATION: torch.randn(5, OBS), keys.ACTION: torch.randn(5, ACT)}, [5])
    m.posterior_module()(td)
    assert td[keys.STOCH_STATE].shape == (5, 12) and td[keys.POSTERIOR_LOGITS].shape == (5, 12)
    m.reward_module()(td)
    assert td[keys.REWARD].shape == (5, 1)
    m.decoder_module()(td)
    assert td[keys.RECO_OBSERVATION].shape == (5, OBS)
    old_h = td[keys.DET_STATE].clone()
    m.transition_module()(td)
    assert not torch.equal(td[keys.DET_STATE], old_h)
    m.prior_module()(td)
    assert td[keys.PRIOR_LOGITS].shape == (5, 12)
    # The modules share the model's parameters (no copies).
    assert m.posterior_module().module.rssm is m


@pytest.mark.parametrize("decode", [True, False])
def test_no_grad_imagine_matches_the_generic_loop(decode):
    from rssm_mpc.models.base import LatentDynamicsModel

    m = small()
    h = torch.randn(3, 4, 8)
    s = m.prior(h, sample=False).sample.detach()
    actions = torch.randn(3, 4, 6, ACT)
    generic = LatentDynamicsModel.imagine(m, h, s, actions, sample=False, decode=decode)
    with torch.no_grad():
        fast = m.imagine(h, s, actions, sample=False, decode=decode)
    assert set(fast) == set(generic)
    for key in generic:
        assert fast[key].shape == generic[key].shape
        assert torch.allclose(fast[key], generic[key].detach(), atol=1e-5), key


def test_reward_only_imagination_gives_the_same_rewards():
    m = small()
    h = torch.randn(5, 8)
    s = m.prior(h, sample=False).sample.detach()
    actions = torch.randn(5, 3, ACT)
    with torch.no_grad():
        full = m.imagine(h, s, actions, sample=False)
        rewards_only = m.imagine(h, s, actions, sample=False, states=False)
    assert set(rewards_only) == {"reward_preds"}
    assert torch.allclose(full["reward_preds"], rewards_only["reward_preds"])


@pytest.mark.parametrize("activation", ["elu", "silu"])
@pytest.mark.parametrize("start_shape", [(3, 4), (3, 1)])
def test_fused_sampled_imagination_matches_the_generic_loop(activation, start_shape):
    """Same random stream, same draws: the fused loop samples exactly what the single steps sample.

    A ``[3, 1]`` start broadcast against ``[3, 4]`` action sequences is the planner's case.
    """
    from rssm_mpc.models.base import LatentDynamicsModel

    m = RSSM(
        obs_dim=OBS,
        action_dim=ACT,
        det_size=8,
        num_categoricals=3,
        num_classes=4,
        hidden_size=16,
        activation=activation,
    )
    h = torch.randn(*start_shape, 8)
    s = m.prior(h, sample=True).sample.detach()
    actions = torch.randn(3, 4, 6, ACT)
    torch.manual_seed(1)
    generic = LatentDynamicsModel.imagine(m, h, s, actions, sample=True)
    torch.manual_seed(1)
    with torch.no_grad():
        fast = m.imagine(h, s, actions, sample=True)
    for key in generic:
        assert fast[key].shape == generic[key].shape == (3, 4, 6, generic[key].shape[-1])
        assert torch.allclose(fast[key], generic[key].detach(), atol=1e-5), key


def _fused_draws(m, logits, sample=True, safe_exp=False):
    """Classes ``[rows, C]`` the fused loop's sampler draws from model-order logits ``[rows, C * K]``."""
    rows, cats, classes = logits.shape[0], m.num_categoricals, m.num_classes
    weights = m.fast_path.weights(m.fused_layers(), torch.float32)
    uniforms = torch.empty(1, rows, cats).uniform_(0.0, 1.0 / (1.0 - m.unimix))
    buffer, sampler = class_sampler(weights, rows, uniforms, sample, safe_exp, logits.device)
    buffer.copy_(logits.view(rows, cats, classes).permute(2, 1, 0).reshape(classes * cats, rows))
    out = torch.empty(rows, cats, dtype=torch.long)
    sampler(0, out)
    return out - weights.offsets


def test_fused_sampling_draws_the_mixture_probabilities():
    m = RSSM(obs_dim=OBS, action_dim=ACT, num_categoricals=2, num_classes=4, unimix=0.1)
    # Ordinary logits, and extreme ones (which need the max-subtraction).
    logits = torch.tensor([[0.0, 1.0, 2.0, -1.0, 300.0, 299.0, -300.0, 0.0]]).expand(40000, 8).clone()
    probs = 0.9 * logits[0].view(2, 4).softmax(-1) + 0.1 / 4
    counts = torch.nn.functional.one_hot(_fused_draws(m, logits), 4).float().mean(0)
    assert torch.allclose(counts, probs, atol=0.01)
    ordinary = logits[:, :4].repeat(1, 2)
    counts = torch.nn.functional.one_hot(_fused_draws(m, ordinary, safe_exp=True), 4).float().mean(0)
    assert torch.allclose(counts, (0.9 * ordinary[0].view(2, 4).softmax(-1) + 0.1 / 4), atol=0.01)
    assert torch.equal(_fused_draws(m, logits[:1], sample=False), torch.tensor([[2, 0]]))


def test_fused_imagination_rejects_start_states_that_do_not_broadcast():
    m = small()
    with torch.no_grad(), pytest.raises(ValueError, match="broadcast"):
        m.imagine(torch.zeros(2, 8), torch.zeros(2, 12), torch.zeros(3, 5, ACT))


def test_logit_bound_holds_over_the_state_cube():
    """The bound that lets the fused loop skip the soft-max's max-subtraction really bounds the logits."""
    m = RSSM(obs_dim=OBS, action_dim=ACT, det_size=8, num_categoricals=3, num_classes=4, hidden_size=16)
    weights = m.fast_path.weights(m.fused_layers(), torch.float32)
    w1, b1, w2, b2 = weights.bound
    bound = float((w2 @ (w1 + b1).clamp_min(1.0) + b2).max())
    with torch.no_grad():
        logits = m.prior_net(torch.rand(20000, 8) * 2 - 1)
    assert logits.abs().max() <= bound
    assert weights.logits_bounded(torch.zeros(1, 8), limit=bound + 1e-3)
    assert not weights.logits_bounded(torch.zeros(1, 8), limit=bound - 1e-3)
    assert not weights.logits_bounded(torch.full((1, 8), float("nan")))


def test_termination_head_in_every_imagination_path():
    from rssm_mpc.models.base import LatentDynamicsModel

    m = RSSM(OBS, ACT, det_size=8, num_categoricals=3, num_classes=4, hidden_size=16, termination=True)
    h = torch.randn(3, 1, 8)
    s = m.prior(h, sample=False).sample.detach()
    actions = torch.randn(3, 4, 5, ACT)
    generic = LatentDynamicsModel.imagine(m, h, s, actions, sample=False)
    with torch.no_grad():
        fast = m.imagine(h, s, actions, sample=False, states=False)
    assert generic["termination_logits"].shape == fast["termination_logits"].shape == (3, 4, 5, 1)
    assert torch.allclose(fast["termination_logits"], generic["termination_logits"].detach(), atol=1e-5)
    assert m.termination_logit(h[:, 0], s[:, 0], actions[:, 0, 0]).shape == (3, 1)
    with pytest.raises(NotImplementedError):
        small().termination_logit(h[:, 0], s[:, 0], actions[:, 0, 0])


@pytest.mark.parametrize("states", [True, False])
def test_bfloat16_products_stay_close_to_float32(states):
    """``fast_path.matmul_dtype=bfloat16`` lowers only the products: same keys and shapes,
    values within bfloat16's precision."""
    m = RSSM(OBS, ACT, det_size=16, num_categoricals=4, num_classes=4, hidden_size=32, termination=True)
    h = torch.randn(2, 1, 16) * 0.5
    s = m.prior(h, sample=False).sample.detach()
    actions = torch.randn(2, 6, 5, ACT)
    with torch.no_grad():
        exact = m.imagine(h, s, actions, sample=False, states=states)
        m.fast_path.matmul_dtype = torch.bfloat16
        low = m.imagine(h, s, actions, sample=False, states=states)
    assert set(low) == set(exact)
    for key in exact:
        assert low[key].dtype == torch.float32 and low[key].shape == exact[key].shape, key
    assert torch.allclose(low["reward_preds"][..., 0, :], exact["reward_preds"][..., 0, :], atol=0.02)
    if states:
        assert torch.allclose(low["det_states"][..., 0, :], exact["det_states"][..., 0, :], atol=0.02)


@pytest.mark.parametrize("start_shape", [(5, 4), (5, 1), (4,)])
@pytest.mark.parametrize("states", [True, False])
def test_chunked_imagination_draws_what_one_pass_draws(start_shape, states):
    """A CPU batch split into chunks (to stay in cache) gives the same samples and values as one pass."""
    m = RSSM(OBS, ACT, det_size=8, num_categoricals=3, num_classes=4, hidden_size=16, termination=True)
    h = torch.randn(*start_shape, 8) * 0.5
    s = m.prior(h, sample=True).sample.detach()
    actions = torch.randn(5, 4, 6, ACT)
    with torch.no_grad():
        torch.manual_seed(2)
        whole = m.imagine(h, s, actions, states=states)
        m.fast_path.chunk_rows = 8  # two of the five first-dimension entries (4 rows each) per chunk
        torch.manual_seed(2)
        chunked = m.imagine(h, s, actions, states=states)
    assert set(chunked) == set(whole)
    for key in whole:
        assert chunked[key].shape == whole[key].shape, key
        assert torch.allclose(chunked[key], whole[key], atol=1e-5), key


@pytest.mark.parametrize("chunk_rows", [None, 8])
def test_fused_kernel_writes_states_into_given_views(chunk_rows):
    """``out=`` (an ensemble's joint states): the states land in the given slices of a larger buffer, over
    whatever was there, and everything equals the kernel's own outputs, draw for draw."""
    m = RSSM(OBS, ACT, det_size=8, num_categoricals=3, num_classes=4, hidden_size=16, termination=True)
    if chunk_rows is not None:
        m.fast_path.chunk_rows = chunk_rows  # two of the five first-dimension entries per chunk
    h = torch.randn(5, 1, 8) * 0.5
    s = m.prior(h, sample=True).sample.detach()
    actions = torch.randn(5, 4, 6, ACT)
    det, stoch = torch.full((5, 4, 6, 8 + 3 + 8), 7.0), torch.full((5, 4, 6, 2 + 12 + 1), 7.0)
    views = det[..., 3:11], stoch[..., 2:14]
    with torch.no_grad():
        torch.manual_seed(4)
        own = m.imagine(h, s, actions)
        torch.manual_seed(4)
        got = m.fast_path(m.fused_layers(), h, s, actions, out=views)
        with pytest.raises(ValueError, match="out= must be of shapes"):
            m.fast_path(m.fused_layers(), h, s, actions, out=(det[..., :8], stoch))
    assert set(got) == set(own)
    for key in own:
        assert torch.equal(got[key], own[key]), key
    assert got["det_states"].data_ptr() == views[0].data_ptr()
    assert got["stoch_states"].data_ptr() == views[1].data_ptr()
    assert torch.equal(det[..., 3:11], own["det_states"]) and torch.equal(stoch[..., 2:14], own["stoch_states"])
    assert bool((det[..., :3] == 7).all() and (det[..., 11:] == 7).all() and (stoch[..., :2] == 7).all())
    assert bool((stoch[..., 14:] == 7).all())


def test_fast_imagine_switch_and_its_former_name():
    """``fast_imagine = False`` (or ``fast_path.enabled = False``, its former name) runs the generic rollout:
    the fused kernel packs nothing, and the rollout is the same."""
    m = small()
    h = torch.randn(2, 1, 8).tanh()
    s = m.prior(h, sample=False).sample.detach()
    actions = torch.randn(2, 3, 4, ACT)
    with torch.no_grad():
        fused = m.imagine(h, s, actions, sample=False)
        m.fast_path.refresh()
        m.fast_path.enabled = False
        assert m.fast_imagine is False and m.fast_path.layers() is None
        generic = m.imagine(h, s, actions, sample=False)
        assert m.fast_path._cache is None
        m.fast_imagine = True
        assert m.fast_path.enabled and m.fast_path.layers() is not None
    for key in fused:
        assert torch.allclose(fused[key], generic[key], atol=1e-5), key


@pytest.mark.parametrize("batch", [(0,), (5, 0), (0, 3)])
def test_empty_batches_imagine_empty_rollouts(batch):
    m = small()
    with torch.no_grad():
        out = m.imagine(torch.zeros(*batch, 8), torch.zeros(*batch, 12), torch.zeros(*batch, 5, ACT))
    assert out["reward_preds"].shape == (*batch, 5, 1) and out["obs_preds"].shape == (*batch, 5, OBS)


def test_fused_weight_cache_follows_updates_and_stays_out_of_pickles():
    """Optimiser steps and replaced layers refresh the cache; a pickled model does not carry it."""
    import pickle

    from rssm_mpc.models.base import LatentDynamicsModel

    m = small()
    h = torch.randn(4, 8) * 0.5
    s = m.prior(h, sample=False).sample.detach()
    actions = torch.randn(4, 5, ACT)

    def gap():
        with torch.no_grad():
            fast = m.imagine(h, s, actions, sample=False)["reward_preds"]
        exact = LatentDynamicsModel.imagine(m, h, s, actions, sample=False)["reward_preds"].detach()
        return float((fast - exact).abs().max() / exact.abs().max().clamp_min(1.0))

    assert gap() < 1e-5
    optimiser = torch.optim.SGD(m.parameters(), lr=0.5)
    m.imagine(h, s, actions, sample=False)["reward_preds"].sum().backward()
    optimiser.step()
    assert gap() < 1e-5
    m.prior_net[0] = torch.nn.Linear(8, 16)
    m.gru = torch.nn.GRUCell(16, 8)
    assert gap() < 1e-5
    with torch.no_grad():
        # Writes through .data bypass the version counter: the cache (a copy of these) needs the explicit refresh.
        m.prior_net[2].weight.data.mul_(3.0)
        m.gru.weight_hh.data.mul_(3.0)
    assert gap() > 1e-3
    m.refresh_fused_weights()
    assert gap() < 1e-5
    assert "_fast_path" not in pickle.loads(pickle.dumps(m)).__dict__


def test_fused_kernel_packs_layers_by_role_and_falls_back_when_they_are_not_in_its_form():
    """A deeper reward head is packed (any number of hidden layers); a prior of another depth, or another
    activation, runs the generic rollout instead of a silently wrong kernel: the same values either way."""
    from rssm_mpc.models.base import LatentDynamicsModel

    m = small()
    h = torch.randn(4, 8) * 0.5
    s = m.prior(h, sample=False).sample.detach()
    actions = torch.randn(4, 5, ACT)
    act = type(m.reward_net[1])

    def agree():
        with torch.no_grad():
            fast = m.imagine(h, s, actions, sample=False)["reward_preds"]
        exact = LatentDynamicsModel.imagine(m, h, s, actions, sample=False)["reward_preds"].detach()
        return torch.allclose(fast, exact, atol=1e-5)

    width = m.reward_net[0].out_features
    m.reward_net = torch.nn.Sequential(*m.reward_net[:-1], torch.nn.Linear(width, width), act(), m.reward_net[-1])
    assert m.fused_layers() is not None and len(m.fused_layers().reward_hidden) == 2
    assert agree()
    m.reward_net[1] = torch.nn.Tanh()  # not the configured activation
    assert m.fused_layers() is None and agree()
    m.reward_net[1] = act()
    m.prior_net = torch.nn.Sequential(*m.prior_net[:2], torch.nn.Linear(width, width), act(), m.prior_net[2])
    assert m.fused_layers() is None and agree()


def _generic_observe(m, *args, **kwargs):
    from rssm_mpc.models.base import LatentDynamicsModel

    return LatentDynamicsModel.observe(m, *args, **kwargs)


@pytest.mark.parametrize("activation", ["elu", "silu", "relu", "tanh"])
@pytest.mark.parametrize("sample", [True, False])
def test_fast_filter_matches_the_generic_loop_in_values_samples_and_gradients(activation, sample):
    """The hand-written backward of the posterior filter: every output and every gradient (weights, embedding,
    start state, actions) equals autograd's through the generic loop, draw for draw, in float64."""
    torch.manual_seed(0)
    m = small(activation=activation).double()
    assert m.posterior_layers() is not None
    obs = torch.randn(5, 7, OBS, dtype=torch.float64)
    actions = torch.randn(5, 7, ACT, dtype=torch.float64, requires_grad=True)
    h0 = torch.randn(5, 8, dtype=torch.float64, requires_grad=True)
    shapes = {"det_states": (8,), "stoch_states": (12,), "posterior_probs": (3, 4), "posterior_logits": (3, 4)}
    weights = {k: torch.randn(5, 7, *shape, dtype=torch.float64) for k, shape in shapes.items()}
    inputs = [h0, actions, *m.parameters()]
    results = []
    for observe in (m.observe, lambda *a, **k: _generic_observe(m, *a, **k)):
        torch.manual_seed(1)
        out = observe(obs, actions, (h0, None), sample=sample)
        loss = sum((out[k] * w).sum() for k, w in weights.items())
        grads = torch.autograd.grad(loss, inputs, allow_unused=True)
        results.append((out, grads))
    (fast, fast_grads), (exact, exact_grads) = results
    for key in weights:
        assert torch.allclose(fast[key], exact[key], atol=1e-12), key
    for i, (a, b) in enumerate(zip(fast_grads, exact_grads)):
        assert (a is None) == (b is None), i
        if b is not None:
            assert torch.allclose(a, b, atol=1e-10, rtol=1e-8), i


def test_fast_filter_edge_cases_and_fallback():
    """One step (no transition), more actions than observations, the no-gradient path's exact one-hots; a
    posterior of another depth filters with the generic loop (same values)."""
    torch.manual_seed(0)
    m = small()
    obs = torch.randn(3, 6, OBS)
    actions = torch.randn(3, 9, ACT)
    for horizon in (1, 6):
        torch.manual_seed(2)
        fast = m.observe(obs[:, :horizon], actions)
        torch.manual_seed(2)
        exact = _generic_observe(m, obs[:, :horizon], actions)
        for key in fast:
            assert fast[key].shape == exact[key].shape
            assert torch.allclose(fast[key], exact[key], atol=1e-6), key
        sum(v.sum() for v in fast.values()).backward()  # differentiable at one step too
    with torch.no_grad():
        s = m.observe(obs, actions)["stoch_states"]
    assert set(s.unique().tolist()) <= {0.0, 1.0} and torch.equal(s.view(3, 6, 3, 4).sum(-1), torch.ones(3, 6, 3))
    with pytest.raises(ValueError, match="actions"):
        m.observe(obs, actions[:, :3])
    width = m.posterior_net[0].out_features
    act = type(m.posterior_net[1])
    deeper = (*m.posterior_net[:2], torch.nn.Linear(width, width), act(), m.posterior_net[2])
    m.posterior_net = torch.nn.Sequential(*deeper)
    assert m.posterior_layers() is None
    torch.manual_seed(3)
    fast = m.observe(obs, actions)
    torch.manual_seed(3)
    exact = _generic_observe(m, obs, actions)
    assert all(torch.equal(fast[k], exact[k]) for k in fast)
