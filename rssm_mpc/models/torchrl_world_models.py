"""World models from torchrl's own parts, and this package's models behind torchrl's losses.

* :func:`dreamer_v3_world_model` assembles a :class:`torchrl.modules.WorldModel`
  from torchrl's DreamerV3 modules (:class:`~torchrl.modules.RSSMPriorV3`,
  :class:`~torchrl.modules.RSSMPosteriorV3`, :class:`~torchrl.modules.RSSMStateEstimatorV3`,
  :class:`~torchrl.modules.DreamerV3MLP`, :class:`~torchrl.modules.SymExpTwoHot`),
  in the form :class:`~rssm_mpc.envs.ImaginationEnv` (and so every planner of
  :mod:`rssm_mpc.planners`) plans over, with the sequence model that
  :class:`~torchrl.objectives.DreamerV3ModelLoss` trains, on the same parameters.
* :class:`DreamerV3SequenceView` presents one of this package's world models
  (the :class:`~rssm_mpc.models.RSSM`) as that sequence model, so that
  :class:`~torchrl.objectives.DreamerV3ModelLoss` trains it.

Keys follow torchrl's DreamerV3 modules: ``"state"`` is the stochastic state
(flattened one-hot categoricals), ``"belief"`` the deterministic GRU state.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.modules import (
    DreamerV3MLP,
    RSSMPosteriorV3,
    RSSMPriorV3,
    RSSMRolloutV3,
    RSSMStateEstimatorV3,
    SymExpTwoHot,
    WorldModel,
)
from torchrl.modules.functional import symlog

from rssm_mpc import keys
from rssm_mpc.models.base import LatentDynamicsModel

#: The latent entries of :func:`dreamer_v3_world_model`'s models (torchrl's DreamerV3 names).
STATE, BELIEF = "state", "belief"
#: The entries its encoder (the posterior filter) reads besides ``observation``, ``state`` and ``belief``.
PREVIOUS_ACTION, IS_INIT = keys.PREVIOUS_ACTION, "is_init"
ENCODED = "encoded_latents"
RECO_OBSERVATION = keys.RECO_OBSERVATION
REWARD_LOGITS = "reward_logits"
CONTINUE_PRED = "continue_pred"


class DreamerV3Parts(NamedTuple):
    """What :func:`dreamer_v3_world_model` returns: three views on one set of parameters.

    Attributes:
        world_model: a :class:`torchrl.modules.WorldModel`. Its encoder is the
            posterior filter: it reads ``observation``, the previous
            ``state``, ``belief`` and ``previous_action``, and ``is_init``
            (``True`` at an episode start), and writes the posterior
            ``state`` and ``belief`` of that observation (the start of a
            plan), in place, as :class:`~torchrl.modules.RSSMStateEstimatorV3`
            does; any batch shape. Its step (dynamics, reward head, optional done head) reads
            ``state``, ``belief``, ``action`` and writes ``("next", "state")``,
            ``("next", "belief")``, ``("next", "reward")`` (and ``("next",
            "done")``, ``("next", "terminated")``): what
            :class:`~rssm_mpc.envs.ImaginationEnv` steps.
        latent_spec: the specs of ``state`` and ``belief`` (a ``Composite``),
            for ``ImaginationEnv(world_model, action_spec, latent_spec=...)``;
            ``latent_spec.zero(batch)`` is the "no history" latent state.
        loss_model: the ``[B, T]`` sequence model
            :class:`~torchrl.objectives.DreamerV3ModelLoss` trains: observation
            encoder, :class:`~torchrl.modules.RSSMRolloutV3`, decoder, reward
            (and continue) head. It reads ``state`` and ``belief`` (only their
            first step is used: ``latent_spec.zero((B, T))`` will do),
            ``action``, optionally ``is_init``, and ``("next", "observation")``;
            it writes ``("next", "prior_logits")``, ``("next", "posterior_logits")``,
            ``("next", "reco_observation")``, ``("next", "reward_logits")``,
            ``("next", "reward")`` (and ``("next", "continue_pred")``). The
            decoder lives here only, so imagined steps do not pay for it.
    """

    world_model: WorldModel
    latent_spec: Composite
    loss_model: TensorDictSequential


class _Symlog(nn.Module):
    """DreamerV3's input squashing of vector observations: ``sign(x) * log(1 + |x|)``."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return symlog(x)


