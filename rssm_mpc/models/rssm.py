"""Recurrent state-space model (PlaNet / DreamerV3 style).

The latent state at time ``t`` is ``z_t = (h_t, s_t)``: a deterministic GRU
state ``h_t`` and a stochastic state ``s_t`` made of ``num_categoricals``
one-hot categoricals with ``num_classes`` classes each (flattened). One time
convention holds everywhere (see :mod:`rssm_mpc.keys`)::

    s_t     ~ posterior(h_t, o_t)        # filter: encode the observation
    r_t     = reward(h_t, s_t, a_t)      # reward of the transition o_t --a_t--> o_{t+1}
    h_{t+1} = sequence_step(h_t, s_t, a_t)
    s_{t+1} ~ prior(h_{t+1})             # imagination: no observation
    o_{t+1} ≈ decode(h_{t+1}, s_{t+1})

The reward head sees the action because Pendulum's (and most control tasks')
reward is a function of the state *before* the step and of the action taken.

The plain-tensor methods accept any number of leading batch dimensions. The
same steps are exposed as :class:`~tensordict.nn.TensorDictModule` s by
:meth:`RSSM.posterior_module` and friends, with the keys of
:mod:`rssm_mpc.keys`.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from rssm_mpc.models.base import Latent, LatentDynamicsModel

_ACTIVATIONS = {"elu": nn.ELU, "silu": nn.SiLU, "relu": nn.ReLU, "tanh": nn.Tanh}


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


_PLAIN_ACTIVATIONS = {"silu": F.silu, "relu": F.relu, "tanh": torch.tanh}


def _check_positive(**values):
    for name, value in values.items():
        if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
            raise ValueError(f"RSSM: {name} must be a positive integer, got {value!r}")


def _mlp(in_dim: int, hidden: int, out_dim: int, depth: int, activation) -> nn.Sequential:
    layers: list[nn.Module] = []
    dim = in_dim
    for _ in range(depth):
        layers += [nn.Linear(dim, hidden), activation()]
        dim = hidden
    layers.append(nn.Linear(dim, out_dim))
    return nn.Sequential(*layers)


def sample_one_hot(probs: torch.Tensor, sample: bool = True) -> torch.Tensor:
    """Draw one-hot samples from ``probs [..., K]`` without ``torch.distributions``.

    Inverse-CDF sampling: one uniform number per categorical (not per class)
    compared with the cumulative probabilities, which is several times cheaper
    than Gumbel-max or ``torch.multinomial`` on a CPU. With ``sample=False``
    the mode is returned. When gradients are enabled the result carries
    straight-through gradients to ``probs``.
    """
    num_classes = probs.shape[-1]
    if sample:
        u = torch.rand(probs.shape[:-1] + (1,), device=probs.device, dtype=probs.dtype)
        # The clamp guards against a last cumulative probability rounded below u.
        index = (probs.cumsum(-1) < u).sum(-1).clamp_(max=num_classes - 1)
    else:
        index = probs.argmax(-1)
    one_hot = torch.zeros_like(probs).scatter_(-1, index.unsqueeze(-1), 1.0)
    if torch.is_grad_enabled() and probs.requires_grad:
        one_hot = one_hot + probs - probs.detach()
    return one_hot


class RSSM(LatentDynamicsModel):
    """Recurrent state-space world model with categorical stochastic state.

    Args:
        obs_dim: size of the (flat) observation vector.
        action_dim: size of the action vector (a one-hot for discrete actions).
        det_size: size of the deterministic GRU state ``h``.
        num_categoricals: number of categorical variables in ``s``.
        num_classes: classes per categorical variable.
        hidden_size: width of every hidden layer.
        embed_size: size of the observation embedding (default ``hidden_size``).
        unimix: weight of the uniform distribution mixed into every categorical
            (DreamerV3 uses 0.01); keeps log probabilities finite.
        activation: one of ``"elu"``, ``"silu"``, ``"relu"``, ``"tanh"``.
        termination: also predict whether a transition ends the episode (a
            second output of the reward head, trained with a cross-entropy
            term): for tasks that end on failure, such as CartPole.

    Observations and rewards are standardised inside the model with buffers set
    by :meth:`set_normalization`; every public method takes and returns values
    in environment units.

    Examples:
        >>> import torch
        >>> model = RSSM(obs_dim=3, action_dim=1)
        >>> h, s = model.initial_state(4)
        >>> s, probs, logits = model.posterior(h, torch.zeros(4, 3))
        >>> out = model.imagine(h, s, torch.zeros(4, 5, 1))
        >>> out["obs_preds"].shape, out["reward_preds"].shape
        (torch.Size([4, 5, 3]), torch.Size([4, 5, 1]))
    """

    learned = True

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        det_size: int = 128,
        num_categoricals: int = 16,
        num_classes: int = 16,
        hidden_size: int = 128,
        embed_size: int | None = None,
        unimix: float = 0.01,
        activation: str = "elu",
        termination: bool = False,
    ):
        super().__init__()
        embed_size = hidden_size if embed_size is None else embed_size
        _check_positive(
            obs_dim=obs_dim,
            action_dim=action_dim,
            det_size=det_size,
            num_categoricals=num_categoricals,
            num_classes=num_classes,
            hidden_size=hidden_size,
            embed_size=embed_size,
        )
        if not 0.0 <= unimix < 1.0:
            raise ValueError(f"RSSM: unimix must be in [0, 1), got {unimix!r}")
        if activation not in _ACTIVATIONS:
            raise ValueError(
                f"RSSM: activation must be one of {sorted(_ACTIVATIONS)}, got {activation!r}"
            )
        self.config = dict(
            obs_dim=obs_dim,
            action_dim=action_dim,
            det_size=det_size,
            num_categoricals=num_categoricals,
            num_classes=num_classes,
            hidden_size=hidden_size,
            embed_size=embed_size,
            unimix=unimix,
            activation=activation,
            termination=bool(termination),
        )
        self.predicts_termination = bool(termination)
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.det_size = det_size
        self.num_categoricals = num_categoricals
        self.num_classes = num_classes
        self.stoch_size = num_categoricals * num_classes
        self.unimix = unimix
        act = _ACTIVATIONS[activation]

        self.encoder = _mlp(obs_dim, hidden_size, embed_size, 1, act)
        self.transition_in = nn.Sequential(
            nn.Linear(self.stoch_size + action_dim, hidden_size), act()
        )
        self.gru = nn.GRUCell(hidden_size, det_size)
        self.prior_net = _mlp(det_size, hidden_size, self.stoch_size, 1, act)
        self.posterior_net = _mlp(det_size + embed_size, hidden_size, self.stoch_size, 1, act)
        self.decoder = _mlp(det_size + self.stoch_size, hidden_size, obs_dim, 2, act)
        # The termination logit shares the reward's trunk: both are functions of (h_t, s_t, a_t).
        self.reward_net = _mlp(det_size + self.stoch_size + action_dim, hidden_size, 1 + self.predicts_termination, 2, act)

        self.register_buffer("obs_loc", torch.zeros(obs_dim))
        self.register_buffer("obs_scale", torch.ones(obs_dim))
        self.register_buffer("reward_loc", torch.zeros(1))
        self.register_buffer("reward_scale", torch.ones(1))

    # ------------------------------------------------------------------ setup
    @torch.no_grad()
    def set_normalization(
        self,
        obs_loc: torch.Tensor,
        obs_scale: torch.Tensor,
        reward_loc: torch.Tensor | float = 0.0,
        reward_scale: torch.Tensor | float = 1.0,
    ) -> None:
        """Set the standardisation used inside the model (typically the data's mean and std)."""
        for name, value in (
            ("obs_loc", obs_loc),
            ("obs_scale", obs_scale),
            ("reward_loc", reward_loc),
            ("reward_scale", reward_scale),
        ):
            buffer = getattr(self, name)
            value = torch.as_tensor(value, dtype=buffer.dtype, device=buffer.device)
            if name.endswith("scale") and bool((value <= 0).any()):
                raise ValueError(f"RSSM.set_normalization: {name} must be positive")
            buffer.copy_(value.expand_as(buffer))

    @property
    def device(self) -> torch.device:
        return self.obs_loc.device

    def initial_state(
        self, batch: int | tuple[int, ...], device: torch.device | str | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Zero latent state ``(h [*batch, det_size], s [*batch, stoch_size])``.

        The zero state stands for "no history": the first observation of an
        episode is encoded from it with :meth:`posterior`.
        """
        batch = (batch,) if isinstance(batch, int) else tuple(batch)
        device = self.device if device is None else device
        h = torch.zeros(*batch, self.det_size, device=device)
        s = torch.zeros(*batch, self.stoch_size, device=device)
        return h, s

    # -------------------------------------------------------------- the steps
    def _latent(self, raw_logits: torch.Tensor, sample: bool) -> Latent:
        raw_logits = raw_logits.unflatten(-1, (self.num_categoricals, self.num_classes))
        probs = raw_logits.softmax(-1)
        if self.unimix > 0:
            probs = (1.0 - self.unimix) * probs + self.unimix / self.num_classes
        s = sample_one_hot(probs, sample).flatten(-2)
        return Latent(s, probs, probs.log())

    def embed(self, obs: torch.Tensor) -> torch.Tensor:
        """Observation embedding ``[*batch, embed_size]`` (standardisation included)."""
        return self.encoder((obs - self.obs_loc) / self.obs_scale)

    def sequence_step(self, h: torch.Tensor, s: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Deterministic transition ``h_{t+1} = f(h_t, s_t, a_t)``; returns ``[*batch, det_size]``."""
        x = self.transition_in(torch.cat([s, action.to(s.dtype)], -1))
        batch = h.shape[:-1]
        h_next = self.gru(x.reshape(-1, x.shape[-1]), h.reshape(-1, self.det_size))
        return h_next.reshape(*batch, self.det_size)

    def prior(self, h: torch.Tensor, sample: bool = True) -> Latent:
        """``p(s_t | h_t)``: the imagined stochastic state (no observation)."""
        return self._latent(self.prior_net(h), sample)

    def posterior(self, h: torch.Tensor, obs: torch.Tensor, sample: bool = True) -> Latent:
        """``q(s_t | h_t, o_t)``: the stochastic state after seeing ``obs``."""
        return self.posterior_from_embed(h, self.embed(obs), sample)

    def posterior_from_embed(self, h: torch.Tensor, embed: torch.Tensor, sample: bool = True) -> Latent:
        """:meth:`posterior` from a precomputed :meth:`embed` (training batches all embeddings)."""
        return self._latent(self.posterior_net(torch.cat([h, embed], -1)), sample)

    def decode(self, h: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """Predicted observation ``[*batch, obs_dim]`` in environment units."""
        return self.decode_normalized(h, s) * self.obs_scale + self.obs_loc

    def decode_normalized(self, h: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        return self.decoder(torch.cat([h, s], -1))

    def reward(self, h: torch.Tensor, s: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Predicted reward ``[*batch, 1]`` of taking ``action`` in ``(h, s)``."""
        return self.reward_normalized(h, s, action) * self.reward_scale + self.reward_loc

    def reward_normalized(self, h: torch.Tensor, s: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self._reward_head(h, s, action)[..., :1]

    def termination_logit(self, h: torch.Tensor, s: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Logit ``[*batch, 1]`` that taking ``action`` in ``(h, s)`` ends the episode (``termination=True``)."""
        if not self.predicts_termination:
            raise NotImplementedError("this RSSM was built with termination=False")
        return self._reward_head(h, s, action)[..., 1:]

    def _reward_head(self, h, s, action):
        return self.reward_net(torch.cat([h, s, action.to(h.dtype)], -1))

    # ------------------------------------------------------------ sequences
    def imagine(
        self,
        h: torch.Tensor,
        s: torch.Tensor,
        actions: torch.Tensor,
        sample: bool = True,
        decode: bool = True,
        states: bool = True,
        matmul_dtype: torch.dtype | None = None,
    ) -> dict[str, torch.Tensor]:
        """Open-loop prior rollout; see :meth:`LatentDynamicsModel.imagine`.

        Without gradients (planning, diagnostics) this runs a fused loop with
        the same arithmetic, organised for speed:

        * the stochastic state after the first step is one of
          ``num_classes ** num_categoricals`` one-hots, so its products with
          the transition and reward input layers are sums of weight rows
          picked by the sampled classes (an ``embedding_bag``), not a matrix
          product;
        * start states shared by many action sequences (a planner's ``[B, 1]``
          start against ``[B, N]`` candidates) pay their first-step products
          once, not once per candidate;
        * no concatenations, no log probabilities; every temporary is
          allocated once per call and the element-wise work runs in place;
          biases are folded where the product can carry them (the GRU's r
          and z products of ``h`` accumulate onto the input's in one GEMM);
          ELU from ``exp`` (several times cheaper than ``expm1`` on a CPU);
        * categoricals are sampled by inverse CDF on un-normalised
          probabilities laid out class-major, so that one small matrix
          product gives every threshold comparison and a sum of signs the
          class (no soft-max, no reductions over a short inner dimension);
          the soft-max's max-subtraction is skipped when the weights bound
          every prior logit within ``±80`` (``exp`` cannot overflow), which
          is checked once per call;
        * a large CPU batch runs in chunks of about :attr:`fused_chunk_rows`
          rows (split along the actions' first dimension), whose temporaries
          stay in cache; the samples are the same as in one pass.

        ``matmul_dtype=torch.bfloat16`` runs the matrix products of that
        loop in bfloat16 (weights cast once and cached; states, element-wise
        work and sampling stay in float32): faster products on CPUs with
        bfloat16 units, at the cost of 8-bit mantissas in the products and a
        conversion of each product's input and output.

        The start states may have fewer batch entries than the actions, as
        long as they broadcast: ``h [*S, det]``, ``s [*S, stoch]``, ``actions
        [*A, H, action_dim]`` with ``S`` broadcastable to ``A``.
        """
        if torch.is_grad_enabled():
            return super().imagine(h, s, actions, sample=sample, decode=decode, states=states)
        return self._imagine_no_grad(h, s, actions, sample, decode and states, states, matmul_dtype)

    #: The fused loop runs a CPU batch in chunks of about this many rows (splitting its first dimension), so
    #: that each chunk's temporaries stay in cache (1.13x faster at 20 x 500 rows than one pass, one thread). Tunable.
    fused_chunk_rows: int = 1024

    def _imagine_no_grad(self, h, s, actions, sample, decode, states=True, matmul_dtype=None):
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
        mm = self.gru.weight_ih.dtype if matmul_dtype is None else matmul_dtype
        w = self._fused_weights(mm)
        rows = batch.numel()
        h0 = h.expand(*start, self.det_size).reshape(-1, self.det_size)
        safe_exp = self._logits_bounded(h0, w)
        # On a CPU all uniforms up front, in the order the single steps draw them: chunks read their own rows.
        # (Elsewhere each step draws its own, as the single steps do: a GPU generator's stream depends on call sizes.)
        draws = horizon if states else horizon - 1
        uniforms = None
        if sample and h.device.type == "cpu":
            uniforms = torch.empty(draws, rows, self.num_categoricals, device=h.device)
            uniforms.uniform_(0.0, 1.0 / (1.0 - self.unimix))
        per_first = rows // batch[0] if len(batch) and batch[0] > 0 else rows
        step = max(1, self.fused_chunk_rows // max(per_first, 1))
        if h.device.type != "cpu" or not len(batch) or batch[0] <= step:
            out = self._imagine_rows(h, s, actions, start, uniforms, sample, states, mm, w, safe_exp)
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
                parts.append(self._imagine_rows(h_part, s_part, actions[i:j], part_start, u, sample, states, mm, w, safe_exp))
            out = {key: torch.cat([part[key] for part in parts]) for key in parts[0]}
        if decode and states:
            dtype = self.decoder[0].weight.dtype
            out["obs_preds"] = self.decode(out["det_states"].to(dtype), out["stoch_states"].to(dtype))
        return out

    def _imagine_rows(self, h, s, actions, start, uniforms, sample, states, mm, w, safe_exp):
        """The fused loop proper, on one chunk of rows (see :meth:`imagine`)."""
        batch, horizon = actions.shape[:-2], actions.shape[-2]
        rows, det, stoch, hidden = batch.numel(), self.det_size, self.stoch_size, w["hidden"]
        cats, classes = self.num_categoricals, self.num_classes
        act, device, f32 = self.config["activation"], h.device, torch.float32
        actions = actions.reshape(rows, horizon, self.action_dim).float()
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
        outputs = w["w_r2"].shape[1]
        heads = buffer(rows, horizon, outputs)
        hs = buffer(rows, horizon, det) if states else None
        picked = buffer(rows, horizon, cats, dtype=torch.long) if states else None
        scratch = buffer(rows, 2 * hidden)
        # Contiguous inputs of the products in the matmul dtype (none in float32).
        x_low, r_low, h_low, p_low = (
            [buffer(rows, size, dtype=mm) for size in (hidden, hidden, det, hidden)] if mm != f32 else [None] * 4
        )
        r1, tmp, h_tmp, gi = buffer(rows, hidden), buffer(rows, hidden), buffer(rows, det), buffer(rows, 3 * det)
        hx = buffer(rows, det + 2 * hidden)  # [h W_hn | h W_rh | h W_p1 + b_p1]
        index = buffer(rows, cats, dtype=torch.long)
        bags = torch.arange(0, rows * cats, cats, device=device)
        # The sampler's buffers reuse gi's and scratch's memory: both are free while it runs.
        logits, sampler = self._class_sampler(rows, uniforms, sample, safe_exp, w, device, (gi, scratch))

        for k in range(horizon):
            # pre = [transition input | reward input] before the activation, both from (h_k, s_k, a_k).
            _activation_(act, pre, scratch)
            x, r = _lowered(pre[:, :hidden], x_low), _lowered(pre[:, hidden:], r_low)
            _product(w["b_r1"], r, w["w_r1"], r1)
            # The reward's last layer (one or two outputs) stays float32: too small to gain from a lower dtype.
            torch.addmm(w["b_r2"], _activation_(act, r1, tmp), w["w_r2"], out=heads[:, k])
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
        rewards = heads[..., :1] * self.reward_scale + self.reward_loc
        out = {"reward_preds": rewards.reshape(*batch, horizon, 1)}
        if self.predicts_termination:
            out["termination_logits"] = heads[..., 1:].reshape(*batch, horizon, 1)
        if not states:
            return out
        one_hot = torch.zeros(rows, horizon, cats, classes, device=device).scatter_(-1, picked.unsqueeze(-1), 1.0)
        out["det_states"] = hs.reshape(*batch, horizon, det)
        out["stoch_states"] = one_hot.reshape(*batch, horizon, stoch)
        return out

    def refresh_fused_weights(self) -> None:
        """Drop the fused loop's weight cache.

        The cache notices parameter updates through autograd's version
        counters (any optimiser's default step, ``load_state_dict``, ``to``)
        and replaced layers; writes that bypass the counters (through
        ``param.data``, or fused optimiser kernels such as
        ``torch.optim.Adam(fused=True)``) need this call before the next
        no-grad :meth:`imagine`.
        """
        self._fused_cache = None

    def __getstate__(self):
        # The fused loop's caches are rebuilt on demand: keep them out of pickles.
        return {k: v for k, v in self.__dict__.items() if k not in ("_fused_cache", "_fused_modules")}

    def _fused_weights(self, dtype: torch.dtype) -> dict:
        """The fused loop's weights: transposed, merged, in ``dtype``; cached until a parameter changes.

        The stochastic state's rows of the transition and reward input layers
        form one float32 table (looked up by class, or multiplied by a given
        first state); ``h``'s products for the next GRU step and the reward
        input share one matrix (without bias: the GRU's ``b_hh`` goes to
        ``b_ih`` for the r and z gates, and is added to ``h W_hn`` alone);
        the prior's output layer is stored class-major.
        """
        # Everything the fused loop reads weights from (it reads the normalisation buffers live); the layer
        # list is rebuilt when a block or one of its layers is replaced.
        blocks = (self.transition_in, self.gru, self.prior_net, self.reward_net)
        layout = tuple(map(id, blocks)) + tuple(id(m) for block in blocks for m in block._modules.values())
        found = getattr(self, "_fused_modules", None)
        if found is None or found[0] != layout:
            found = (layout, tuple(m for block in blocks for m in block.modules() if m._parameters))
            self._fused_modules = found
        params = (p for m in found[1] for p in m._parameters.values())
        stamp = (dtype, self.unimix, tuple((p.data_ptr(), p._version) for p in params))
        cached = getattr(self, "_fused_cache", None)
        if cached is not None and cached[0] == stamp:
            return cached[1]
        det, stoch, cats, classes = self.det_size, self.stoch_size, self.num_categoricals, self.num_classes
        trans, rew, gru = self.transition_in[0], self.reward_net[0], self.gru
        hidden = trans.out_features
        f32, device = torch.float32, trans.weight.device

        def t(weight):
            # A transposed view: BLAS multiplies by a row-major weight's transpose fastest.
            return weight.detach().to(dtype).t()

        table = torch.cat([trans.weight[:, :stoch], rew.weight[:, det : det + stoch]]).detach().t().contiguous().float()
        bias_in = torch.cat([trans.bias, rew.bias]).detach().float()
        # Row j * cats + c of the class-major prior layer is row c * classes + j of the model's.
        class_major = torch.arange(stoch, device=device).view(cats, classes).t().reshape(-1)
        p2 = self.prior_net[2]
        weights = {
            "hidden": hidden,
            "table": table,
            # A sampled state sums one row per categorical: each row carries its share of the bias.
            "table_biased": table + bias_in / cats,
            "w_a": torch.cat([trans.weight[:, stoch:], rew.weight[:, det + stoch :]]).detach().t().contiguous().float(),
            "bias_in": bias_in,
            "offsets": torch.arange(cats, device=device) * classes,
            "w_h0": t(torch.cat([gru.weight_hh, rew.weight[:, :det]])),
            "w_hrz": t(gru.weight_hh[: 2 * det]),
            "w_hx": t(torch.cat([gru.weight_hh[2 * det :], rew.weight[:, :det], self.prior_net[0].weight])),
            "b_hn": gru.bias_hh[2 * det :].detach().float(),
            "w_ih": t(gru.weight_ih),
            "w_p2": p2.weight.detach()[class_major].to(dtype).contiguous(),
            "b_p2": p2.bias.detach()[class_major].to(dtype)[:, None],
        }
        b_ih = gru.bias_ih.detach().clone()
        b_ih[: 2 * det] += gru.bias_hh[: 2 * det].detach()  # b_hh's r and z parts ride with the input's
        weights["b_ih"] = b_ih.to(dtype)
        r1, p1 = self.reward_net[2], self.prior_net[0]  # p1's weight is a slice of w_hx
        weights["w_r1"], weights["b_r1"] = t(r1.weight), r1.bias.detach().to(dtype)
        weights["b_p1"], weights["b_p1_f32"] = p1.bias.detach().to(dtype), p1.bias.detach().float()
        r2 = self.reward_net[4]
        weights["w_r2"], weights["b_r2"] = r2.weight.detach().float().t(), r2.bias.detach().float()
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
        self._fused_cache = (stamp, weights)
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
        cats, classes = self.num_categoricals, self.num_classes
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
        scale = 1.0 / (1.0 - self.unimix)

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
        steps = torch.arange(1, self.num_classes + 1, device=like.device, dtype=like.dtype)
        return steps * (self.unimix / self.num_classes / (1.0 - self.unimix))

    def _sequence_context(self, obs: torch.Tensor) -> torch.Tensor:
        # All embeddings of a sequence in one batched call.
        return self.embed(obs)

    def _posterior_step(self, h, context, t, sample):
        return self.posterior_from_embed(h, context[:, t], sample)
