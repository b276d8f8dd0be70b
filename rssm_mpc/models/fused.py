"""The RSSM's fused no-gradient imagination (:meth:`RSSM.imagine`'s fast path, an ensemble's stacked ``ts_inf``):
the generic rollout's steps, draw for draw, organised for speed, in one recurrence (:func:`fused_rollout`) over a
leading member dimension. How and why: ``docs/architecture.md``, "The fused kernel"."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import torch
from torch import nn

from rssm_mpc.models.base import ACTIVATIONS
from rssm_mpc.models.filtering import gru_gates, gru_input_bias

if TYPE_CHECKING:
    from rssm_mpc.models.rssm import RSSM

Tensor = torch.Tensor


class FusedLayers(NamedTuple):
    """The layers the fused kernel packs, by role (all hidden layers ``hidden`` wide)."""

    transition: nn.Linear  # [s, a] -> hidden: the GRU's input layer
    gru: nn.GRUCell
    prior_hidden: nn.Linear  # h -> hidden
    prior_out: nn.Linear  # hidden -> logits
    reward_in: nn.Linear  # [h, s, a] -> hidden: the reward head's first layer
    reward_hidden: tuple[nn.Linear, ...]  # its further hidden layers (any number)
    reward_out: nn.Linear  # its output layer: the reward (and the termination logit)
    activation: str  # the name of every hidden layer's activation


class PackedWeights(NamedTuple):
    """The loop's weights, transposed (``[in, out]``) and merged; a stack's (:meth:`stack`) lead with the members.
    Products of ``h`` carry no bias: ``b_hh`` rides in ``b_ih`` (r, z) and ``b_hn`` (n). Float32 where marked."""

    hidden: int
    activation: str
    num_categoricals: int
    num_classes: int
    unimix: float
    table: Tensor  # [stoch, 2 hidden] float32: the stochastic state's rows of [transition | reward input]
    table_biased: Tensor  # ... plus each categorical's share of bias_in (a stack's: member e's rows at e * stoch)
    w_action: Tensor  # [action_dim, 2 hidden] float32: the action's rows of the same layers
    bias_in: Tensor  # [2 hidden] float32: their biases
    w_h0: Tensor  # h -> [r | z | n | reward input]: the start state's products
    w_hrz: Tensor  # h -> [r | z]
    w_hx: Tensor  # h -> [n | reward input | prior hidden]
    b_hn: Tensor  # float32
    w_ih: Tensor  # the GRU's input product
    b_ih: Tensor
    w_prior2: Tensor  # the prior's output layer, class-major: row j * C + c is the model's c * K + j
    b_prior2: Tensor  # [stoch, 1]
    b_prior1: Tensor
    b_prior1_f32: Tensor
    reward_hidden: tuple[tuple[Tensor, Tensor], ...]  # (weight, bias) of the reward head's further hidden layers
    w_reward_out: Tensor  # float32
    b_reward_out: Tensor  # float32
    offsets: Tensor  # [C] long: each categorical's first row in the table, c * K
    offsets_2x: Tensor  # [C, 1]: 2 c K + K - 1, which turns a sum of K - 1 signs into a table row (twice over)
    cdf: Tensor  # [K - 1, K + 1]: the sampler's inverse-CDF sums (class_sampler)
    bound: tuple[Tensor, ...] | None  # |W1| row sums, |b1|, |W2|, |b2| (logits_bounded); None in a stack
    unit_bound: float | None  # the logits' bound for states within [-1, 1]

    @classmethod
    def pack(cls, layers: FusedLayers, dtype: torch.dtype, num_categoricals: int, unimix: float) -> PackedWeights:
        """One model's weights from its ``layers``, the products' in ``dtype``."""
        trans, rew, gru, p1, p2 = layers.transition, layers.reward_in, layers.gru, layers.prior_hidden, layers.prior_out
        det, stoch, cats, device = gru.hidden_size, p2.out_features, num_categoricals, trans.weight.device
        classes = stoch // cats
        t = lambda weight: weight.detach().to(dtype).t()  # noqa: E731 (a transposed view: BLAS's fastest)
        table = torch.cat([trans.weight[:, :stoch], rew.weight[:, det : det + stoch]]).detach().t().contiguous().float()
        w_action = torch.cat([trans.weight[:, stoch:], rew.weight[:, det + stoch :]]).detach().t().contiguous().float()
        bias_in, b_p1, out = torch.cat([trans.bias, rew.bias]).detach().float(), p1.bias.detach(), layers.reward_out
        class_major = torch.arange(stoch, device=device).view(cats, classes).t().reshape(-1)
        # Row j of the CDF sums: u' c_K - (c_j + m_j c_K) from [exp(logits); u' c_K], m_j = ε (j + 1) / (K (1 - ε)).
        mix = torch.arange(1, classes + 1, device=device, dtype=table.dtype) * (unimix / classes / (1.0 - unimix))
        below = torch.tril(torch.ones(classes - 1, classes, device=device)) + mix[:-1, None]
        # |logit| <= |W2| max(1, |W1| |h| + |b1|) + |b2| for any of the activations.
        bound = tuple(x.detach().float() for x in (p1.weight.abs().sum(1), p1.bias.abs(), p2.weight.abs(),
                                                   p2.bias.abs()))  # fmt: skip
        w1, b1, w2, b2 = bound
        return cls(
            hidden=trans.out_features, activation=layers.activation, num_categoricals=cats, num_classes=classes,
            unimix=unimix, table=table, table_biased=table + bias_in / cats, w_action=w_action, bias_in=bias_in,
            w_h0=t(torch.cat([gru.weight_hh, rew.weight[:, :det]])), w_hrz=t(gru.weight_hh[: 2 * det]),
            w_hx=t(torch.cat([gru.weight_hh[2 * det :], rew.weight[:, :det], p1.weight])),
            b_hn=gru.bias_hh[2 * det :].detach().float(), w_ih=t(gru.weight_ih),
            b_ih=gru_input_bias(gru.bias_ih.detach(), gru.bias_hh.detach()).to(dtype),
            w_prior2=p2.weight.detach()[class_major].to(dtype).contiguous(),
            b_prior2=p2.bias.detach()[class_major].to(dtype)[:, None], b_prior1=b_p1.to(dtype),
            b_prior1_f32=b_p1.float(),
            reward_hidden=tuple((t(layer.weight), layer.bias.detach().to(dtype)) for layer in layers.reward_hidden),
            w_reward_out=out.weight.detach().float().t(), b_reward_out=out.bias.detach().float(),
            offsets=torch.arange(cats, device=device) * classes,
            offsets_2x=(torch.arange(cats, device=device, dtype=table.dtype) * (2 * classes) + (classes - 1))[:, None],
            cdf=torch.cat([-below, torch.ones(classes - 1, 1, device=device)], 1),
            bound=bound, unit_bound=float((w2 @ (w1 + b1).clamp_min(1.0) + b2).max()),
        )  # fmt: skip

    @classmethod
    def stack(cls, packs: list[PackedWeights]) -> PackedWeights:
        """Members' weights (float32) stacked: ``[M, in, out]`` matrices, ``[M, 1, out]`` biases, one table."""
        shared = ("hidden", "activation", "num_categoricals", "num_classes", "unimix", "offsets", "offsets_2x", "cdf")
        # A bias [n] stacks as [M, 1, n]: it broadcasts over its member's rows.
        stacked = lambda *xs: torch.stack(xs)[:, None] if xs[0].dim() == 1 else torch.stack(xs)  # noqa: E731
        fields = {name: getattr(packs[0], name) if name in shared else stacked(*(getattr(p, name) for p in packs))
                  for name in cls._fields if name not in ("reward_hidden", "bound", "unit_bound")}  # fmt: skip
        fields["table_biased"] = fields["table_biased"].flatten(0, 1)
        layers = (zip(*layer) for layer in zip(*(p.reward_hidden for p in packs)))
        hidden = tuple((stacked(*weights), stacked(*biases)) for weights, biases in layers)
        return cls(**fields, reward_hidden=hidden, bound=None, unit_bound=None)

    def logits_bounded(self, h0: Tensor, limit: float = 80.0) -> bool:
        """Whether no prior logit can leave ``±limit`` in a rollout from ``h0`` (CPU only: it reads a scalar).
        Every imagined ``h`` lies between the GRU's tanh output and the start state: within ``max(1, |h0|)``."""
        largest = float(h0.abs().max()) if h0.device.type == "cpu" and h0.numel() else math.nan
        if not largest <= 3.0e38:  # NaN or infinite (or not on a CPU)
            return False
        if largest <= 1.0:  # the bound at 1 is precomputed
            return self.unit_bound <= limit
        w1, b1, w2, b2 = self.bound
        return float((w2 @ (w1 * largest + b1).clamp_min_(1.0) + b2).max()) <= limit


