"""Rolling out in the world model's imagination, as a torchrl environment."""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.data import Composite, TensorSpec, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from rssm_mpc import keys


class ImaginationEnv(ModelBasedEnvBase):
    """A batch-unlocked torchrl env whose dynamics are an RSSM's prior.

    Its observation (and state) is the latent state: ``det_state`` ``[det_size]``
    and ``stoch_state`` ``[stoch_size]``. A step reads them with ``action``,
    writes ``("next", "reward")`` (the reward of that action from the current
    latent state) and the next latent state (GRU step, then a prior draw).

    Besides ``env.rollout`` it has the batched fast path :meth:`imagine` that
    :class:`~rssm_mpc.planners.CEMPlanner` uses when present.

    Args:
        model: an :class:`~rssm_mpc.models.RSSM` (or anything with the same
            ``imagine``, ``initial_state``, ``*_module`` methods and sizes: a
            :class:`~rssm_mpc.models.LatentDynamicsModel`).
        action_spec: the real env's action spec (bounds are kept).
        sample: sample the prior at each step (``False``: its mode).
        dtype: precision of the :meth:`imagine` fast path. ``torch.bfloat16``
            runs a low-precision copy of the model (refreshed whenever the
            model's weights change); rewards come back in float32.
            ``env.rollout`` always runs the model itself.
    """

    def __init__(self, model, action_spec: TensorSpec, sample: bool = True, dtype: torch.dtype = torch.float32):
        world_model = TensorDictSequential(
            model.reward_module(),
            model.transition_module(),
            model.prior_module(sample=sample),
        )
        super().__init__(world_model, device=model.device)
        self.rssm = model
        self.sample = sample
        self.dtype = dtype
        self._shadow = None
        self._shadow_version = None
        latent = Composite(
            {
                keys.DET_STATE: Unbounded((model.det_size,), device=self.device),
                keys.STOCH_STATE: Unbounded((model.stoch_size,), device=self.device),
            },
            device=self.device,
        )
        self.observation_spec = latent.clone()
        self.state_spec = latent.clone()
        self.action_spec = action_spec.clone().to(self.device)
        self.reward_spec = Unbounded((1,), device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        batch = tensordict.batch_size if tensordict is not None else self.batch_size
        h, s = self.rssm.initial_state(tuple(batch), self.device)
        out = TensorDict({keys.DET_STATE: h, keys.STOCH_STATE: s}, batch_size=batch, device=self.device)
        if tensordict is not None:
            # A given latent state is where imagination starts.
            out.update(tensordict.select(keys.DET_STATE, keys.STOCH_STATE, strict=False))
        return out

    @torch.no_grad()
    def imagine(self, tensordict: TensorDictBase, actions: torch.Tensor, states: bool = True) -> TensorDictBase:
        """Batched open-loop rollout: the fast path of :class:`~rssm_mpc.planners.CEMPlanner`.

        Args:
            tensordict: ``[*B]`` start states (``det_state``, ``stoch_state``).
            actions: ``[*B, H, *action_shape]``.
            states: also return the imagined latent states (a planner needs
                them only for a terminal value); without them the model may
                skip the transition after the last action.

        Returns:
            ``[*B, H]`` tensordict shaped like ``env.rollout``'s output:
            ``("next", "reward")``, ``("next", "det_state")``,
            ``("next", "stoch_state")``.
        """
        batch = tensordict.batch_size
        horizon = actions.shape[len(batch)]
        model = self._imagination_model()
        h = tensordict.get(keys.DET_STATE).reshape(-1, self.rssm.det_size).to(self.dtype)
        s = tensordict.get(keys.STOCH_STATE).reshape(-1, self.rssm.stoch_size).to(self.dtype)
        flat_actions = actions.reshape(h.shape[0], horizon, -1).to(self.dtype)
        out = model.imagine(h, s, flat_actions, sample=self.sample, decode=False, states=states)
        shape = (*batch, horizon)
        entries = {keys.REWARD: out["reward_preds"].reshape(*shape, 1).float()}
        if states:
            entries[keys.DET_STATE] = out["det_states"].reshape(*shape, -1).float()
            entries[keys.STOCH_STATE] = out["stoch_states"].reshape(*shape, -1).float()
        return TensorDict({keys.NEXT: entries}, batch_size=shape, device=h.device)

    def _imagination_model(self):
        """The model itself, or its low-precision copy, re-made when the weights have changed."""
        if self.dtype == torch.float32:
            return self.rssm
        version = sum(t._version for t in (*self.rssm.parameters(), *self.rssm.buffers()))
        if self._shadow is None or version != self._shadow_version:
            self._shadow = copy.deepcopy(self.rssm).to(self.dtype).eval()
            self._shadow_version = version
        return self._shadow
