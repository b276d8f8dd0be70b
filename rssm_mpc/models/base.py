"""The world-model interface every model of this package declares (the RSSM, the oracles, ensembles).

A model's latent state is a pair ``(h, s)`` of flat tensors: ``h``
``[*batch, det_size]`` (deterministic) and ``s`` ``[*batch, stoch_size]``.
Subclasses implement the single steps (:meth:`~LatentDynamicsModel.initial_state`,
:meth:`~LatentDynamicsModel.posterior`, :meth:`~LatentDynamicsModel.prior`,
:meth:`~LatentDynamicsModel.sequence_step`, :meth:`~LatentDynamicsModel.reward`,
:meth:`~LatentDynamicsModel.decode`); the base class builds the sequence
operations (:meth:`~LatentDynamicsModel.observe`,
:meth:`~LatentDynamicsModel.imagine`, both on the one rollout of
:mod:`rssm_mpc.models.rollout`) and the :class:`~tensordict.nn.TensorDictModule`
views on them, so the planners, the imagination env, the MPC agent, the losses
and the diagnostics work with any of them.
"""

from __future__ import annotations

from abc import ABCMeta, abstractmethod
from typing import Callable, NamedTuple

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torch.nn import functional as F

from rssm_mpc import keys
from rssm_mpc.models.rollout import latent_rollout


class Activation(NamedTuple):
    """A hidden-layer activation the models offer: its module (what the networks hold) and its function."""

    module: type[nn.Module]
    function: Callable[[torch.Tensor], torch.Tensor]


#: The activations of the package's models, by the name their settings give (the RSSM's ``activation``).
ACTIVATIONS = {
    "elu": Activation(nn.ELU, F.elu),
    "silu": Activation(nn.SiLU, F.silu),
    "relu": Activation(nn.ReLU, F.relu),
    "tanh": Activation(nn.Tanh, torch.tanh),
}


class Latent(NamedTuple):
    """A stochastic-state draw: what :meth:`LatentDynamicsModel.prior` and ``posterior`` return.

    Attributes:
        sample: ``[*batch, stoch_size]`` the state (for the RSSM a flattened
            one-hot sample, with straight-through gradients when grad is enabled).
        probs: ``[*batch, num_categoricals, num_classes]`` class probabilities
            (uniform mix included): the distribution.
        logits: ``[*batch, num_categoricals, num_classes]`` normalised log
            probabilities of the same distribution.
    """

    sample: torch.Tensor
    probs: torch.Tensor
    logits: torch.Tensor


