"""The interface every world model of this package offers (the RSSM, the oracles).

A model's latent state is a pair ``(h, s)`` of flat tensors: ``h``
``[*batch, det_size]`` (deterministic) and ``s`` ``[*batch, stoch_size]``.
Subclasses implement the single steps (:meth:`initial_state`,
:meth:`posterior`, :meth:`prior`, :meth:`sequence_step`, :meth:`reward`,
:meth:`decode`); this base class builds the sequence operations and the
:class:`~tensordict.nn.TensorDictModule` views on them, so the planner, the
imagination env, the MPC agent and the diagnostics work with any of them.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from rssm_mpc import keys


class Latent(NamedTuple):
    """A stochastic-state draw: what :meth:`RSSM.prior` and :meth:`RSSM.posterior` return.

    Attributes:
        sample: ``[*batch, num_categoricals * num_classes]`` flattened one-hot
            sample (straight-through gradients when grad is enabled).
        probs: ``[*batch, num_categoricals, num_classes]`` class probabilities
            (uniform mix included): the distribution.
        logits: ``[*batch, num_categoricals, num_classes]`` normalised log
            probabilities of the same distribution.
    """

    sample: torch.Tensor
    probs: torch.Tensor
    logits: torch.Tensor



class LatentDynamicsModel(nn.Module):
    """Base class: sequence operations and TensorDict modules from the single steps."""

    det_size: int
    stoch_size: int
    #: Whether :meth:`termination_logit` predicts the end of an episode (a failure, not a time limit).
    predicts_termination: bool = False

    @property
    def device(self) -> torch.device:
        return next(iter(self.buffers()), torch.zeros(())).device

    def termination_logit(self, h: torch.Tensor, s: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Logit ``[*batch, 1]`` that taking ``action`` in ``(h, s)`` ends the episode (models that predict it)."""
        raise NotImplementedError(f"{type(self).__name__} does not predict termination")

    def observe_sequence(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
        state: tuple[torch.Tensor, torch.Tensor] | None = None,
        sample: bool = True,
    ) -> dict[str, torch.Tensor]:
        """Filter a sequence through the posterior.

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
        matmul_dtype: torch.dtype | None = None,
    ) -> dict[str, torch.Tensor]:
        """Roll the prior open-loop from ``(h, s)`` under an action sequence.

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
            matmul_dtype: precision of the matrix products where a model can
                lower it (the RSSM's ``torch.bfloat16``); ignored otherwise.

        Returns:
            ``reward_preds`` ``[N, H, 1]``: ``r_k`` for ``k = 0..H-1`` (reward of
            ``actions[:, k]``); for models that predict termination,
            ``termination_logits`` ``[N, H, 1]`` (that ``actions[:, k]`` ends
            the episode); ``det_states``, ``stoch_states`` ``[N, H, *]``:
            the latent states ``z_1 .. z_H`` after each action; and, if
            ``decode``, ``obs_preds`` ``[N, H, obs_dim]``: ``o_1 .. o_H``.
        """
        horizon, batch = actions.shape[-2], actions.shape[:-2]
        h, s = h.expand(*batch, h.shape[-1]), s.expand(*batch, s.shape[-1])
        rewards, terminations, hs, ss = [], [], [], []
        for k in range(horizon):
            a = actions[..., k, :]
            rewards.append(self.reward(h, s, a))
            if self.predicts_termination:
                terminations.append(self.termination_logit(h, s, a))
            if not states and k == horizon - 1:
                break
            h = self.sequence_step(h, s, a)
            s = self.prior(h, sample).sample
            hs.append(h)
            ss.append(s)
        out = {"reward_preds": torch.stack(rewards, -2)}
        if terminations:
            out["termination_logits"] = torch.stack(terminations, -2)
        if not states:
            return out
        out["det_states"] = torch.stack(hs, -2)
        out["stoch_states"] = torch.stack(ss, -2)
        if decode:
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
