"""The RSSM's posterior filter with a hand-written backward pass: the fast path of :meth:`RSSM.observe`.

Training the world model spends most of its time in one loop: for each of a
window's ``T`` steps, the GRU transition, the posterior's two layers and a
categorical draw, at a few dozen rows (the batch). At that size every step is
a chain of small operations, and autograd's bookkeeping (a graph node, saved
tensors and a gradient accumulation per operation and step, one small
weight-gradient product per layer and step) costs more than the arithmetic.
This module computes the same steps, draw for draw the same samples, as one
:class:`torch.autograd.Function`:

* the parts of the first layers that do not depend on the recurrence (the
  embedding's share of the posterior's input layer, the action's share of the
  transition's) are one product over all ``B x T`` rows, before the loop;
* the forward loop records no graph; it keeps the few activations the
  backward needs, in ``[T, B, *]`` buffers;
* the backward runs the recurrence in reverse with the closed-form
  derivatives of the GRU, the activation, the soft-max and the uniform mix,
  and leaves every weight gradient to one product over all ``B x T`` rows
  after the loop (instead of ``T`` small ones accumulated in place).

The categorical sample carries straight-through gradients to the
probabilities (as :func:`rssm_mpc.models.rssm.sample_one_hot` does); the log
probabilities are taken once, on the stacked probabilities, by the caller.

The layers are read by role through :meth:`RSSM.posterior_layers`; a model
whose networks are in another form filters with the generic loop of
:meth:`~rssm_mpc.models.LatentDynamicsModel.observe`.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from rssm_mpc.models.base import ACTIVATIONS


class PosteriorLayers(NamedTuple):
    """The layers the posterior filter uses, by role.

    Attributes:
        transition: ``[s, a] -> hidden`` input layer of the GRU.
        gru: the ``GRUCell``.
        posterior_hidden: ``[h, embed] -> hidden``.
        posterior_out: ``hidden -> logits`` (``num_categoricals * num_classes``).
        activation: the name of both hidden activations.
    """

    transition: nn.Linear
    gru: nn.GRUCell
    posterior_hidden: nn.Linear
    posterior_out: nn.Linear
    activation: str


def _activate(name: str, v: torch.Tensor) -> torch.Tensor:
    return ACTIVATIONS[name].function(v)


def _activation_derivative(name: str, v: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``act'(v)`` given the pre-activation ``v`` and the activation ``y = act(v)``."""
    if name == "elu":  # 1 where v > 0, else e^v = y + 1 (which is <= 1 exactly there)
        return (y + 1.0).clamp_(max=1.0)
    if name == "silu":
        sig = torch.sigmoid(v)
        return sig * (1.0 + v * (1.0 - sig))
    if name == "relu":
        return (v > 0).to(v.dtype)
    return 1.0 - y * y


def gru_input_bias(b_ih: torch.Tensor, b_hh: torch.Tensor) -> torch.Tensor:
    """The bias of a GRU's input product ``[3 det]`` when ``h``'s r and z products carry none: ``b_hh``'s r and z
    parts ride with the input's (only ``h``'s n product keeps its own, ``b_hh[2 det:]``, which ``r`` scales)."""
    det = b_hh.shape[-1] // 3
    return torch.cat([b_ih[: 2 * det] + b_hh[: 2 * det], b_ih[2 * det :]])


def gru_gates(rz_pre, i_n, h_n, rz_out=None, n_out=None) -> tuple[torch.Tensor, torch.Tensor]:
    """``torch.nn.GRUCell``'s gates from its products: ``(r|z, n)`` with ``r, z = σ(i_rz + h_rz)`` and ``n =
    tanh(i_n + r h_n)``; the new state is then ``(1 - z) n + z h``.

    ``rz_pre``: ``i_rz + h_rz`` ``[*, 2 det]``, biases included; ``i_n``, ``h_n``: the input's and ``h``'s n
    products, each with its bias. The gates go to ``rz_out`` and ``n_out``, or over ``rz_pre`` and ``i_n``.
    """
    rz = rz_pre.sigmoid_() if rz_out is None else torch.sigmoid(rz_pre, out=rz_out)
    r = rz[..., : h_n.shape[-1]]
    n = i_n.addcmul_(r, h_n) if n_out is None else torch.addcmul(i_n, r, h_n, out=n_out)
    return rz, n.tanh_()