class _AnyBatch(nn.Module):
    """Runs a module built for one batch dimension on inputs of any batch shape.

    :class:`~torchrl.modules.RSSMPriorV3`'s ``torch.nn.GRUCell`` takes inputs
    of one batch dimension only, while a planner steps ``[*B, N]`` candidates.
    The inputs' leading dimensions (those before each one's last) are flattened
    into one, and every output gets them back.
    """

    def __init__(self, module: nn.Module):
        super().__init__()
        self.module = module

    def forward(self, *inputs: torch.Tensor):
        batch = inputs[0].shape[:-1]
        outs = self.module(*(x.reshape(-1, x.shape[-1]) for x in inputs))
        return tuple(out.reshape(*batch, *out.shape[1:]) for out in outs)


class _FlatBatchModule(TensorDictModuleBase):
    """:class:`_AnyBatch` for a TensorDict module: batch dimensions beyond the first are flattened around it."""

    def __init__(self, module: TensorDictModuleBase):
        super().__init__()
        self.module = module
        self.in_keys, self.out_keys = list(module.in_keys), list(module.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims <= 1:
            return self.module(tensordict)
        flat = self.module(tensordict.select(*self.in_keys).reshape(-1))
        return tensordict.update(flat.select(*self.out_keys).reshape(tensordict.batch_size))


class _ContinueToDone(nn.Module):
    """The done flags torchrl envs read, from a continue logit: ``done = terminated = logit < 0``."""

    def forward(self, logit: torch.Tensor):
        flag = logit < 0
        return flag, flag.clone()


def _check_positive(**values: int) -> None:
    for name, value in values.items():
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"dreamer_v3_world_model: {name} must be a positive int, got {value!r}")


@dataclass(frozen=True)
class _DreamerV3Config:
    """The sizes and options of :func:`dreamer_v3_world_model` (see its arguments), checked when made."""

    obs_dim: int
    action_dim: int
    det_size: int
    num_categoricals: int
    num_classes: int
    hidden_size: int
    mlp_depth: int
    reward_bins: int
    unimix: float
    recurrent_model: Literal["gru", "block_gru"]
    num_blocks: int
    continue_head: bool
    device: torch.device | str | None

    def __post_init__(self) -> None:
        """The argument checks: a ``ValueError`` naming the first argument out of range."""
        _check_positive(
            obs_dim=self.obs_dim,
            action_dim=self.action_dim,
            det_size=self.det_size,
            num_categoricals=self.num_categoricals,
            num_classes=self.num_classes,
            hidden_size=self.hidden_size,
            num_blocks=self.num_blocks,
        )
        if not isinstance(self.mlp_depth, int) or self.mlp_depth < 0:
            raise ValueError(f"dreamer_v3_world_model: mlp_depth must be a non-negative int, got {self.mlp_depth!r}")
        if not isinstance(self.reward_bins, int) or self.reward_bins < 2:
            raise ValueError(
                f"dreamer_v3_world_model: reward_bins must be an int of at least 2, got {self.reward_bins!r}"
            )
        if not 0.0 <= self.unimix < 1.0:
            raise ValueError(f"dreamer_v3_world_model: unimix must be in [0, 1), got {self.unimix!r}")
        if self.recurrent_model not in ("gru", "block_gru"):
            raise ValueError(
                f"dreamer_v3_world_model: recurrent_model must be 'gru' or 'block_gru', got {self.recurrent_model!r}"
            )
        if self.recurrent_model == "block_gru" and self.det_size % self.num_blocks:
            raise ValueError(
                f"dreamer_v3_world_model: the block GRU needs det_size a multiple of num_blocks, "
                f"got {self.det_size} and {self.num_blocks}"
            )

    @property
    def stoch_size(self) -> int:
        """Size of the stochastic ``state``: ``num_categoricals`` flattened one-hots of ``num_classes``."""
        return self.num_categoricals * self.num_classes

    @property
    def feature_size(self) -> int:
        """Size of the heads' and decoder's input, ``state`` and ``belief`` side by side."""
        return self.stoch_size + self.det_size