def _activation_(name: str, x: Tensor, scratch: Tensor) -> Tensor:
    """The activation of a float32 ``x`` in place (``scratch``: a buffer like it); ELU as ``max(x, exp(min(x, 0)) -
    1)``: on a CPU ``exp`` is several times faster than ``expm1``."""
    if name == "elu":
        torch.clamp(x, max=0.0, out=scratch).exp_().sub_(1.0)
        return torch.maximum(x, scratch, out=x)
    return x.copy_(ACTIVATIONS[name].function(x))


def _lowered(x: Tensor, low: Tensor | None) -> Tensor:
    """``x`` written into ``low`` (a buffer in the matmul dtype), or ``x`` itself when there is none."""
    return x if low is None else low.copy_(x)


def _blocks(x: Tensor, count: int) -> Tensor:
    """``x [count * rows, n]`` as ``[count, rows, n]``: each member's block of rows."""
    return x.view(count, x.shape[0] // count, x.shape[-1])


def _product(bias, x: Tensor, weight: Tensor, out: Tensor | None = None) -> Tensor:
    """``bias + x @ weight`` into the float32 ``out`` (any product dtype) or a new tensor; ``bmm`` for a stack."""
    if weight.dim() == 3:
        x3, o3 = _blocks(x, weight.shape[0]), None if out is None else _blocks(out, weight.shape[0])
        y = torch.bmm(x3, weight, out=o3) if bias is None else torch.baddbmm(bias, x3, weight, out=o3)
        return y.view(-1, y.shape[-1]) if out is None else out
    if out is None or x.dtype == out.dtype:
        return torch.mm(x, weight, out=out) if bias is None else torch.addmm(bias, x, weight, out=out)
    return out.copy_(torch.mm(x, weight) if bias is None else torch.addmm(bias, x, weight))


def _accumulate(out: Tensor, x: Tensor, weight: Tensor) -> Tensor:
    """``out += x @ weight`` for the float32 ``out``, whatever the dtype of the product (a stack's: by member)."""
    if weight.dim() == 3:
        _blocks(out, weight.shape[0]).baddbmm_(_blocks(x, weight.shape[0]), weight)
        return out
    return out.addmm_(x, weight) if x.dtype == out.dtype else out.add_(torch.mm(x, weight))


def _add_bias(x: Tensor, bias: Tensor) -> Tensor:
    """``x += bias`` in place (a stack's ``[M, 1, n]`` bias: each member's on its block of rows)."""
    (_blocks(x, bias.shape[0]) if bias.dim() == 3 else x).add_(bias)
    return x


def class_sampler(w: PackedWeights, rows: int, uniforms, sample: bool, safe_exp: bool, device, spare=()):
    """``(logits, sampler)``: a buffer for class-major logits ``[K * C, rows]``; ``sampler(k, out)`` overwrites it
    and writes step k's classes plus table offsets ``c * K`` into ``out [rows, C]`` (long), by inverse CDF
    (``docs/architecture.md``). ``spare``: float32 tensors whose memory it may use; ``safe_exp``: no max-subtraction
    (:meth:`PackedWeights.logits_bounded`); ``uniforms``: ``[steps, rows, C]`` or ``None`` (each step draws)."""
    cats, classes = w.num_categoricals, w.num_classes
    spare = list(spare)

    def buffer(*shape):  # the first spare tensor large enough, as a contiguous view; a new tensor otherwise
        for i, tensor in enumerate(spare):
            if tensor.is_contiguous() and tensor.dtype == torch.float32 and tensor.numel() >= math.prod(shape):
                return spare.pop(i).view(-1)[: math.prod(shape)].view(shape)
        return torch.empty(*shape, device=device)

    if not sample:
        logits = buffer(classes * cats, rows)
        mode = lambda k, out: out.copy_(logits.view(classes, cats, rows).argmax(0).t()).add_(w.offsets)  # noqa: E731
        return logits, mode
    stacked = buffer(classes + 1, cats * rows)  # [exp(logits); u' c_K]
    signs = buffer(classes - 1, cats * rows)
    ones, e, scale = torch.ones(1, classes, device=device), stacked[:classes], 1.0 / (1.0 - w.unimix)

    def draw(k, out):
        if not safe_exp:
            e.sub_(e.amax(0, keepdim=True))
        e.exp_()
        total = torch.mm(ones, e, out=stacked[classes:])  # c_K
        u = uniforms[k] if uniforms is not None else torch.empty(rows, cats, device=device).uniform_(0.0, scale)
        total.view(cats, rows).mul_(u.t())
        torch.mm(w.cdf, stacked, out=signs).sign_()
        # sum of signs = (#below) - (#above) = 2 #below - (K - 1), ties aside; the copy truncates.
        out.copy_(signs.sum(0).view(cats, rows).add_(w.offsets_2x).mul_(0.5).t())

    return e.view(classes * cats, rows), draw


def fused_rollout(w: PackedWeights, h0, s0, actions, start, batch, uniforms, sample, safe_exp, mm, heads, hs, picked):
    """The loop, into ``heads [rows, H, outputs]`` and, with states (else ``None``), ``hs [rows, H, det]`` and
    ``picked [rows, H, C]`` (the classes). ``w``: one model's weights or ``M`` members' stack; ``h0``, ``s0``: ``[M
    * r0, *]``, ``r0`` rows of shape ``start`` (broadcast to ``batch``, of one length); ``actions [rows, H, A]``,
    ``rows = M * prod(batch)``; ``mm``: the products' dtype. Without states it stops at the last reward."""
    count = w.w_ih.shape[0] if w.w_ih.dim() == 3 else 1  # M: the members stacked
    rows, horizon, states = *actions.shape[:2], hs is not None
    det, hidden, stoch, cats, act = w.b_hn.shape[-1], w.hidden, w.table.shape[-2], w.num_categoricals, w.activation
    device, f32, lead, lead_start = actions.device, torch.float32, (count, *batch), (count, *start)
    buffer = lambda *shape, dtype=f32: torch.empty(*shape, dtype=dtype, device=device)  # noqa: E731
    # The first step's products, the start states' at their own batch shape (once for a start shared by many rows).
    hw0 = _product(None, h0.to(mm), w.w_h0).float()  # [h W_hr | h W_hz | h W_hn | h W_rh]
    hw0_rz, hw0_n, hw0_reward = hw0.split([2 * det, det, hidden], 1)
    shared = _product(w.bias_in, s0.float(), w.table)
    shared[:, hidden:].add_(hw0_reward)
    pre = _product(None, actions[:, 0], w.w_action).view(*lead, 2 * hidden).add_(shared.view(*lead_start, 2 * hidden))
    del shared  # its memory is free for the temporaries below
    pre, h = pre.view(-1, 2 * hidden), h0.view(*lead_start, det).expand(*lead, det).reshape(-1, det).float()
    gh_rz0, gh_n0 = hw0_rz.view(*lead_start, 2 * det), _add_bias(hw0_n, w.b_hn).view(*lead_start, det)
    # Temporaries, allocated once per call; the products' contiguous inputs in the matmul dtype (none in float32):
    lows = [buffer(rows, n, dtype=mm) if mm != f32 else None for n in (hidden, hidden, det, hidden)]
    x_low, r_low, h_low, p_low = lows
    # The reward head's hidden layers alternate between two buffers (a product cannot write its own input).
    reward_bufs = [buffer(rows, hidden) for _ in range(min(2, len(w.reward_hidden)))]
    scratch, tmp, h_tmp, gi = buffer(rows, 2 * hidden), buffer(rows, hidden), buffer(rows, det), buffer(rows, 3 * det)
    gi_rz, gi_n = gi.split([2 * det, det], 1)
    hx = buffer(rows, det + 2 * hidden)  # h's products [h W_hn | h W_rh | h W_p1]
    hx_n, hx_reward, hx_prior = hx.split([det, hidden, hidden], 1)
    index, bags = buffer(rows, cats, dtype=torch.long), torch.arange(0, rows * cats, cats, device=device)
    # The sampler's buffers reuse gi's and scratch's memory: both are free while it runs.
    logits, sampler = class_sampler(w, rows, uniforms, sample, safe_exp, device, (gi, scratch))
    if count > 1:  # the members' logits, and each member's rows of the stacked table
        member_logits = buffer(count, stoch, rows // count)
        member_rows = (torch.arange(count, device=device) * stoch).repeat_interleave(rows // count)[:, None]
    h_mm = None  # h_k in the matmul dtype, from the second step on
    for k in range(horizon):
        # pre = [transition input | reward input] before the activation, both from (h_k, s_k, a_k).
        _activation_(act, pre, scratch)
        x, r = _lowered(pre[:, :hidden], x_low), pre[:, hidden:]
        for i, (w_i, b_i) in enumerate(w.reward_hidden):
            r = _activation_(act, _product(b_i, _lowered(r, r_low), w_i, reward_bufs[i % 2]), tmp)
        _product(w.b_reward_out, r, w.w_reward_out, heads[:, k])  # float32: too small to gain from a lower dtype
        if not states and k == horizon - 1:
            break
        _product(w.b_ih, x, w.w_ih, gi)
        if k == 0:
            g = gi.view(count, *batch, 3 * det)
            rz, n = gru_gates(g[..., : 2 * det].add_(gh_rz0), g[..., 2 * det :], gh_n0)
        else:  # h's r and z products accumulate onto the input's in the same matrix product
            rz, n = gru_gates(_accumulate(gi_rz, h_mm, w.w_hrz), gi_n, _add_bias(hx_n, w.b_hn))
        h_next = hs[:, k] if states else h_tmp
        torch.lerp(n.reshape(rows, det), h, rz[..., det:].reshape(rows, det), out=h_next)
        h, h_mm = h_next, _lowered(h_next, h_low)
        if k < horizon - 1:
            _product(None, h_mm, w.w_hx, hx)
            p1 = _add_bias(hx_prior, w.b_prior1_f32)
        else:
            p1 = _product(w.b_prior1, h_mm, w.w_hx[..., -hidden:], tmp)  # h W_p1
        p1 = _lowered(_activation_(act, p1, scratch[:, :hidden]), p_low)
        # Prior logits class-major ([class, categorical, row]): the sampler reduces over the outer dimension.
        if count == 1:
            _product(w.b_prior2, w.w_prior2, p1.t(), logits)
        else:
            torch.baddbmm(w.b_prior2, w.w_prior2, _blocks(p1, count).transpose(1, 2), out=member_logits)
            logits.view(stoch, count, rows // count).copy_(member_logits.transpose(0, 1))
        sampler(k, index)  # rows of the lookup table: class + categorical * classes
        if states:
            torch.sub(index, w.offsets, out=picked[:, k])
        if k < horizon - 1:
            if count > 1:
                index.add_(member_rows)
            pre = torch.embedding_bag(w.table_biased, index.view(-1), bags, False, 0)[0]  # mode sum
            _accumulate(pre, actions[:, k + 1], w.w_action)
            pre[:, hidden:].add_(hx_reward)


class FusedImagination:
    """The fused imagination of one :class:`~rssm_mpc.models.RSSM` (its ``fast_path``, on with
    :attr:`RSSM.fast_imagine`): a cache of its packed weights and two settings (docs/architecture.md): ``matmul_dtype``,
    the products' precision (``None``: the model's; states and element-wise work stay float32), and ``chunk_rows``: a
    CPU batch runs in chunks of about this many rows, each one's temporaries in cache."""

    def __init__(self, model: "RSSM", matmul_dtype: torch.dtype | None = None):
        self.model, self.matmul_dtype, self.chunk_rows, self._cache = model, matmul_dtype, 1024, None

    @property
    def enabled(self) -> bool:
        """The model's :attr:`RSSM.fast_imagine` (the name this switch had before)."""
        return self.model.fast_imagine

    @enabled.setter
    def enabled(self, value: bool) -> None:
        self.model.fast_imagine = bool(value)

    def layers(self) -> FusedLayers | None:
        """The model's layers in the form the kernel packs, or ``None`` (the generic rollout then runs)."""
        return self.model.fused_layers() if self.model.fast_imagine else None

    def refresh(self) -> None:
        """Drop the weight cache (see :meth:`RSSM.refresh_fused_weights`)."""
        self._cache = None

    def applies(self) -> FusedLayers | None:
        """The layers to pack when the kernel may run now (gradients off, kernel on, layers in form), else ``None``."""
        return None if torch.is_grad_enabled() else self.layers()

    def __call__(self, layers: FusedLayers, h, s, actions, sample=True, decode=True, states=True, out=None):
        """:meth:`RSSM.imagine` (same arguments and outputs) through the fused loop. ``out``: with ``states``, float32
        ``([*batch, H, det], [*batch, H, stoch])`` to write the states into (views; leading dimensions mergeable)."""
        m, batch, horizon = self.model, actions.shape[:-2], actions.shape[-2]
        out = out if states else None
        want = (*batch, horizon, m.det_size), (*batch, horizon, m.stoch_size)
        if out is not None and (tuple(out[0].shape), tuple(out[1].shape)) != want:
            got = f"{tuple(out[0].shape)}, {tuple(out[1].shape)}"
            raise ValueError(f"RSSM.imagine: out= must be of shapes {want}, got {got}")
        start = h.shape[:-1]
        if s.shape[:-1] != start:  # torch.broadcast_shapes only where needed: it is slow per call
            try:
                start = torch.broadcast_shapes(start, s.shape[:-1])
            except RuntimeError:
                start = None
        if start is None or len(start) > len(batch) or any(a not in (1, b) for a, b in zip(start[::-1], batch[::-1])):
            raise ValueError(f"RSSM.imagine: start states of batch shapes {tuple(h.shape[:-1])}, "
                             f"{tuple(s.shape[:-1])} do not broadcast to the actions' {tuple(batch)}")  # fmt: skip
        mm = layers.gru.weight_ih.dtype if self.matmul_dtype is None else self.matmul_dtype
        w, rows = self.weights(layers, mm), batch.numel()
        det, stoch, cats = m.det_size, m.stoch_size, m.num_categoricals
        start = (1,) * (len(batch) - len(start)) + tuple(start)  # aligned with the batch
        h0, s0 = h.expand(*start, det).reshape(-1, det), s.expand(*start, stoch).reshape(-1, stoch)
        safe_exp = w.logits_bounded(h0)
        # On a CPU all uniforms up front, in the single steps' order (a GPU's stream depends on call sizes).
        uniforms = None
        if sample and h.device.type == "cpu":
            uniforms = torch.empty(horizon if states else horizon - 1, rows, cats, device=h.device)
            uniforms.uniform_(0.0, 1.0 / (1.0 - m.unimix))
        flat = actions.reshape(rows, horizon, m.action_dim).float()
        heads = torch.empty(rows, horizon, w.w_reward_out.shape[-1], device=h.device)
        hs = picked = None
        if states:
            hs = torch.empty(rows, horizon, det, device=h.device) if out is None else out[0].view(rows, horizon, det)
            picked = torch.empty(rows, horizon, cats, dtype=torch.long, device=h.device)
        # A CPU batch in chunks of the actions' first dimension; start states with that dimension split with them.
        first = batch[0] if len(batch) else 1
        per_first = rows // first if first > 0 else rows
        step = max(1, self.chunk_rows // max(per_first, 1)) if h.device.type == "cpu" else max(first, 1)
        per_start = h0.shape[0] // first if len(batch) and start[0] == first > 1 else 0  # 0: shared by all chunks
        for i in range(0, max(first, 1), step):
            j = min(i + step, first)
            part, starts = slice(i * per_first, j * per_first), slice(i * per_start, j * per_start or None)
            u = None if uniforms is None else uniforms[:, part]
            fused_rollout(w, h0[starts], s0[starts], flat[part], (j - i, *start[1:]) if per_start else start,
                          (j - i, *batch[1:]) if len(batch) else batch, u, sample, safe_exp, mm, heads[part],
                          hs[part] if states else None, picked[part] if states else None)  # fmt: skip
        result = self.outputs(heads, (*batch, horizon))
        if not states:
            return result
        shape = (rows, horizon, cats, m.num_classes)
        one_hot = torch.zeros(shape, device=h.device) if out is None else out[1].view(shape).zero_()
        result["det_states"] = hs.view(*batch, horizon, det)
        result["stoch_states"] = one_hot.scatter_(-1, picked.unsqueeze(-1), 1.0).view(*batch, horizon, stoch)
        if decode:
            dtype = next(m.decoder.parameters()).dtype
            result["obs_preds"] = m.decode(result["det_states"].to(dtype), result["stoch_states"].to(dtype))
        return result

    def outputs(self, heads: Tensor, shape: tuple) -> dict[str, Tensor]:
        """The rewards (and termination logits) ``[*shape, 1]`` from the loop's ``heads [prod(shape), outputs]``."""
        m = self.model
        result = {"reward_preds": (heads[..., :1] * m.reward_scale + m.reward_loc).reshape(*shape, 1)}
        if m.predicts_termination:
            result["termination_logits"] = heads[..., 1:].reshape(*shape, 1)
        return result

    def weights(self, layers: FusedLayers, dtype: torch.dtype) -> PackedWeights:
        """The packed weights in ``dtype``, cached until a parameter or a layer changes (normalisers are read live)."""
        m = self.model
        modules = (*layers[:5], *layers.reward_hidden, layers.reward_out)  # every layer, in the fields' order
        params = (p for module in modules for p in module._parameters.values())
        stamp = (dtype, m.unimix, layers.activation, tuple((p.data_ptr(), p._version) for p in params))
        if self._cache is None or self._cache[0] != stamp:
            self._cache = (stamp, PackedWeights.pack(layers, dtype, m.num_categoricals, m.unimix))
        return self._cache[1]


class StackedTrajectorySampling:
    """An ensemble's ``ts_inf`` without states (member ``e`` imagines candidates ``e, e + E, ...``) in one
    :func:`fused_rollout` over its members' stacked weights (not a module: a cache of them; docs/architecture.md)."""

    _cache = None  # (the members' weights' ids, those weights, their stack)

    def weights(self, members: list["RSSM"], layers: list) -> tuple[list[PackedWeights], PackedWeights]:
        """Each member's fused-kernel weights and their stack, rebuilt when a member's own cache is."""
        per_member = [m.fast_path.weights(lay, torch.float32) for m, lay in zip(members, layers)]
        stamp = tuple(map(id, per_member))  # the cache holds those weights: their ids stay theirs
        if self._cache is None or self._cache[0] != stamp:
            self._cache = (stamp, per_member, PackedWeights.stack(per_member))
        return per_member, self._cache[2]

    @staticmethod
    def applies(members: list["RSSM"], h: torch.Tensor, candidates: int) -> list | None:
        """The members' layers when the stacked loop can run (CPU, float32, as many candidates each), else ``None``."""
        if torch.is_grad_enabled() or h.device.type != "cpu" or candidates % len(members):
            return None
        paths = [m.fast_path for m in members]
        if any(p.matmul_dtype not in (None, torch.float32) for p in paths):
            return None
        layers = [p.layers() for p in paths]
        if any(lay is None or lay.gru.weight_ih.dtype != torch.float32 for lay in layers):
            return None
        return layers if len({lay.activation for lay in layers}) == 1 else None

    def __call__(self, members, layers, hs, ss, actions, sample: bool) -> dict[str, torch.Tensor]:
        """Rewards (and termination logits) ``[E, *batch, H, 1]`` of member ``e`` on ``actions [E, *batch, H, A]``
        from its start states ``hs[e]``, ``ss[e]`` (of one batch shape for all, broadcastable to ``batch``)."""
        first, count = members[0], len(members)
        per_member, w = self.weights(members, layers)
        batch, horizon = actions.shape[1:-2], actions.shape[-2]
        start = torch.broadcast_shapes(*(h.shape[:-1] for h in hs), *(s.shape[:-1] for s in ss))
        start = (1,) * (len(batch) - len(start)) + tuple(start)  # aligned with the batch
        rows, det, stoch = batch.numel(), first.det_size, first.stoch_size
        h0 = torch.stack([h.expand(*start, det).reshape(-1, det) for h in hs]).float()  # [E, r0, det]
        s0 = torch.stack([s.expand(*start, stoch).reshape(-1, stoch) for s in ss]).float()
        safe_exp = all(pw.logits_bounded(h) for pw, h in zip(per_member, h0))
        uniforms = None
        if sample and horizon > 1:  # member by member, as each member's own kernel draws them
            scale = 1.0 / (1.0 - first.unimix)
            uniforms = torch.cat([torch.empty(horizon - 1, rows, first.num_categoricals, device=actions.device)
                                  .uniform_(0.0, scale) for _ in members], 1)  # fmt: skip
        flat = actions.reshape(count * rows, horizon, first.action_dim).float()
        heads = torch.empty(horizon, count * rows, w.w_reward_out.shape[-1], device=actions.device).transpose(0, 1)
        fused_rollout(w, h0.view(-1, det), s0.view(-1, stoch), flat, start, batch, uniforms, sample, safe_exp,
                      torch.float32, heads, None, None)  # fmt: skip
        return first.fast_path.outputs(heads, (count, *batch, horizon))
