"""Rolling out in the world model's imagination, as a torchrl environment."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.data import Categorical, Composite, TensorSpec, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from rssm_mpc import keys


def _unexpand(tensor: torch.Tensor, batch_dims: int) -> torch.Tensor:
    """``tensor`` with every batch dimension of stride 0 (an ``expand``) narrowed to size 1: a view."""
    for dim in range(batch_dims):
        if tensor.stride(dim) == 0 and tensor.shape[dim] > 1:
            tensor = tensor.narrow(dim, 0, 1)
    return tensor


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
        dtype: precision of the matrix products of the :meth:`imagine` fast
            path (``matmul_dtype`` of :meth:`RSSM.imagine`); ``torch.bfloat16``
            is several times faster on CPUs with bfloat16 units. States,
            rewards and sampling stay in float32; ``env.rollout`` always runs
            in the model's own precision.
    """

    def __init__(self, model, action_spec: TensorSpec, sample: bool = True, dtype: torch.dtype = torch.float32):
        # Reward and termination read the state before the step; then the transition and the prior draw.
        steps = [model.reward_module()]
        if model.predicts_termination:
            steps.append(model.termination_module())
        world_model = TensorDictSequential(*steps, model.transition_module(), model.prior_module(sample=sample))
        super().__init__(world_model, device=model.device)
        self.rssm = model
        self.sample = sample
        self.dtype = dtype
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
        if model.predicts_termination:
            flag = Categorical(2, shape=(1,), dtype=torch.bool, device=self.device)
            self.full_done_spec = Composite({keys.DONE: flag.clone(), keys.TERMINATED: flag.clone()}, device=self.device)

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
            ``("next", "stoch_state")``; for a model that predicts termination
            also ``("next", "termination_logit")`` and the flags
            ``("next", "terminated")``, ``("next", "done")`` (logit > 0).
        """
        batch = tensordict.batch_size
        horizon = actions.shape[len(batch)]
        # A start state expanded over candidates (stride 0) reaches the model un-expanded,
        # so that its first-step products are paid once per start, not once per candidate.
        h = _unexpand(tensordict.get(keys.DET_STATE), len(batch))
        s = _unexpand(tensordict.get(keys.STOCH_STATE), len(batch))
        actions = actions.reshape(*batch, horizon, -1)
        matmul_dtype = None if self.dtype == torch.float32 else self.dtype
        out = self.rssm.imagine(h, s, actions, sample=self.sample, decode=False, states=states, matmul_dtype=matmul_dtype)
        shape = (*batch, horizon)
        entries = {keys.REWARD: out["reward_preds"].reshape(*shape, 1).float()}
        if "termination_logits" in out:
            logit = out["termination_logits"].reshape(*shape, 1).float()
            entries[keys.TERMINATION_LOGIT] = logit
            entries[keys.TERMINATED], entries[keys.DONE] = logit > 0, logit > 0
        if states:
            entries[keys.DET_STATE] = out["det_states"].reshape(*shape, -1).float()
            entries[keys.STOCH_STATE] = out["stoch_states"].reshape(*shape, -1).float()
        return TensorDict({keys.NEXT: entries}, batch_size=shape, device=h.device)