class _DreamerV3Networks(NamedTuple):
    """The parameters of :func:`dreamer_v3_world_model`, shared by its planning and training views."""

    prior: RSSMPriorV3
    posterior: RSSMPosteriorV3
    obs_encoder: nn.Sequential
    reward_net: DreamerV3MLP
    two_hot: SymExpTwoHot
    decoder: DreamerV3MLP
    continue_net: DreamerV3MLP | None


def _build_networks(config: _DreamerV3Config) -> _DreamerV3Networks:
    """Makes torchrl's modules, in this order (which fixes the parameters a seed gives)."""
    c, device = config, config.device
    prior = RSSMPriorV3(
        action_shape=(c.action_dim,), action_dim=c.action_dim, hidden_dim=c.hidden_size, rnn_hidden_dim=c.det_size,
        num_categoricals=c.num_categoricals, num_classes=c.num_classes, recurrent_model=c.recurrent_model,
        num_blocks=c.num_blocks, unimix=c.unimix, device=device,
    )  # fmt: skip
    posterior = RSSMPosteriorV3(
        hidden_dim=c.hidden_size, num_categoricals=c.num_categoricals, num_classes=c.num_classes,
        rnn_hidden_dim=c.det_size, obs_embed_dim=c.hidden_size, use_rms_norm=True, unimix=c.unimix, device=device,
    )  # fmt: skip
    obs_encoder = nn.Sequential(
        _Symlog(), DreamerV3MLP(c.obs_dim, c.hidden_size, c.mlp_depth, c.hidden_size, device=device)
    )
    reward_net = DreamerV3MLP(c.feature_size, c.reward_bins, c.mlp_depth, c.hidden_size, device=device)
    two_hot = SymExpTwoHot(c.reward_bins).to(device)
    decoder = DreamerV3MLP(c.feature_size, c.obs_dim, c.mlp_depth, c.hidden_size, device=device)
    continue_net = (
        DreamerV3MLP(c.feature_size, 1, c.mlp_depth, c.hidden_size, device=device) if c.continue_head else None
    )
    return _DreamerV3Networks(prior, posterior, obs_encoder, reward_net, two_hot, decoder, continue_net)


def _heads(nets: _DreamerV3Networks) -> list[TensorDictModule]:
    """The reward (and continue) head on the next latent state (one set of parameters for both models)."""
    nxt = keys.NEXT
    features = [(nxt, STATE), (nxt, BELIEF)]
    modules = [
        TensorDictModule(nets.reward_net, in_keys=features, out_keys=[(nxt, REWARD_LOGITS)]),
        TensorDictModule(nets.two_hot, in_keys=[(nxt, REWARD_LOGITS)], out_keys=[(nxt, keys.REWARD)]),
    ]
    if nets.continue_net is not None:
        modules.append(TensorDictModule(nets.continue_net, in_keys=features, out_keys=[(nxt, CONTINUE_PRED)]))
    return modules


