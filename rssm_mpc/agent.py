"""The MPC agent: encode the observation, plan in imagination, step the latent state."""

from __future__ import annotations

import warnings

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import TensorDictPrimer

from rssm_mpc import keys
from rssm_mpc.models.base import LatentDynamicsModel
from rssm_mpc.planners.base import PlannerBase, episode_start_mask


class MPCAgent(TensorDictModuleBase):
    """A torchrl policy that plans with a world model at every step.

    At each call, for every batch element::

        h_t           <- td["det_state"]   (zeros at an episode start or when absent)
        s_t           ~  posterior(h_t, o_t)          # encode first ...
        a_t           =  planner({h_t, s_t, ...})     # ... then plan from the current latent
        h_{t+1}       =  sequence_step(h_t, s_t, a_t) # ... then step with the executed action

    It writes ``det_state`` (``h_t``), ``stoch_state`` (``s_t``), ``action``
    and, like torchrl's recurrent modules, ``("next", "det_state")`` =
    ``h_{t+1}`` (and the planner's ``("next", "cem_plan")``), which
    ``env.rollout`` and the collectors carry to the next step. Episode starts
    are read from ``is_init`` (torchrl's ``InitTracker``) or
    ``step_count == 0`` (``StepCounter``; :func:`rssm_mpc.data.make_env`
    adds it); without either, a missing ``det_state`` marks the start.

    torchrl's rollouts and collectors carry only the entries the env's specs
    declare: add :meth:`primer` to the env (as for torchrl's LSTM modules)
    and the latent state travels in the tensordict. Without it the agent
    keeps its own copy of the latent state between calls (one env, or one
    batch of envs, at a time), so a plain ``GymEnv`` works too.

    So ``env.rollout(200, policy=agent)`` on a ``GymEnv`` works, and so does
    a :class:`~torchrl.collectors.Collector` with the agent as its policy.

    Args:
        model: the world model (its ``posterior``, ``sequence_step``, ``initial_state``).
        planner: a planner over an imagination env of ``model`` (reads
            ``det_state``/``stoch_state``, writes ``action``): one of
            :mod:`rssm_mpc.planners` (a :class:`~rssm_mpc.planners.PlannerBase`,
            whose warm start the agent carries), or any torchrl
            ``MPCPlannerBase`` (planned afresh at every step).
        sample_posterior: sample the posterior (default: take its mode).
        observation_key: the real env's observation entry.
    """

    def __init__(
        self, model: LatentDynamicsModel, planner, sample_posterior: bool = False, observation_key=keys.OBSERVATION
    ):
        super().__init__()
        self.model = model
        self.planner = planner
        self.sample_posterior = sample_posterior
        self.observation_key = observation_key
        self.action_key = planner.action_key
        #: The planner's warm-start entry, carried between steps; ``None`` when it keeps none.
        self.plan_key = planner.plan_key if isinstance(planner, PlannerBase) and planner.warm_start else None
        self.in_keys = [observation_key, keys.DET_STATE] + ([self.plan_key] if self.plan_key is not None else [])
        self.out_keys = [keys.DET_STATE, keys.STOCH_STATE, self.action_key, (keys.NEXT, keys.DET_STATE)]
        if self.plan_key is not None:
            self.out_keys.append((keys.NEXT, self.plan_key))
        self._carry = None
        self._warned = False

    def reset(self) -> None:
        """Forget the carried latent state (the next call starts an episode)."""
        self._carry = None

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        obs = tensordict.get(self.observation_key).to(self.model.device, torch.float32)
        zero_h = self.model.initial_state(tuple(batch), obs.device)[0]
        h = tensordict.get(keys.DET_STATE, None)
        plan_key = self.plan_key
        carry = self._carry
        carried_by_env = h is not None and not (
            carry is not None and h.shape == carry[2].shape and torch.equal(h, carry[2])
        )
        if not carried_by_env and carry is not None and carry[0].shape[:-1] == batch:
            # The env's specs do not carry the latent state (no primer): what the tensordict
            # holds, if anything, is the previous step's. Use our own copy of h_{t+1}.
            h = carry[0]
            if plan_key is not None and carry[1] is not None:
                tensordict.set(plan_key, carry[1])
            if episode_start_mask(tensordict) is None and not self._warned:
                warnings.warn(
                    "MPCAgent: the env carries neither the latent state nor episode starts (is_init or "
                    "step_count); the agent keeps its own state and cannot see resets. Add agent.primer() "
                    "and StepCounter/InitTracker to the env, or call agent.reset() at each episode start.",
                    stacklevel=2,
                )
                self._warned = True
        elif not carried_by_env:
            h = None
        if h is None:
            h = zero_h
        else:
            starts = episode_start_mask(tensordict)
            if starts is not None:
                h = torch.where(starts.reshape(*batch, 1).to(h.device), zero_h, h)
        s = self.model.posterior(h, obs, sample=self.sample_posterior).sample
        tensordict.set(keys.DET_STATE, h)
        tensordict.set(keys.STOCH_STATE, s)
        self.planner(tensordict)
        action = tensordict.get(self.action_key)
        h_next = self.model.sequence_step(h, s, action.to(h.dtype).reshape(*batch, -1))
        tensordict.set((keys.NEXT, keys.DET_STATE), h_next)
        next_plan = tensordict.get((keys.NEXT, plan_key), None) if plan_key is not None else None
        self._carry = (h_next, next_plan, h)
        return tensordict

    def primer(self) -> TensorDictPrimer:
        """A transform declaring the agent's state entries in an env's specs (zeros at reset).

        ``TransformedEnv(env, agent.primer())`` makes rollouts and collectors
        carry ``det_state`` (and the planner's warm start) per batch element.
        """
        entries = {keys.DET_STATE: Unbounded((self.model.det_size,))}
        if self.plan_key is not None:
            entries.update(self.planner.primer().primers.items())
        return TensorDictPrimer(Composite(entries), default_value=0.0)
