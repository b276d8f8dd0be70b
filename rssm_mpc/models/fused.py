"""The RSSM's fused imagination kernel: the no-gradient fast path of :meth:`RSSM.imagine`.

The generic rollout (:func:`rssm_mpc.models.rollout.latent_rollout`) calls the
model's single steps; this kernel computes the same steps, draw for draw the
same samples, organised for speed:

* the stochastic state after the first step is one of
  ``num_classes ** num_categoricals`` one-hots, so its products with the
  transition and reward input layers are sums of weight rows picked by the
  sampled classes (an ``embedding_bag``), not a matrix product;
* start states shared by many action sequences (a planner's ``[B, 1]`` start
  against ``[B, N]`` candidates) pay their first-step products once, not once
  per candidate;
* no concatenations, no log probabilities; every temporary is allocated once
  per call and the element-wise work runs in place; biases are folded where
  the product can carry them (the GRU's r and z products of ``h`` accumulate
  onto the input's in one GEMM); ELU from ``exp`` (several times cheaper than
  ``expm1`` on a CPU);
* categoricals are sampled by inverse CDF on un-normalised probabilities laid
  out class-major, so that one small matrix product gives every threshold
  comparison and a sum of signs the class (no soft-max, no reductions over a
  short inner dimension); the soft-max's max-subtraction is skipped when the
  weights bound every prior logit within ``±80`` (``exp`` cannot overflow),
  which is checked once per call;
* a large CPU batch runs in chunks of about :attr:`FusedImagination.chunk_rows`
  rows (split along the actions' first dimension), whose temporaries stay in
  cache; the samples are the same as in one pass.

The kernel reads the model's layers by role, through :meth:`RSSM.fused_layers`
(:class:`FusedLayers`); when the model's networks are not in the form it packs
(another depth of the prior, layers of different widths, a replaced block),
that method returns ``None`` and :meth:`RSSM.imagine` runs the generic rollout.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

if TYPE_CHECKING:
    from rssm_mpc.models.rssm import RSSM

#: The activations the kernel computes in place (the RSSM's choices).
ACTIVATIONS = ("elu", "silu", "relu", "tanh")


class FusedLayers(NamedTuple):
    """The layers the fused kernel packs, by role (all hidden layers ``hidden`` wide).

    Attributes:
        transition: ``[s, a] -> hidden`` input layer of the GRU.
        gru: the ``GRUCell``.
        prior_hidden, prior_out: the prior's ``h -> hidden -> logits`` layers.
        reward_in: ``[h, s, a] -> hidden`` first layer of the reward head.
        reward_hidden: the reward head's further hidden layers (any number).
        reward_out: the reward head's output layer (reward, and the termination logit).
        activation: the name of every hidden layer's activation.
    """

    transition: nn.Linear
    gru: nn.GRUCell
    prior_hidden: nn.Linear
    prior_out: nn.Linear
    reward_in: nn.Linear
    reward_hidden: tuple[nn.Linear, ...]
    reward_out: nn.Linear
    activation: str


def _activation_(name: str, x: torch.Tensor, scratch: torch.Tensor) -> torch.Tensor:
    """The activation of a float32 pre-activation ``x``, in place; ``scratch`` is a float32 buffer shaped like it.

    ELU runs as ``max(x, exp(min(x, 0)) - 1)`` (``e^x - 1 >= x`` everywhere):
    four passes, and on a CPU ``exp`` is several times faster than the
    ``expm1`` of ``F.elu``.
    """
    if name == "elu":
        torch.clamp(x, max=0.0, out=scratch).exp_().sub_(1.0)
        return torch.maximum(x, scratch, out=x)
    return x.copy_(_PLAIN_ACTIVATIONS[name](x))


_PLAIN_ACTIVATIONS = {"silu": F.silu, "relu": F.relu, "tanh": torch.tanh}


def _lowered(x: torch.Tensor, low: torch.Tensor | None) -> torch.Tensor:
    """``x`` written into ``low`` (a buffer in the matmul dtype), or ``x`` itself when there is none."""
    return x if low is None else low.copy_(x)


def _broadcasts_to(shape: torch.Size, target: torch.Size) -> bool:
    """Whether ``shape`` broadcasts to ``target`` (cheaper than ``torch.broadcast_shapes``, a Python reference)."""
    return len(shape) <= len(target) and all(a in (1, b) for a, b in zip(reversed(shape), reversed(target)))


def _accumulate(out: torch.Tensor, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``out += x @ weight`` for the float32 ``out``, whatever the dtype of the product."""
    return out.addmm_(x, weight) if x.dtype == out.dtype else out.add_(torch.mm(x, weight))