def _planning_world_model(nets: _DreamerV3Networks) -> WorldModel:
    """Planning: filter an observation into (state, belief), then step the prior and the heads."""
    nxt = keys.NEXT
    encoder = TensorDictSequential(
        TensorDictModule(nets.obs_encoder, in_keys=[keys.OBSERVATION], out_keys=[ENCODED]),
        _FlatBatchModule(
            RSSMStateEstimatorV3(
                nets.prior,
                nets.posterior,
                in_keys=[STATE, BELIEF, PREVIOUS_ACTION, ENCODED, IS_INIT],
                out_keys=[STATE, BELIEF],
            )
        ),
    )
    dynamics = TensorDictModule(
        _AnyBatch(nets.prior),
        in_keys=[STATE, BELIEF, keys.ACTION],
        out_keys=[(nxt, keys.PRIOR_LOGITS), (nxt, STATE), (nxt, BELIEF)],
    )
    reward_and_continue = _heads(nets)
    done = None
    if nets.continue_net is not None:
        done = TensorDictSequential(
            reward_and_continue.pop(),
            TensorDictModule(
                _ContinueToDone(), in_keys=[(nxt, CONTINUE_PRED)], out_keys=[(nxt, keys.DONE), (nxt, keys.TERMINATED)]
            ),
        )
    return WorldModel(encoder, dynamics, TensorDictSequential(*reward_and_continue), done_head=done)


def _loss_model(nets: _DreamerV3Networks) -> TensorDictSequential:
    """Training: torchrl's rollout over [B, T] windows, the module the loss expects."""
    nxt = keys.NEXT
    rollout = RSSMRolloutV3(
        TensorDictModule(
            nets.prior, in_keys=[STATE, BELIEF, keys.ACTION],
            out_keys=[(nxt, keys.PRIOR_LOGITS), (nxt, STATE), (nxt, BELIEF)],
        ),
        TensorDictModule(
            nets.posterior, in_keys=[(nxt, BELIEF), (nxt, ENCODED)],
            out_keys=[(nxt, keys.POSTERIOR_LOGITS), (nxt, STATE)],
        ),
    )  # fmt: skip
    return TensorDictSequential(
        TensorDictModule(nets.obs_encoder, in_keys=[(nxt, keys.OBSERVATION)], out_keys=[(nxt, ENCODED)]),
        rollout,
        TensorDictModule(nets.decoder, in_keys=[(nxt, STATE), (nxt, BELIEF)], out_keys=[(nxt, RECO_OBSERVATION)]),
        *_heads(nets),
    )


def _latent_spec(config: _DreamerV3Config) -> Composite:
    """The specs of ``state`` and ``belief``."""
    device = config.device
    return Composite(
        {STATE: Unbounded((config.stoch_size,), device=device), BELIEF: Unbounded((config.det_size,), device=device)}
    )


