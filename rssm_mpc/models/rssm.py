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

import torch
from torch import nn

from rssm_mpc.models.base import ACTIVATIONS, Latent, LatentDynamicsModel
from rssm_mpc.models.conv import ConvDecoder, ConvEncoder, check_image_model
from rssm_mpc.models.filtering import PosteriorLayers, filter_posterior
from rssm_mpc.models.fused import FusedImagination, FusedLayers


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
        image_shape: ``(C, H, W)`` for image observations (``None``: a state
            vector). The observation is then the frame flattened channel-major
            (``obs_dim = C * H * W``, uint8 or float in 0..255), encoded and
            decoded by the convolutions of :mod:`rssm_mpc.models.conv`
            (``embed_size`` is theirs, ``32 * cnn_depth``) and scaled to
            [-0.5, 0.5] inside the model, whatever :meth:`set_normalization`
            is given for it.
        cnn_depth: the convolutions' depth multiplier (PlaNet: 32).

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
    # The fast paths, each on where the networks allow it; ``False``: the generic loop of the base class.
    #: Imagine without gradients (:meth:`imagine`) through the fused kernel of :mod:`rssm_mpc.models.fused`
    #: (:attr:`fast_path`; its former switch ``fast_path.enabled`` still reads and sets this).
    fast_imagine = True
    #: Filter sequences (:meth:`observe`) with the hand-written-backward filter of :mod:`rssm_mpc.models.filtering`.
    fast_filter = True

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
        image_shape: tuple[int, int, int] | None = None,
        cnn_depth: int = 32,
    ):
        super().__init__()
        if image_shape is not None:
            image_shape, embed_size = check_image_model(image_shape, cnn_depth, obs_dim, embed_size)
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
        if activation not in ACTIVATIONS:
            raise ValueError(f"RSSM: activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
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
        if image_shape is not None:
            self.config.update(image_shape=list(image_shape), cnn_depth=cnn_depth)
        self.image_shape = image_shape
        self.predicts_termination = bool(termination)
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.det_size = det_size
        self.num_categoricals = num_categoricals
        self.num_classes = num_classes
        self.stoch_size = num_categoricals * num_classes
        self.unimix = unimix
        act = ACTIVATIONS[activation].module

        # The layers in this order (their initial draws follow it); frames are read and drawn by convolutions.
        self.encoder = (_mlp(obs_dim, hidden_size, embed_size, 1, act) if image_shape is None
                        else ConvEncoder(image_shape, cnn_depth, act))  # fmt: skip
        self.transition_in = nn.Sequential(nn.Linear(self.stoch_size + action_dim, hidden_size), act())
        self.gru = nn.GRUCell(hidden_size, det_size)
        self.prior_net = _mlp(det_size, hidden_size, self.stoch_size, 1, act)
        self.posterior_net = _mlp(det_size + embed_size, hidden_size, self.stoch_size, 1, act)
        self.decoder = (_mlp(det_size + self.stoch_size, hidden_size, obs_dim, 2, act) if image_shape is None
                        else ConvDecoder(det_size + self.stoch_size, image_shape, cnn_depth, act))  # fmt: skip
        # The termination logit shares the reward's trunk: both are functions of (h_t, s_t, a_t).
        self.reward_net = _mlp(
            det_size + self.stoch_size + action_dim, hidden_size, 1 + self.predicts_termination, 2, act
        )

        # Frames: 0..255 -> [-0.5, 0.5] (PlaNet's scaling), fixed.
        self.register_buffer("obs_loc", torch.full((obs_dim,), 0.0 if image_shape is None else 127.5))
        self.register_buffer("obs_scale", torch.full((obs_dim,), 1.0 if image_shape is None else 255.0))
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
        """Set the standardisation used inside the model (typically the data's mean and std).

        An image model keeps its fixed scaling of the frames and takes only the reward's.
        """
        settings = [("reward_loc", reward_loc), ("reward_scale", reward_scale)]
        if self.image_shape is None:
            settings = [("obs_loc", obs_loc), ("obs_scale", obs_scale), *settings]
        for name, value in settings:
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
        return self.encoder(self.normalize_observation(obs))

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

    def normalize_observation(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs`` standardised as the model sees it (:meth:`set_normalization`)."""
        return (obs - self.obs_loc) / self.obs_scale

    def normalize_reward(self, reward: torch.Tensor) -> torch.Tensor:
        """``reward`` standardised as the reward head predicts it."""
        return (reward - self.reward_loc) / self.reward_scale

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
        confidence: bool = False,
    ) -> dict[str, torch.Tensor]:
        """Open-loop prior rollout; see :meth:`LatentDynamicsModel.imagine`.

        With gradients off (planning, diagnostics) and the networks in the
        form it packs, this runs the fused kernel of
        :mod:`rssm_mpc.models.fused` (:attr:`fast_path`): the same arithmetic
        and draw for draw the same samples as the generic rollout, several
        times faster. With gradients on (a gradient-based planner, the
        actor-critic), or :attr:`fast_imagine` set to ``False``, it runs the
        generic, differentiable rollout.

        The start states may have fewer batch entries than the actions, as
        long as they broadcast: ``h [*S, det]``, ``s [*S, stoch]``, ``actions
        [*A, H, action_dim]`` with ``S`` broadcastable to ``A``.
        """
        layers = self.fast_path.applies()
        if layers is None:
            return super().imagine(h, s, actions, sample=sample, decode=decode, states=states, confidence=confidence)
        if not confidence:
            return self.fast_path(layers, h, s, actions, sample, decode and states, states)
        out = self.fast_path(layers, h, s, actions, sample, False, True)
        return self._imagined(out, decode, states, confidence)

    @property
    def fast_path(self) -> FusedImagination:
        """The fused no-gradient imagination kernel (its ``matmul_dtype`` and ``chunk_rows`` settings)."""
        kernel = self.__dict__.get("_fast_path")
        if kernel is None:
            kernel = self.__dict__["_fast_path"] = FusedImagination(self)
        return kernel

    def fused_layers(self) -> FusedLayers | None:
        """The layers :attr:`fast_path` packs, by role; ``None`` when the networks are not in that form.

        The form: ``transition_in = [Linear, act]``, ``prior_net = [Linear,
        act, Linear]``, ``reward_net = [Linear, act, (Linear, act)*,
        Linear]``, a biased ``GRUCell``, every hidden layer as wide as the
        transition's, every activation the configured one. A replaced block
        or layer is read afresh on the next call.
        """
        act = ACTIVATIONS[self.config["activation"]].module
        trans, prior, reward = list(self.transition_in), list(self.prior_net), list(self.reward_net)

        def linear(m, width=None):
            return isinstance(m, nn.Linear) and m.bias is not None and (width is None or m.out_features == width)

        if not (len(trans) == 2 and linear(trans[0]) and type(trans[1]) is act):
            return None
        width = trans[0].out_features
        if not (len(prior) == 3 and linear(prior[0], width) and type(prior[1]) is act and linear(prior[2])):
            return None
        if len(reward) < 3 or len(reward) % 2 == 0 or not linear(reward[-1]):
            return None
        hidden = reward[:-1]
        if not all(linear(m, width) for m in hidden[0::2]) or not all(type(m) is act for m in hidden[1::2]):
            return None
        gru = self.gru
        if not (isinstance(gru, nn.GRUCell) and gru.bias and gru.input_size == width):
            return None
        return FusedLayers(trans[0], gru, prior[0], prior[2], reward[0], tuple(hidden[2::2]), reward[-1],
                           self.config["activation"])  # fmt: skip

    def refresh_fused_weights(self) -> None:
        """Drop the fused kernel's weight cache.

        The cache notices parameter updates through autograd's version
        counters (any optimiser's default step, ``load_state_dict``, ``to``)
        and replaced layers; writes that bypass the counters (through
        ``param.data``, or fused optimiser kernels such as
        ``torch.optim.Adam(fused=True)``) need this call before the next
        no-grad :meth:`imagine`.
        """
        self.fast_path.refresh()

    def __getstate__(self):
        # The fused kernel and its weight cache are rebuilt on demand: keep them out of pickles and copies.
        return {k: v for k, v in self.__dict__.items() if k != "_fast_path"}

    def posterior_layers(self) -> PosteriorLayers | None:
        """The layers :meth:`observe`'s fast filter uses, by role; ``None`` when the networks are not in that form.

        The form: ``transition_in = [Linear, act]``, ``posterior_net =
        [Linear, act, Linear]``, a biased ``GRUCell``, both activations the
        configured one.
        """
        act = ACTIVATIONS[self.config["activation"]].module
        trans, post = list(self.transition_in), list(self.posterior_net)

        def linear(m):
            return isinstance(m, nn.Linear) and m.bias is not None

        if not (len(trans) == 2 and linear(trans[0]) and type(trans[1]) is act):
            return None
        if not (len(post) == 3 and linear(post[0]) and type(post[1]) is act and linear(post[2])):
            return None
        gru = self.gru
        if not (isinstance(gru, nn.GRUCell) and gru.bias and gru.input_size == trans[0].out_features):
            return None
        return PosteriorLayers(trans[0], gru, post[0], post[2], self.config["activation"])

    def observe(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
        state: tuple[torch.Tensor, torch.Tensor] | None = None,
        sample: bool = True,
    ) -> dict[str, torch.Tensor]:
        """Filter a sequence through the posterior; see :meth:`LatentDynamicsModel.observe`.

        Runs the filter of :mod:`rssm_mpc.models.filtering` where the
        networks are in the form it reads (:meth:`posterior_layers`): the
        same steps and draw for draw the same samples as the generic loop,
        with a hand-written backward pass (training spends most of its time
        here). Set :attr:`fast_filter` to ``False`` for the generic loop.
        """
        layers = self.posterior_layers() if self.fast_filter else None
        if layers is None or obs.dim() != 3:
            return super().observe(obs, actions, state, sample)
        batch = obs.shape[0]
        h0 = self.initial_state(batch, obs.device)[0] if state is None else state[0]
        embed = self.embed(obs)
        h, s, probs = filter_posterior(
            layers, embed, actions.to(embed.dtype), h0.to(embed.dtype).expand(batch, self.det_size),
            sample, self.unimix, self.num_categoricals,
        )  # fmt: skip
        return {"det_states": h, "stoch_states": s, "posterior_probs": probs, "posterior_logits": probs.log()}

    def _sequence_context(self, obs: torch.Tensor) -> torch.Tensor:
        # All embeddings of a sequence in one batched call.
        return self.embed(obs)

    def _posterior_step(self, h, context, t, sample):
        return self.posterior_from_embed(h, context[:, t], sample)