class LatentDynamicsModel(nn.Module, metaclass=ABCMeta):
    """The declared world-model interface: single steps (abstract), sequences and TensorDict modules (built here).

    Attributes:
        det_size, stoch_size: sizes of ``h`` and ``s``.
        learned: whether the model is trained from data (an oracle's is not:
            it has nothing to diagnose or fine-tune).
        predicts_termination: whether :meth:`termination_logit` predicts the
            end of an episode (a failure, not a time limit).
        predicts: what :meth:`imagine` predicts besides the latent states
            (``"reward"``, ``"observation"``, ``"termination"``).
    """

    det_size: int
    stoch_size: int
    learned: bool = True
    predicts_termination: bool = False

    @property
    def predicts(self) -> frozenset[str]:
        return frozenset({"reward", "observation"} | ({"termination"} if self.predicts_termination else set()))

    @property
    def device(self) -> torch.device:
        return next(iter(self.buffers()), torch.zeros(())).device

    @property
    def confidence_signals(self) -> frozenset[str]:
        """The per-step confidence entries :meth:`imagine` gives with ``confidence=True``
        (one model: the prior's entropy; an ensemble adds the members' disagreement and mutual information)."""
        return frozenset({"prior_entropy"}) if self.learned else frozenset()

    def _wanted(self, confidence) -> frozenset[str]:
        """The signals an ``imagine(confidence=...)`` asks for: all (``True``) or the named ones."""
        offered = self.confidence_signals
        wanted = offered if confidence is True else frozenset(confidence)
        if not wanted <= offered:
            raise ValueError(
                f"{type(self).__name__} gives the confidence signals {', '.join(sorted(offered)) or 'none'}; "
                f"asked for {', '.join(sorted(wanted - offered))}"
            )
        return wanted

    def members(self) -> list["LatentDynamicsModel"]:
        """The models trained one by one (an ensemble's members; a single model is its own only member)."""
        return [self]

    @property
    def calibration(self) -> dict[str, float]:
        """Confidence thresholds calibrated on held-out data (signal name -> largest confident value),
        saved with the checkpoint; empty until :func:`rssm_mpc.diagnostics.calibrate_confidence` sets them."""
        return self.__dict__.setdefault("_calibration", {})

    @calibration.setter
    def calibration(self, thresholds: dict[str, float]) -> None:
        self.__dict__["_calibration"] = {str(k): float(v) for k, v in dict(thresholds).items()}

    @property
    def error_calibration(self) -> dict | None:
        """The model's k-step errors on held-out episodes (:func:`rssm_mpc.diagnostics.calibrate_errors`), which
        a tightened constraint reads; ``None`` until they are calibrated. Saved with the checkpoint."""
        return self.__dict__.get("_error_calibration")

    @error_calibration.setter
    def error_calibration(self, errors: dict | None) -> None:
        self.__dict__["_error_calibration"] = None if errors is None else dict(errors)

    # ------------------------------------------------------ the single steps
    @abstractmethod
    def initial_state(self, batch, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """The "no history" latent state ``(h [*batch, det], s [*batch, stoch])``."""

    @abstractmethod
    def posterior(self, h: torch.Tensor, obs: torch.Tensor, sample: bool = True) -> Latent:
        """``q(s_t | h_t, o_t)``: the stochastic state after seeing ``obs``."""

    @abstractmethod
    def prior(self, h: torch.Tensor, sample: bool = True) -> Latent:
        """``p(s_t | h_t)``: the imagined stochastic state (no observation)."""

    @abstractmethod
    def sequence_step(self, h: torch.Tensor, s: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Deterministic transition ``h_{t+1} = f(h_t, s_t, a_t)``."""

    @abstractmethod
    def reward(self, h: torch.Tensor, s: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Predicted reward ``[*batch, 1]`` of taking ``action`` in ``(h, s)``."""

    @abstractmethod
    def decode(self, h: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """Predicted observation ``[*batch, obs_dim]`` of the latent state."""

    def termination_logit(self, h: torch.Tensor, s: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Logit ``[*batch, 1]`` that taking ``action`` in ``(h, s)`` ends the episode (models that predict it)."""
        raise NotImplementedError(f"{type(self).__name__} does not predict termination")

    # ------------------------------------------- training targets (ELBO)
    # A learned model may standardise observations and rewards inside; its losses compare in those units.
    def normalize_observation(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs`` in the units the model's reconstruction loss compares (default: unchanged)."""
        return obs

    def normalize_reward(self, reward: torch.Tensor) -> torch.Tensor:
        """``reward`` in the units the model's reward loss compares (default: unchanged)."""
        return reward

    def decode_normalized(self, h: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """:meth:`decode` in :meth:`normalize_observation`'s units."""
        return self.normalize_observation(self.decode(h, s))

    def reward_normalized(self, h: torch.Tensor, s: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """:meth:`reward` in :meth:`normalize_reward`'s units."""
        return self.normalize_reward(self.reward(h, s, action))

    # ------------------------------------------------------------ sequences
    def observe(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
        state: tuple[torch.Tensor, torch.Tensor] | None = None,
        sample: bool = True,
    ) -> dict[str, torch.Tensor]:
        """Filter a sequence through the posterior (the reference recipe's ``observe()``).

        Args:
            obs: ``[B, T, obs_dim]`` observations ``o_0 .. o_{T-1}``.
            actions: ``[B, T, action_dim]``; ``a_t`` follows ``o_t``. The last
                action is not needed for filtering and may be anything.
            state: latent ``(h, s)`` *before* ``o_0`` has been encoded: only
                ``h`` is used (default: :meth:`initial_state`).
            sample: sample the posterior (True) or take its mode.

        Returns:
            ``det_states`` ``[B, T, det]``, ``stoch_states`` ``[B, T, stoch]``,
            ``posterior_probs`` / ``posterior_logits`` ``[B, T, C, K]``.
        """
        batch, horizon = obs.shape[:2]
        h = self.initial_state(batch, obs.device)[0] if state is None else state[0]
        context = self._sequence_context(obs)
        hs, ss, probs, logits = [], [], [], []
        s = None  # s_{t-1}, drawn at the previous step
        for t in range(horizon):
            if t > 0:
                h = self.sequence_step(h, s, actions[:, t - 1])
            s, p, lg = self._posterior_step(h, context, t, sample)
            hs.append(h)
            ss.append(s)
            probs.append(p)
            logits.append(lg)
        return {
            "det_states": torch.stack(hs, 1),
            "stoch_states": torch.stack(ss, 1),
            "posterior_probs": torch.stack(probs, 1),
            "posterior_logits": torch.stack(logits, 1),
        }

    def _sequence_context(self, obs: torch.Tensor) -> torch.Tensor:
        """Per-sequence precomputation for :meth:`_posterior_step` (default: none)."""
        return obs

    def _posterior_step(self, h, context, t, sample):
        return self.posterior(h, context[:, t], sample)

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
        """Roll the prior open-loop from ``(h, s)`` under an action sequence.

        Differentiable whenever gradients are on (it is
        :func:`~rssm_mpc.models.rollout.latent_rollout`); a model may run a
        faster kernel when they are off (the RSSM does).

        Args:
            h: ``[N, det_size]`` (or any leading batch shape ``[*B]``, or one
                that broadcasts to the actions' batch shape, such as ``[1]``).
            s: ``[N, stoch_size]`` (batch shape as ``h``).
            actions: ``[N, H, action_dim]``.
            sample: sample the prior at each step (True) or take its mode.
            decode: also decode the imagined observations (skip when planning).
            states: return the imagined states (and observations). Without them
                only ``reward_preds`` is returned and the transition after the
                last action, which no reward needs, is skipped: what a planner
                without a terminal value needs.
            confidence: also return the :attr:`confidence_signals` of each
                imagined step, ``[N, H, 1]`` each (a single model: ``prior_entropy``,
                the entropy in nats of the prior at the state each action lands in,
                summed over the categoricals): ``True`` for all of them, or a
                collection of the names wanted (each costs extra products).

        Returns:
            ``reward_preds`` ``[N, H, 1]``: ``r_k`` for ``k = 0..H-1`` (reward of
            ``actions[:, k]``); for models that predict termination,
            ``termination_logits`` ``[N, H, 1]`` (that ``actions[:, k]`` ends
            the episode); ``det_states``, ``stoch_states`` ``[N, H, *]``:
            the latent states ``z_1 .. z_H`` after each action; and, if
            ``decode``, ``obs_preds`` ``[N, H, obs_dim]``: ``o_1 .. o_H``.
        """
        out = latent_rollout(
            self, h, s, actions.shape[-2], actions=actions, sample=sample, last_transition=states or confidence
        )
        return self._imagined(out, decode, states, confidence)

    def _imagined(self, out: dict, decode: bool, states: bool, confidence: bool) -> dict[str, torch.Tensor]:
        """A rollout's outputs as :meth:`imagine` returns them (shared by the generic and fused paths)."""
        if confidence and "prior_entropy" in self._wanted(confidence):
            probs = self.prior(out["det_states"], sample=False).probs
            out["prior_entropy"] = -(probs * probs.clamp_min(1e-12).log()).sum((-1, -2)).unsqueeze(-1)
        if not states:
            return {k: v for k, v in out.items() if k in ("reward_preds", "termination_logits", "prior_entropy")}
        if decode and "obs_preds" not in out:
            out["obs_preds"] = self.decode(out["det_states"], out["stoch_states"])
        return out

    # --------------------------------------------------- TensorDict modules
    def posterior_module(self, sample: bool = True) -> TensorDictModule:
        """Reads ``det_state``, ``observation``; writes ``stoch_state``, ``posterior_logits``."""
        return TensorDictModule(
            _Step(self, "posterior", sample),
            in_keys=[keys.DET_STATE, keys.OBSERVATION],
            out_keys=[keys.STOCH_STATE, keys.POSTERIOR_LOGITS],
        )

    def prior_module(self, sample: bool = True) -> TensorDictModule:
        """Reads ``det_state``; writes ``stoch_state``, ``prior_logits``."""
        return TensorDictModule(
            _Step(self, "prior", sample),
            in_keys=[keys.DET_STATE],
            out_keys=[keys.STOCH_STATE, keys.PRIOR_LOGITS],
        )

    def transition_module(self) -> TensorDictModule:
        """Reads ``det_state``, ``stoch_state``, ``action``; writes ``det_state`` (``h_{t+1}``)."""
        return TensorDictModule(
            _Step(self, "sequence_step"),
            in_keys=[keys.DET_STATE, keys.STOCH_STATE, keys.ACTION],
            out_keys=[keys.DET_STATE],
        )

    def reward_module(self) -> TensorDictModule:
        """Reads ``det_state``, ``stoch_state``, ``action``; writes ``reward``."""
        return TensorDictModule(
            _Step(self, "reward"),
            in_keys=[keys.DET_STATE, keys.STOCH_STATE, keys.ACTION],
            out_keys=[keys.REWARD],
        )

    def termination_module(self) -> TensorDictModule:
        """Reads ``det_state``, ``stoch_state``, ``action``; writes ``termination_logit``, ``terminated``, ``done``."""
        return TensorDictModule(
            _Termination(self),
            in_keys=[keys.DET_STATE, keys.STOCH_STATE, keys.ACTION],
            out_keys=[keys.TERMINATION_LOGIT, keys.TERMINATED, keys.DONE],
        )

    def decoder_module(self) -> TensorDictModule:
        """Reads ``det_state``, ``stoch_state``; writes ``reco_observation``."""
        return TensorDictModule(
            _Step(self, "decode"),
            in_keys=[keys.DET_STATE, keys.STOCH_STATE],
            out_keys=[keys.RECO_OBSERVATION],
        )

    def to_torchrl_world_model(self, sample: bool = True):
        """This model as a :class:`torchrl.modules.WorldModel` (encoder, dynamics, reward head, done head, decoder).

        Keys (:mod:`rssm_mpc.keys`): the encoder reads ``det_state`` and
        ``observation`` and writes ``stoch_state``; the dynamics read
        ``det_state``, ``stoch_state``, ``action`` and write ``("next",
        "det_state")``, ``("next", "stoch_state")`` (a GRU step, then a prior
        draw); the reward head (and, for models that predict termination, the
        done head) read the state before the step and the action and write
        ``("next", "reward")`` (``("next", "done")``, ``("next",
        "terminated")``); the decoder reads ``det_state``, ``stoch_state``
        and writes ``reco_observation``. So torchrl code that composes world
        models, and :class:`~rssm_mpc.envs.ImaginationEnv`, can drive it.
        """
        from torchrl.modules import WorldModel

        nxt = keys.NEXT
        dynamics = TensorDictModule(
            _Dynamics(self, sample),
            in_keys=[keys.DET_STATE, keys.STOCH_STATE, keys.ACTION],
            out_keys=[(nxt, keys.DET_STATE), (nxt, keys.STOCH_STATE)],
        )
        reward = TensorDictModule(
            _Step(self, "reward"),
            in_keys=[keys.DET_STATE, keys.STOCH_STATE, keys.ACTION],
            out_keys=[(nxt, keys.REWARD)],
        )
        done = None
        if self.predicts_termination:
            done = TensorDictModule(
                _Termination(self),
                in_keys=[keys.DET_STATE, keys.STOCH_STATE, keys.ACTION],
                out_keys=[(nxt, keys.TERMINATION_LOGIT), (nxt, keys.TERMINATED), (nxt, keys.DONE)],
            )
        encoder = TensorDictModule(
            _Step(self, "posterior", sample), in_keys=[keys.DET_STATE, keys.OBSERVATION],
            out_keys=[keys.STOCH_STATE, keys.POSTERIOR_LOGITS],
        )  # fmt: skip
        return WorldModel(encoder, dynamics, reward, done_head=done, decoder=self.decoder_module())


class _Step(nn.Module):
    """Adapter exposing one RSSM method as a tensor-in, tensor-out module."""

    def __init__(self, rssm: "LatentDynamicsModel", method: str, sample: bool | None = None):
        super().__init__()
        self.rssm = rssm
        self.method = method
        self.sample = sample

    def forward(self, *tensors: torch.Tensor):
        fn = getattr(self.rssm, self.method)
        if self.sample is None:
            return fn(*tensors)
        latent = fn(*tensors, sample=self.sample)
        return latent.sample, latent.logits.flatten(-2)


class _Termination(nn.Module):
    """The termination logit, and the predicted flags (logit > 0) torchrl envs expect."""

    def __init__(self, model: "LatentDynamicsModel"):
        super().__init__()
        self.model = model

    def forward(self, h: torch.Tensor, s: torch.Tensor, action: torch.Tensor):
        logit = self.model.termination_logit(h, s, action.to(h.dtype))
        flag = logit > 0
        return logit, flag, flag.clone()


class _Dynamics(nn.Module):
    """One imagined step: ``h' = sequence_step(h, s, a)``, then ``s' ~ prior(h')``."""

    def __init__(self, model: "LatentDynamicsModel", sample: bool):
        super().__init__()
        self.model = model
        self.sample = sample

    def forward(self, h: torch.Tensor, s: torch.Tensor, action: torch.Tensor):
        h_next = self.model.sequence_step(h, s, action.to(h.dtype))
        return h_next, self.model.prior(h_next, self.sample).sample