def dreamer_v3_world_model(
    obs_dim: int,
    action_dim: int,
    *,
    det_size: int = 512,
    num_categoricals: int = 32,
    num_classes: int = 32,
    hidden_size: int = 512,
    mlp_depth: int = 2,
    reward_bins: int = 255,
    unimix: float = 0.01,
    recurrent_model: Literal["gru", "block_gru"] = "gru",
    num_blocks: int = 8,
    continue_head: bool = False,
    device: torch.device | str | None = None,
) -> DreamerV3Parts:
    """A DreamerV3 world model of torchrl's own modules, for vector observations.

    The modules are torchrl's, as they are; only their keys are wired here (with
    :class:`~tensordict.nn.TensorDictModule`), and the prior's recurrent cell is
    given any batch shape (a planner steps ``[*B, N]`` candidates; ``torch.nn.GRUCell``
    takes one batch dimension). The parts:

    * observation encoder: symlog, then :class:`~torchrl.modules.DreamerV3MLP`
      (``observation`` -> ``encoded_latents``);
    * :class:`~torchrl.modules.RSSMPriorV3` (GRU step, then a categorical draw
      with straight-through gradients) and :class:`~torchrl.modules.RSSMPosteriorV3`;
      :class:`~torchrl.modules.RSSMStateEstimatorV3` filters an observation
      with them (the world model's encoder);
    * reward head: :class:`~torchrl.modules.DreamerV3MLP` on the next
      ``state`` and ``belief`` to ``reward_bins`` two-hot logits, decoded
      by :class:`~torchrl.modules.SymExpTwoHot` into ``("next", "reward")``;
    * decoder (in ``loss_model`` only): :class:`~torchrl.modules.DreamerV3MLP`
      to the observation (the loss compares it in symlog units);
    * with ``continue_head``: :class:`~torchrl.modules.DreamerV3MLP` to a
      continue logit, whose sign gives the imagined ``done``.

    Args:
        obs_dim: size of the (flat) observation vector.
        action_dim: size of the action vector (a one-hot for discrete actions).
        det_size: size of the deterministic state ``belief``.
        num_categoricals, num_classes: the stochastic ``state`` is
            ``num_categoricals`` one-hots of ``num_classes``.
        hidden_size: width of every hidden layer (and of the observation embedding).
        mlp_depth: hidden layers of the encoder, decoder and heads.
        reward_bins: bins of the two-hot reward (at least 2).
        unimix: uniform mix of the prior's and posterior's categoricals, in ``[0, 1)``.
        recurrent_model: ``RSSMPriorV3``'s recurrent core: ``"gru"`` or the
            grouped ``"block_gru"`` (``det_size`` a multiple of ``num_blocks``).
        num_blocks: groups of the block GRU.
        continue_head: also predict whether an imagined step ends the episode.
        device: where the parameters live.

    Returns:
        :class:`DreamerV3Parts`: the ``WorldModel`` to plan over, its latent
        specs, and the sequence model :class:`~torchrl.objectives.DreamerV3ModelLoss`
        trains: ``loss = DreamerV3ModelLoss(parts.loss_model, num_reward_bins=reward_bins)``,
        then ``loss.set_keys(pixels="observation", reco_pixels="reco_observation")``
        (and ``lambda_continue > 0`` to train the continue head).

    Examples:
        >>> import torch
        >>> from torchrl.data import Bounded
        >>> from rssm_mpc.envs import ImaginationEnv
        >>> from rssm_mpc.planners import CEMPlanner
        >>> parts = dreamer_v3_world_model(3, 1, det_size=8, num_categoricals=2, num_classes=4, hidden_size=8)
        >>> env = ImaginationEnv(parts.world_model, Bounded(-2.0, 2.0, shape=(1,)), latent_spec=parts.latent_spec)
        >>> planner = CEMPlanner(env, planning_horizon=3, optim_steps=2, num_candidates=8, top_k=2)
        >>> planner(parts.latent_spec.zero((4,)))["action"].shape
        torch.Size([4, 1])
    """
    config = _DreamerV3Config(
        obs_dim=obs_dim, action_dim=action_dim, det_size=det_size, num_categoricals=num_categoricals,
        num_classes=num_classes, hidden_size=hidden_size, mlp_depth=mlp_depth, reward_bins=reward_bins, unimix=unimix,
        recurrent_model=recurrent_model, num_blocks=num_blocks, continue_head=continue_head, device=device,
    )  # fmt: skip
    nets = _build_networks(config)
    world_model, loss_model = _planning_world_model(nets), _loss_model(nets)
    return DreamerV3Parts(world_model, _latent_spec(config), loss_model)