def _gate_weights(w_ih, b_ih, w_hh, b_hh, hidden: int, det: int):
    """The GRU's two products as one: ``[x, h] @ wg + bg = [r|z pre-activations, i_n, h_n]`` (``[*, 4 det]``)."""
    wg = w_ih.new_zeros(hidden + det, 4 * det)
    wg[:hidden, : 3 * det] = w_ih.t()
    wg[hidden:, : 2 * det] = w_hh[: 2 * det].t()
    wg[hidden:, 3 * det :] = w_hh[2 * det :].t()
    return wg, torch.cat([gru_input_bias(b_ih, b_hh), b_hh[2 * det :]])


def _run(weights, embed, actions, h0, sample, unimix, num_categoricals, activation, straight_through):
    """The forward loop, time-major; returns the outputs and what the backward pass reads.

    Keys: ``h [T, B, det]``, ``s [T, B, stoch]``, ``probs [T, B, C, K]``; and
    ``p0`` (the soft-max before the uniform mix), ``v`` (the posterior's
    hidden pre-activation), ``u`` (the transition's), ``g`` (the GRU's
    ``[r|z, i_n, h_n]`` products), ``rz`` and ``n`` (its gates), the last four
    for steps ``1 .. T-1``.
    """
    w_t, b_t, w_ih, b_ih, w_hh, b_hh, w_p1, b_p1, w_p2, b_p2 = weights
    batch, horizon = embed.shape[:2]
    det, hidden, stoch = h0.shape[-1], w_p1.shape[0], w_p2.shape[0]
    num_classes = stoch // num_categoricals
    steps = max(horizon - 1, 0)
    # Parts of the first layers that do not depend on the recurrence: one product over all rows, time-major.
    pre_e = torch.addmm(b_p1, embed.transpose(0, 1).reshape(-1, embed.shape[-1]), w_p1[:, det:].t())
    pre_e = pre_e.view(horizon, batch, hidden)
    if actions.shape[1] < steps:
        raise ValueError(f"observe: {horizon} observations need at least {steps} actions, got {actions.shape[1]}")
    # a_t for t < T-1 (the last action is not needed for filtering).
    pre_a = torch.addmm(b_t, actions[:, :steps].transpose(0, 1).reshape(-1, actions.shape[-1]), w_t[:, stoch:].t())
    pre_a = pre_a.view(steps, batch, hidden)
    w_ts, w_ph, w_p2_t = w_t[:, :stoch].t(), w_p1[:, :det].t(), w_p2.t()
    wg, bg = _gate_weights(w_ih, b_ih, w_hh, b_hh, hidden, det)
    new = embed.new_empty
    out = dict(
        h=new(horizon, batch, det),
        s=embed.new_zeros(horizon, batch, num_categoricals, num_classes),
        probs=new(horizon, batch, num_categoricals, num_classes),
        p0=new(horizon, batch, num_categoricals, num_classes),
        v=new(horizon, batch, hidden),
        u=new(steps, batch, hidden),
        g=new(steps, batch, 4 * det),
        rz=new(steps, batch, 2 * det),
        n=new(steps, batch, det),
    )
    hs, ss, ps = out["h"], out["s"], out["probs"]
    # One uniform number per categorical and step, drawn at once (on a CPU the same numbers as one draw per step).
    noise = torch.rand(horizon, batch, num_categoricals, 1, device=embed.device, dtype=embed.dtype) if sample else None
    h = h0
    s = None
    for t in range(horizon):
        if t > 0:
            k = t - 1
            u = torch.addmm(pre_a[k], s, w_ts, out=out["u"][k])
            g = torch.addmm(bg, torch.cat([_activate(activation, u), h], -1), wg, out=out["g"][k])
            rz, n = gru_gates(g[:, : 2 * det], g[:, 2 * det : 3 * det], g[:, 3 * det :], out["rz"][k], out["n"][k])
            h = torch.add(n, (h - n).mul_(rz[:, det:]), out=hs[t])  # n + z (h - n), as GRUCell computes it
        else:
            hs[0] = h
        v = torch.addmm(pre_e[t], h, w_ph, out=out["v"][t])
        logits = torch.addmm(b_p2, _activate(activation, v), w_p2_t).view(batch, num_categoricals, num_classes)
        p0 = torch.softmax(logits, -1)
        out["p0"][t] = p0
        probs = torch.add(p0 * (1.0 - unimix), unimix / num_classes, out=ps[t]) if unimix > 0 else ps[t].copy_(p0)
        if sample:
            index = (probs.cumsum(-1) < noise[t]).sum(-1, keepdim=True).clamp_(max=num_classes - 1)
        else:
            index = probs.argmax(-1, keepdim=True)
        st = ss[t].scatter_(-1, index, 1.0)
        if straight_through:  # the value of one_hot + probs - probs.detach(), as the generic loop computes it
            st.add_(probs).sub_(probs)
        s = st.view(batch, stoch)
    out["s"] = ss.view(horizon, batch, stoch)
    return out