def _product(bias: torch.Tensor | None, x: torch.Tensor, weight: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """``out = bias + x @ weight`` into the float32 ``out``, whatever the dtype of the product."""
    if x.dtype == out.dtype:
        return torch.mm(x, weight, out=out) if bias is None else torch.addmm(bias, x, weight, out=out)
    return out.copy_(torch.mm(x, weight) if bias is None else torch.addmm(bias, x, weight))


class FusedImagination:
    """The fused no-gradient imagination of one :class:`~rssm_mpc.models.RSSM` (its ``fast_path``).

    Not a module: it holds no parameters, only a cache of the model's weights
    packed for the loop (rebuilt when a parameter changes) and two settings.

    Attributes:
        matmul_dtype: precision of the loop's matrix products; ``None``: the
            model's own. ``torch.bfloat16`` runs them in bfloat16 (weights
            cast once and cached; states, element-wise work and sampling stay
            in float32): several times faster on CPUs with bfloat16 matrix
            units, several times *slower* on CPUs without them.
        enabled: ``False`` makes :meth:`RSSM.imagine` always run the generic rollout.
        chunk_rows: a CPU batch runs in chunks of about this many rows
            (splitting the actions' first dimension), so that each chunk's
            temporaries stay in cache (1.13x faster at 20 x 500 rows than one
            pass, one thread). Tunable.
    """

    def __init__(self, model: "RSSM", matmul_dtype: torch.dtype | None = None):
        self.model = model
        self.matmul_dtype = matmul_dtype
        self.enabled = True
        self.chunk_rows = 1024
        self._cache = None

    def layers(self) -> FusedLayers | None:
        """The model's layers in the form the kernel packs, or ``None`` (the generic rollout then runs)."""
        if not self.enabled:
            return None
        return self.model.fused_layers()

    def refresh(self) -> None:
        """Drop the weight cache (see :meth:`RSSM.refresh_fused_weights`)."""
        self._cache = None

    def applies(self) -> FusedLayers | None:
        """The layers to pack when the kernel may run now (gradients off, kernel enabled, layers in form),
        else ``None``."""
        if torch.is_grad_enabled():
            return None
        return self.layers()

    def __call__(
        self,
        layers: FusedLayers,
        h,
        s,
        actions,
        sample: bool = True,
        decode: bool = True,
        states: bool = True,
        out: tuple[torch.Tensor, torch.Tensor] | None = None,
    ):
        """The rollout of :meth:`RSSM.imagine` (same arguments and outputs), through the fused loop.

        ``out``: with ``states``, float32 tensors ``([*batch, H, det], [*batch, H, stoch])`` the imagined states
        are written into (and returned as ``det_states``, ``stoch_states``) in place of new ones: views of an
        ensemble's joint states, which then need no concatenation. Each may be a slice of a larger last
        dimension; the dimensions before it must merge into one (as in any slice of a contiguous tensor)."""
        m = self.model
        if out is not None and states:
            want = (*actions.shape[:-1], m.det_size), (*actions.shape[:-1], m.stoch_size)
            if tuple(out[0].shape) != want[0] or tuple(out[1].shape) != want[1]:
                raise ValueError(f"RSSM.imagine: out= must be of shapes {want}, got "
                                 f"{tuple(out[0].shape)}, {tuple(out[1].shape)}")  # fmt: skip
        else:
            out = None
        batch, horizon = actions.shape[:-2], actions.shape[-2]
        start = h.shape[:-1]
        if s.shape[:-1] != start:
            try:
                start = torch.broadcast_shapes(start, s.shape[:-1])
            except RuntimeError:
                start = None
        if start is None or not _broadcasts_to(start, batch):
            raise ValueError(
                f"RSSM.imagine: start states of batch shapes {tuple(h.shape[:-1])}, {tuple(s.shape[:-1])} "
                f"do not broadcast to the actions' {tuple(batch)}"
            )
        mm = layers.gru.weight_ih.dtype if self.matmul_dtype is None else self.matmul_dtype
        w = self.weights(layers, mm)
        rows = batch.numel()
        h0 = h.expand(*start, m.det_size).reshape(-1, m.det_size)
        safe_exp = self._logits_bounded(h0, w)
        # On a CPU all uniforms up front, in the order the single steps draw them: chunks read their own rows.
        # (Elsewhere each step draws its own, as the single steps do: a GPU generator's stream depends on call sizes.)
        draws = horizon if states else horizon - 1
        uniforms = None
        if sample and h.device.type == "cpu":
            uniforms = torch.empty(draws, rows, m.num_categoricals, device=h.device)
            uniforms.uniform_(0.0, 1.0 / (1.0 - m.unimix))
        per_first = rows // batch[0] if len(batch) and batch[0] > 0 else rows
        step = max(1, self.chunk_rows // max(per_first, 1))
        if h.device.type != "cpu" or not len(batch) or batch[0] <= step:
            result = self._rows(h, s, actions, start, uniforms, sample, states, mm, w, safe_exp, out)
        else:
            # Start states with the actions' first dimension are split with them; broadcast ones are shared.
            split_h, split_s, split_start = (
                len(shape) == len(batch) and shape[0] == batch[0] for shape in (h.shape[:-1], s.shape[:-1], start)
            )
            parts = []
            for i in range(0, batch[0], step):
                j = min(i + step, batch[0])
                part_start = (j - i, *start[1:]) if split_start else start
                u = None if uniforms is None else uniforms[:, i * per_first : j * per_first]
                h_part, s_part = h[i:j] if split_h else h, s[i:j] if split_s else s
                views = None if out is None else (out[0][i:j], out[1][i:j])
                parts.append(
                    self._rows(h_part, s_part, actions[i:j], part_start, u, sample, states, mm, w, safe_exp, views)
                )
            given = {} if out is None else {"det_states": out[0], "stoch_states": out[1]}  # written in place
            result = {key: given[key] if key in given else torch.cat([part[key] for part in parts]) for key in parts[0]}
        if decode and states:
            dtype = next(m.decoder.parameters()).dtype
            result["obs_preds"] = m.decode(result["det_states"].to(dtype), result["stoch_states"].to(dtype))
        return result

    def _rows(self, h, s, actions, start, uniforms, sample, states, mm, w, safe_exp, out=None):
        """The fused loop proper, on one chunk of rows."""
        m = self.model
        batch, horizon = actions.shape[:-2], actions.shape[-2]
        rows, det, stoch, hidden = batch.numel(), m.det_size, m.stoch_size, w["hidden"]
        cats, classes = m.num_categoricals, m.num_classes
        act, device, f32 = w["activation"], h.device, torch.float32
        actions = actions.reshape(rows, horizon, m.action_dim).float()
        buffer = lambda *shape, dtype=f32: torch.empty(*shape, dtype=dtype, device=device)  # noqa: E731

        # First step: the start states' products, at their own (possibly smaller) batch shape.
        h0 = h.expand(*start, det).reshape(-1, det)
        hw0 = torch.mm(h0.to(mm), w["w_h0"]).float()  # [h W_hr | h W_hz | h W_hn | h W_rh], no bias
        shared = torch.addmm(w["bias_in"], s.expand(*start, stoch).reshape(-1, stoch).float(), w["table"])
        shared[:, hidden:].add_(hw0[:, 3 * det :])
        pre = (actions[:, 0] @ w["w_a"]).view(*batch, 2 * hidden).add_(shared.view(*start, 2 * hidden))
        pre = pre.view(rows, 2 * hidden)
        gh0 = hw0[:, : 3 * det].view(*start, 3 * det)
        h = h.expand(*batch, det).reshape(rows, det).float()

        # Every temporary is allocated once per call and reused by each imagined step.
        outputs = w["w_rout"].shape[1]
        heads = buffer(rows, horizon, outputs)
        hs = (buffer(rows, horizon, det) if out is None else out[0].view(rows, horizon, det)) if states else None
        picked = buffer(rows, horizon, cats, dtype=torch.long) if states else None
        scratch = buffer(rows, 2 * hidden)
        # Contiguous inputs of the products in the matmul dtype (none in float32).
        x_low, r_low, h_low, p_low = (
            [buffer(rows, size, dtype=mm) for size in (hidden, hidden, det, hidden)] if mm != f32 else [None] * 4
        )
        # The reward head's hidden layers alternate between two buffers (a product cannot write its own input).
        reward_bufs = [buffer(rows, hidden) for _ in range(min(2, len(w["reward_hidden"])))]
        tmp, h_tmp, gi = buffer(rows, hidden), buffer(rows, det), buffer(rows, 3 * det)
        hx = buffer(rows, det + 2 * hidden)  # [h W_hn | h W_rh | h W_p1 + b_p1]
        index = buffer(rows, cats, dtype=torch.long)
        bags = torch.arange(0, rows * cats, cats, device=device)
        # The sampler's buffers reuse gi's and scratch's memory: both are free while it runs.
        logits, sampler = self._class_sampler(rows, uniforms, sample, safe_exp, w, device, (gi, scratch))

        h_mm = None  # h_k in the matmul dtype, from the second step on
        for k in range(horizon):
            # pre = [transition input | reward input] before the activation, both from (h_k, s_k, a_k).
            _activation_(act, pre, scratch)
            x, r = _lowered(pre[:, :hidden], x_low), pre[:, hidden:]
            for i, (w_i, b_i) in enumerate(w["reward_hidden"]):
                r = _activation_(act, _product(b_i, _lowered(r, r_low), w_i, reward_bufs[i % 2]), tmp)
            # The reward's last layer (one or two outputs) stays float32: too small to gain from a lower dtype.
            torch.addmm(w["b_rout"], r, w["w_rout"], out=heads[:, k])
            if not states and k == horizon - 1:
                break
            # torch.nn.GRUCell: r, z = σ(i_rz + h_rz), n = tanh(i_n + r (h_n + b_hn)), h' = (1 - z) n + z h.
            _product(w["b_ih"], x, w["w_ih"], gi)  # b_ih carries b_hh's r and z parts
            if k == 0:
                g = gi.view(*batch, 3 * det)
                rz = g[..., : 2 * det].add_(gh0[..., : 2 * det]).sigmoid_()
                h_n = gh0[..., 2 * det :].add_(w["b_hn"])
            else:
                # h's r and z products accumulate onto the input's in the same matrix product.
                g = gi
                rz = _accumulate(g[:, : 2 * det], h_mm, w["w_hrz"]).sigmoid_()
                h_n = hx[:, :det].add_(w["b_hn"])
            n = g[..., 2 * det :].addcmul_(rz[..., :det], h_n).tanh_()
            h_next = hs[:, k] if states else h_tmp
            torch.lerp(n.reshape(rows, det), h, rz[..., det:].reshape(rows, det), out=h_next)
            h, h_mm = h_next, _lowered(h_next, h_low)
            if k < horizon - 1:
                _product(None, h_mm, w["w_hx"], hx)
                p1 = hx[:, det + hidden :].add_(w["b_p1_f32"])
            else:
                p1 = _product(w["b_p1"], h_mm, w["w_hx"][:, det + hidden :], tmp)
            # Prior logits class-major ([class, categorical, row]): the sampler reduces over the outer dimension.
            _product(w["b_p2"], w["w_p2"], _lowered(_activation_(act, p1, scratch[:, :hidden]), p_low).t(), logits)
            sampler(k, index)  # rows of the lookup table: class + categorical * classes
            if states:
                torch.sub(index, w["offsets"], out=picked[:, k])
            if k < horizon - 1:
                pre = torch.embedding_bag(w["table_biased"], index.view(-1), bags, False, 0)[0]  # mode sum
                pre.addmm_(actions[:, k + 1], w["w_a"])
                pre[:, hidden:].add_(hx[:, det : det + hidden])
        rewards = heads[..., :1] * m.reward_scale + m.reward_loc
        result = {"reward_preds": rewards.reshape(*batch, horizon, 1)}
        if m.predicts_termination:
            result["termination_logits"] = heads[..., 1:].reshape(*batch, horizon, 1)
        if not states:
            return result
        if out is None:
            one_hot = torch.zeros(rows, horizon, cats, classes, device=device)
        else:
            one_hot = out[1].view(rows, horizon, cats, classes).zero_()
        one_hot.scatter_(-1, picked.unsqueeze(-1), 1.0)
        result["det_states"] = hs.view(*batch, horizon, det)
        result["stoch_states"] = one_hot.view(*batch, horizon, stoch)
        return result

    def weights(self, layers: FusedLayers, dtype: torch.dtype) -> dict:
        """The loop's weights: transposed, merged, in ``dtype``; cached until a parameter or a layer changes.

        The stochastic state's rows of the transition and reward input layers
        form one float32 table (looked up by class, or multiplied by a given
        first state); ``h``'s products for the next GRU step and the reward
        input share one matrix (without bias: the GRU's ``b_hh`` goes to
        ``b_ih`` for the r and z gates, and is added to ``h W_hn`` alone);
        the prior's output layer is stored class-major.
        """
        m = self.model
        # The normalisation buffers are read live; everything else the loop reads is in these layers.
        modules = (layers.transition, layers.gru, layers.prior_hidden, layers.prior_out, layers.reward_in,
                   *layers.reward_hidden, layers.reward_out)  # fmt: skip
        params = (p for module in modules for p in module._parameters.values())
        stamp = (dtype, m.unimix, layers.activation, tuple((p.data_ptr(), p._version) for p in params))
        cached = self._cache
        if cached is not None and cached[0] == stamp:
            return cached[1]
        det, stoch, cats, classes = m.det_size, m.stoch_size, m.num_categoricals, m.num_classes
        trans, rew, gru, p1, p2 = layers.transition, layers.reward_in, layers.gru, layers.prior_hidden, layers.prior_out
        hidden = trans.out_features
        f32, device = torch.float32, trans.weight.device

        def t(weight):
            # A transposed view: BLAS multiplies by a row-major weight's transpose fastest.
            return weight.detach().to(dtype).t()

        table = torch.cat([trans.weight[:, :stoch], rew.weight[:, det : det + stoch]]).detach().t().contiguous().float()
        bias_in = torch.cat([trans.bias, rew.bias]).detach().float()
        # Row j * cats + c of the class-major prior layer is row c * classes + j of the model's.
        class_major = torch.arange(stoch, device=device).view(cats, classes).t().reshape(-1)
        weights = {
            "hidden": hidden,
            "activation": layers.activation,
            "table": table,
            # A sampled state sums one row per categorical: each row carries its share of the bias.
            "table_biased": table + bias_in / cats,
            "w_a": torch.cat([trans.weight[:, stoch:], rew.weight[:, det + stoch :]]).detach().t().contiguous().float(),
            "bias_in": bias_in,
            "offsets": torch.arange(cats, device=device) * classes,
            "w_h0": t(torch.cat([gru.weight_hh, rew.weight[:, :det]])),
            "w_hrz": t(gru.weight_hh[: 2 * det]),
            # p1's weight rides in h's merged product.
            "w_hx": t(torch.cat([gru.weight_hh[2 * det :], rew.weight[:, :det], p1.weight])),
            "b_hn": gru.bias_hh[2 * det :].detach().float(),
            "w_ih": t(gru.weight_ih),
            "w_p2": p2.weight.detach()[class_major].to(dtype).contiguous(),
            "b_p2": p2.bias.detach()[class_major].to(dtype)[:, None],
            "reward_hidden": [(t(layer.weight), layer.bias.detach().to(dtype)) for layer in layers.reward_hidden],
            "w_rout": layers.reward_out.weight.detach().float().t(),
            "b_rout": layers.reward_out.bias.detach().float(),
            "b_p1": p1.bias.detach().to(dtype),
            "b_p1_f32": p1.bias.detach().float(),
        }
        b_ih = gru.bias_ih.detach().clone()
        b_ih[: 2 * det] += gru.bias_hh[: 2 * det].detach()  # b_hh's r and z parts ride with the input's
        weights["b_ih"] = b_ih.to(dtype)
        # Inverse-CDF sums (see _class_sampler): row j gives u' c_K - (c_j + m_j c_K) from [exp(logits); u' c_K].
        below = torch.tril(torch.ones(classes - 1, classes, device=device)) + self._mix_steps(table)[:-1, None]
        weights["cdf"] = torch.cat([-below, torch.ones(classes - 1, 1, device=device)], 1)
        # 2 * (categorical's table offset) + K - 1: turns a sum of K - 1 signs into a table row (twice over).
        weights["offsets_2x"] = (torch.arange(cats, device=device, dtype=f32) * (2 * classes) + (classes - 1))[:, None]
        # |logit| <= |W2| max(1, |W1| |h| + |b1|) + |b2| for any of the four activations.
        weights["bound"] = tuple(
            x.detach().float() for x in (p1.weight.abs().sum(1), p1.bias.abs(), p2.weight.abs(), p2.bias.abs())
        )
        w1, b1, w2, b2 = weights["bound"]
        weights["unit_bound"] = float((w2 @ (w1 + b1).clamp_min(1.0) + b2).max())
        self._cache = (stamp, weights)
        return weights

    @staticmethod
    def _logits_bounded(h0: torch.Tensor, weights: dict, limit: float = 80.0) -> bool:
        """Whether no prior logit can leave ``±limit`` in a rollout from ``h0`` (CPU only: it reads a scalar).

        Every imagined ``h`` lies between the GRU's tanh output and the start
        state, so ``max(1, max |h0|)`` bounds them all.
        """
        if h0.device.type != "cpu" or h0.numel() == 0:
            return False
        largest = float(h0.abs().max())
        if not largest <= 3.0e38:  # NaN or infinite
            return False
        if largest <= 1.0:
            # GRU states stay within [-1, 1] (tanh outputs mixed with the start): the bound at 1 is precomputed.
            return weights["unit_bound"] <= limit
        w1, b1, w2, b2 = weights["bound"]
        hidden = (w1 * largest + b1).clamp_min_(1.0)
        return float((w2 @ hidden + b2).max()) <= limit

    def _class_sampler(self, rows: int, uniforms, sample: bool, safe_exp: bool, weights: dict, device, spare=()):
        """``(logits, sampler)``: a buffer for class-major logits ``[K * C, rows]``, and the sampler of its classes.

        ``sampler(k, out)`` reads the k-th step's logits from the buffer
        (overwriting it) and writes ``out [rows, C]`` (long): each
        categorical's class plus its offset ``c * K`` in the lookup table.
        ``spare``: up to two float32 tensors whose memory the sampler may use
        for its own buffers (the caller must not need their contents between
        filling the logits and the sampler's return).

        Sampling is by inverse CDF on un-normalised probabilities, in
        float32: with ``c`` the cumulative sums of ``exp(logits)`` and ``ε``
        the uniform mix, the class is the number of ``j < K - 1`` with
        ``(1 - ε) c_j / c_K + ε (j + 1) / K < u``, i.e. ``c_j + m_j c_K < u'
        c_K`` with ``m_j = ε (j + 1) / (K (1 - ε))`` and ``u' = u / (1 -
        ε)``. One small matrix product gives every ``u' c_K - c_j - m_j
        c_K`` at once; the count is a sum of their signs. ``safe_exp``: every
        logit lies within ``±80`` (see :meth:`_logits_bounded`), so ``exp``
        needs no max-subtraction. ``uniforms``: ``[steps, rows, C]`` draws
        from ``U(0, 1 / (1 - ε))``, the k-th step's in ``uniforms[k]``; or
        ``None``: each step draws its own.
        """
        cats, classes = self.model.num_categoricals, self.model.num_classes
        spare = list(spare)

        def buffer(*shape):
            # The first spare tensor large enough, as a contiguous view; a new tensor otherwise.
            size = math.prod(shape)
            for i, tensor in enumerate(spare):
                if tensor.is_contiguous() and tensor.dtype == torch.float32 and tensor.numel() >= size:
                    return spare.pop(i).view(-1)[:size].view(shape)
            return torch.empty(*shape, device=device)

        if not sample:
            logits = buffer(classes * cats, rows)

            def mode(k, out):
                out.copy_(logits.view(classes, cats, rows).argmax(0).t()).add_(weights["offsets"])

            return logits, mode
        stacked = buffer(classes + 1, cats * rows)  # [exp(logits); u' c_K]
        signs = buffer(classes - 1, cats * rows)
        ones = torch.ones(1, classes, device=device)
        e = stacked[:classes]  # the logits' buffer: exponentiated in place
        scale = 1.0 / (1.0 - self.model.unimix)

        def draw(k, out):
            if not safe_exp:
                e.sub_(e.amax(0, keepdim=True))
            e.exp_()
            total = torch.mm(ones, e, out=stacked[classes:])  # c_K
            u = uniforms[k] if uniforms is not None else torch.empty(rows, cats, device=device).uniform_(0.0, scale)
            total.view(cats, rows).mul_(u.t())
            torch.mm(weights["cdf"], stacked, out=signs).sign_()
            # sum of signs = (#below) - (#above) = 2 #below - (K - 1), ties aside; the copy truncates.
            out.copy_(signs.sum(0).view(cats, rows).add_(weights["offsets_2x"]).mul_(0.5).t())

        return e.view(classes * cats, rows), draw

    def _mix_steps(self, like: torch.Tensor) -> torch.Tensor:
        """``ε (j + 1) / (K (1 - ε))`` for ``j = 0..K-1``: the uniform mix's share of each cumulative sum."""
        steps = torch.arange(1, self.model.num_classes + 1, device=like.device, dtype=like.dtype)
        return steps * (self.model.unimix / self.model.num_classes / (1.0 - self.model.unimix))