class DreamerV3SequenceView(TensorDictModuleBase):
    """One of this package's world models as the sequence model :class:`~torchrl.objectives.DreamerV3ModelLoss` trains.

    Reads a ``[B, T]`` window in torchrl's layout (as
    :func:`rssm_mpc.data.make_sequence_buffer` samples them): ``observation``
    (``o_0 .. o_{T-1}``), ``action`` (``a_t`` follows ``o_t``),
    ``("next", "observation")`` (``o_1 .. o_T``). It filters ``o_0 .. o_T``
    with the model's posterior (:meth:`~rssm_mpc.models.LatentDynamicsModel.observe`,
    differentiable) and writes, for each step ``t``, what the loss reads:

    * ``("next", "posterior_logits")``, ``("next", "prior_logits")``
      ``[B, T, C, K]``: the posterior after ``o_{t+1}`` and the prior at the
      same deterministic state (normalised log probabilities);
    * ``("next", "reco_observation")``: the decoded ``o_{t+1}`` (environment units);
    * ``("next", "reward")``: the model's reward of ``a_t`` from the state
      after ``o_t`` (this package's reward head reads the state before the
      action), environment units;
    * for a model that predicts termination, ``("next", "continue_pred")``:
      minus its termination logit.

    So ``DreamerV3ModelLoss(view, reward_two_hot=False)`` with
    ``loss.set_keys(pixels="observation", reco_pixels="reco_observation")``
    trains every part of the model (encoder, posterior, prior, transition,
    decoder, reward head). Its reward is a scalar: the loss's two-hot reward
    (``reward_two_hot=True``, the default) needs a head of ``num_reward_bins``
    logits, which this package's models do not have.

    Args:
        model: the world model to present (a :class:`~rssm_mpc.models.LatentDynamicsModel`
            with a posterior: the :class:`~rssm_mpc.models.RSSM`, an ensemble's member).
        sample: sample the posterior (with straight-through gradients) or take its mode.
    """

    def __init__(self, model: LatentDynamicsModel, sample: bool = True):
        super().__init__()
        if not isinstance(model, LatentDynamicsModel):
            raise TypeError(f"DreamerV3SequenceView: expected a LatentDynamicsModel, got {type(model).__name__}")
        if not model.learned:
            raise ValueError(f"DreamerV3SequenceView: {type(model).__name__} is not learned; there is nothing to train")
        self.model = model
        self.sample = sample
        nxt = keys.NEXT
        self.in_keys = [keys.OBSERVATION, keys.ACTION, (nxt, keys.OBSERVATION)]
        self.out_keys = [
            (nxt, keys.POSTERIOR_LOGITS),
            (nxt, keys.PRIOR_LOGITS),
            (nxt, RECO_OBSERVATION),
            (nxt, keys.REWARD),
        ] + ([(nxt, CONTINUE_PRED)] if model.predicts_termination else [])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Filter the window and write the loss's entries under ``"next"`` (see the class docstring)."""
        if tensordict.batch_dims != 2:
            batch = tuple(tensordict.batch_size)
            raise ValueError(f"DreamerV3SequenceView reads [B, T] windows; got a tensordict of batch size {batch}")
        model, nxt = self.model, keys.NEXT
        obs = tensordict.get(keys.OBSERVATION)
        actions = tensordict.get(keys.ACTION).to(obs.dtype)
        seen = torch.cat([obs, tensordict.get((nxt, keys.OBSERVATION))[:, -1:].to(obs.dtype)], 1)  # o_0 .. o_T
        # o_T follows a_{T-1}; the filter's last action is never used.
        post = model.observe(seen, torch.cat([actions, actions[:, -1:]], 1), sample=self.sample)
        h, s = post["det_states"], post["stoch_states"]
        h_next, s_next = h[:, 1:], s[:, 1:]
        tensordict.set((nxt, keys.POSTERIOR_LOGITS), post["posterior_logits"][:, 1:])
        tensordict.set((nxt, keys.PRIOR_LOGITS), model.prior(h_next, sample=False).logits)
        tensordict.set((nxt, RECO_OBSERVATION), model.decode(h_next, s_next))
        tensordict.set((nxt, keys.REWARD), model.reward(h[:, :-1], s[:, :-1], actions))
        if model.predicts_termination:
            tensordict.set((nxt, CONTINUE_PRED), -model.termination_logit(h[:, :-1], s[:, :-1], actions))
        return tensordict