class _PosteriorFilter(torch.autograd.Function):
    @staticmethod
    def forward(ctx, settings, embed, actions, h0, *weights):
        sample, unimix, num_categoricals, activation = settings
        out = _run(weights, embed, actions, h0, sample, unimix, num_categoricals, activation, straight_through=True)
        ctx.settings = settings
        ctx.names = tuple(out)
        ctx.save_for_backward(embed, actions, *weights, *out.values())
        return (out["h"].transpose(0, 1).contiguous(), out["s"].transpose(0, 1).contiguous(),
                out["probs"].transpose(0, 1).contiguous())  # fmt: skip

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_h, g_s, g_p):
        _, unimix, num_categoricals, activation = ctx.settings
        embed, actions, *rest = ctx.saved_tensors
        weights = rest[:10]
        w_t, b_t, w_ih, b_ih, w_hh, b_hh, w_p1, b_p1, w_p2, b_p2 = weights
        sv = dict(zip(ctx.names, rest[10:]))
        hs, ss, p0 = sv["h"], sv["s"], sv["p0"]
        horizon, batch, det = hs.shape
        stoch, hidden = ss.shape[-1], w_p1.shape[0]
        num_classes = stoch // num_categoricals
        steps = horizon - 1
        # Everything that does not depend on the incoming gradient, for all steps at once.
        grad_out = [g.transpose(0, 1) for g in (g_s, g_p) if g is not None]
        g_sp = (grad_out[0] if len(grad_out) == 1 else grad_out[0] + grad_out[1].reshape(grad_out[0].shape)) \
            if grad_out else hs.new_zeros(horizon, batch, stoch)  # fmt: skip
        g_sp = g_sp.reshape(horizon, batch, num_categoricals, num_classes)
        p0_mixed = p0 * (1.0 - unimix) if unimix > 0 else p0
        y = _activate(activation, sv["v"])
        e_v = _activation_derivative(activation, sv["v"], y)
        rz, n, g = sv["rz"], sv["n"], sv["g"]
        r, z = rz[..., :det], rz[..., det:]
        x = _activate(activation, sv["u"])
        e_u = _activation_derivative(activation, sv["u"], x)
        c_n = (1.0 - z) * (1.0 - n * n)  # d h / d (n's pre-activation)
        c_z = (hs[:-1] - n) * z * (1.0 - z)  # d h / d (z's pre-activation)
        c_r = g[..., 3 * det :] * r * (1.0 - r)  # d (n's pre-activation) / d (r's pre-activation)
        g_h = None if g_h is None else g_h.transpose(0, 1)
        w_ts, w_ph, w_p2c = w_t[:, :stoch], w_p1[:, :det], w_p2
        wg, _ = _gate_weights(w_ih, b_ih, w_hh, b_hh, hidden, det)
        wg_t = wg.t()

        d_l = hs.new_empty(horizon, batch, num_categoricals, num_classes)  # gradient of the posterior's logits
        d_v = hs.new_empty(horizon, batch, hidden)  # ... of its hidden pre-activation
        d_g = hs.new_empty(steps, batch, 4 * det)  # ... of the GRU's [r|z, i_n, h_n] products
        d_u = hs.new_empty(steps, batch, hidden)  # ... of the transition's pre-activation
        dh = hs.new_zeros(batch, det)
        ds_next = None
        for t in reversed(range(horizon)):
            # s_t = one_hot + probs - probs.detach(): its gradient goes to the probabilities.
            dp = g_sp[t] if ds_next is None else g_sp[t] + ds_next.view(batch, num_categoricals, num_classes)
            dl = torch.mul(p0_mixed[t], dp - (dp * p0[t]).sum(-1, keepdim=True), out=d_l[t])
            dv = torch.mul(dl.view(batch, stoch) @ w_p2c, e_v[t], out=d_v[t])
            if g_h is not None:
                dh = dh + g_h[t]
            dh = dh.addmm_(dv, w_ph)
            if t == 0:
                break
            k = t - 1
            dg = d_g[k]
            da_n = torch.mul(dh, c_n[k], out=dg[:, 2 * det : 3 * det])
            torch.mul(da_n, c_r[k], out=dg[:, :det])
            torch.mul(dh, c_z[k], out=dg[:, det : 2 * det])
            torch.mul(da_n, r[k], out=dg[:, 3 * det :])
            dxh = dg @ wg_t
            dh = (dh * z[k]).add_(dxh[:, hidden:])
            du = torch.mul(dxh[:, :hidden], e_u[k], out=d_u[k])
            ds_next = du @ w_ts
        g_embed = g_h0 = None
        if ctx.needs_input_grad[1]:
            g_embed = (d_v.view(horizon * batch, hidden) @ w_p1[:, det:]).view(horizon, batch, -1).transpose(0, 1)
        if ctx.needs_input_grad[3]:
            g_h0 = dh
        grads, g_actions = _weight_gradients(weights, embed, actions, hs, ss, y, x, (d_v, d_l, d_u, d_g),
                                             ctx.needs_input_grad[2])  # fmt: skip
        return (None, g_embed, g_actions, g_h0, *grads)


def _weight_gradients(weights, embed, actions, hs, ss, y, x, deltas, action_grad: bool):
    """Every weight gradient as one product over all rows (and the actions' gradient): ``(grads, g_actions)``.

    ``deltas``: the gradients of the posterior's hidden pre-activation and logits, of the transition's
    pre-activation and of the GRU's products, for every step (``[T, B, *]``, the last two ``[T - 1, B, *]``).
    """
    d_v, d_l, d_u, d_g = deltas
    w_t = weights[0]
    horizon, batch, det = hs.shape
    stoch, hidden = ss.shape[-1], d_v.shape[-1]
    steps, rows = horizon - 1, horizon * batch
    flat_v, flat_l = d_v.view(rows, hidden), d_l.view(rows, stoch)
    g_actions = None
    grads = [None] * 10
    posterior_in = torch.cat([hs, embed.transpose(0, 1)], -1).view(rows, -1)
    grads[6], grads[7] = flat_v.t() @ posterior_in, flat_v.sum(0)
    grads[8], grads[9] = flat_l.t() @ y.view(rows, hidden), flat_l.sum(0)
    if steps:
        srows = steps * batch
        flat_u, flat_g = d_u.view(srows, hidden), d_g.view(srows, 4 * det)
        transition_in = torch.cat([ss[:-1], actions[:, :steps].transpose(0, 1)], -1).view(srows, -1)
        grads[0], grads[1] = flat_u.t() @ transition_in, flat_u.sum(0)
        d_gh = torch.cat([flat_g[:, : 2 * det], flat_g[:, 3 * det :]], -1)
        grads[2], grads[3] = flat_g[:, : 3 * det].t() @ x.reshape(srows, hidden), flat_g[:, : 3 * det].sum(0)
        grads[4], grads[5] = d_gh.t() @ hs[:-1].reshape(srows, det), d_gh.sum(0)
        if action_grad:
            g_actions = actions.new_zeros(actions.shape)
            g_actions[:, :steps] = (flat_u @ w_t[:, stoch:]).view(steps, batch, -1).transpose(0, 1)
    else:
        grads[:6] = [torch.zeros_like(w) for w in weights[:6]]
        if action_grad:
            g_actions = torch.zeros_like(actions)
    return grads, g_actions


def _weights(layers: PosteriorLayers) -> tuple[torch.Tensor, ...]:
    gru = layers.gru
    return (
        layers.transition.weight, layers.transition.bias,
        gru.weight_ih, gru.bias_ih, gru.weight_hh, gru.bias_hh,
        layers.posterior_hidden.weight, layers.posterior_hidden.bias,
        layers.posterior_out.weight, layers.posterior_out.bias,
    )  # fmt: skip


def filter_posterior(
    layers: PosteriorLayers,
    embed: torch.Tensor,
    actions: torch.Tensor,
    h0: torch.Tensor,
    sample: bool,
    unimix: float,
    num_categoricals: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Filter a window through the posterior: ``(h [B, T, det], s [B, T, stoch], probs [B, T, C, K])``.

    ``embed [B, T, embed]`` (the observations' embeddings), ``actions [B, T,
    action_dim]`` (``a_t`` follows ``o_t``; the last is not used), ``h0 [B,
    det]`` the deterministic state before ``o_0``. With gradients enabled and
    anything requiring them, the result is differentiable (hand-written
    backward); otherwise no graph is built.
    """
    weights = _weights(layers)
    grad = torch.is_grad_enabled() and (
        embed.requires_grad or actions.requires_grad or h0.requires_grad or any(w.requires_grad for w in weights)
    )
    if grad:
        settings = (bool(sample), float(unimix), int(num_categoricals), layers.activation)
        return _PosteriorFilter.apply(settings, embed, actions, h0, *weights)
    with torch.no_grad():
        out = _run(weights, embed, actions, h0, sample, unimix, num_categoricals, layers.activation,
                   straight_through=False)  # fmt: skip
    return out["h"].transpose(0, 1), out["s"].transpose(0, 1), out["probs"].transpose(0, 1)
