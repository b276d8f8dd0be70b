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
    ``h_{t+1}`` (and the planner's ``("next", "warm_start_plan")``), which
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
        exploration_noise: std of Gaussian noise added to each executed continuous action, as a share of the
            half-range of its bounds (0: none), clamped to the bounds; the latent state steps with the action
            executed. For collecting data (an online loop), not for evaluation.
    """

    def __init__(
        self, model: LatentDynamicsModel, planner, sample_posterior: bool = False, observation_key=keys.OBSERVATION,
        exploration_noise: float = 0.0,
    ):
        super().__init__()
        if not (isinstance(exploration_noise, (int, float)) and exploration_noise >= 0):
            raise ValueError(f"exploration_noise must be a number >= 0, got {exploration_noise!r}")
        if exploration_noise > 0 and planner.action_spec.domain != "continuous":
            raise ValueError("exploration_noise applies to continuous actions; this env's actions are discrete")
        self.exploration_noise = float(exploration_noise)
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
        constraint = getattr(planner, "constraint", None)
        #: Under an action-change limit the agent hands the planner the previously executed action.
        self.limits_change = constraint is not None and getattr(constraint, "action_change", None) is not None
        if self.limits_change:
            self.in_keys.append(keys.PREVIOUS_ACTION)
            self.out_keys += [keys.PREVIOUS_ACTION, (keys.NEXT, keys.PREVIOUS_ACTION)]
        self._previous = None  # this step's previous action, while it is planned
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
        if self.limits_change:
            self._previous = self._previous_action(tensordict, carried_by_env, carry)
            tensordict.set(keys.PREVIOUS_ACTION, self._previous)
        self.planner(tensordict)
        action = self.gate(tensordict, h, s, obs)
        if self.exploration_noise > 0:
            action = self.explore(action)
            tensordict.set(self.action_key, action)
        h_next = self.model.sequence_step(h, s, action.to(h.dtype).reshape(*batch, -1))
        self.stepped(h_next)
        tensordict.set((keys.NEXT, keys.DET_STATE), h_next)
        next_plan = tensordict.get((keys.NEXT, plan_key), None) if plan_key is not None else None
        executed = None
        if self.limits_change:
            executed = tensordict.get(self.action_key).to(torch.float32)
            tensordict.set((keys.NEXT, keys.PREVIOUS_ACTION), executed)
            self._previous = None
        self._carry = (h_next, next_plan, h, executed)
        return tensordict

    def _previous_action(self, tensordict: TensorDictBase, carried_by_env: bool, carry) -> torch.Tensor:
        """The action executed before this step, per batch element (NaN at an episode start: no limit)."""
        batch = tensordict.batch_size
        shape = (*batch, self.planner.action_spec.shape.numel())
        previous = tensordict.get(keys.PREVIOUS_ACTION, None) if carried_by_env else None
        if previous is None and carry is not None and carry[3] is not None and carry[0].shape[:-1] == batch:
            previous = carry[3]
        if previous is None:
            return torch.full(shape, float("nan"), device=self.model.device)
        previous = previous.to(self.model.device, torch.float32).reshape(shape)
        starts = episode_start_mask(tensordict)
        if starts is not None:
            previous = torch.where(starts.reshape(*batch, 1).to(previous.device), float("nan"), previous)
        return previous

    def explore(self, action: torch.Tensor) -> torch.Tensor:
        """``action`` plus Gaussian noise of std ``exploration_noise`` x half the bounds' range, within the bounds."""
        space = self.planner.action_spec.space
        low = torch.as_tensor(space.low, device=action.device, dtype=action.dtype)
        high = torch.as_tensor(space.high, device=action.device, dtype=action.dtype)
        noisy = action + self.exploration_noise * (high - low) / 2 * torch.randn_like(action)
        return torch.maximum(torch.minimum(noisy, high), low)

    def gate(self, tensordict: TensorDictBase, h: torch.Tensor, s: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """The action to execute, from the planner's (``tensordict[action_key]``); the plain agent executes it."""
        return tensordict.get(self.action_key)

    def stepped(self, h_next: torch.Tensor) -> None:
        """Called with ``h_{t+1}`` once the executed action has stepped the latent state (the plain agent: no-op)."""

    def primer(self) -> TensorDictPrimer:
        """A transform declaring the agent's state entries in an env's specs (zeros at reset).

        ``TransformedEnv(env, agent.primer())`` makes rollouts and collectors
        carry ``det_state`` (and the planner's warm start) per batch element.
        """
        entries = {keys.DET_STATE: Unbounded((self.model.det_size,))}
        defaults = {keys.DET_STATE: 0.0}
        if self.limits_change:  # NaN: no previous action at an episode start
            entries[keys.PREVIOUS_ACTION] = Unbounded((self.planner.action_spec.shape.numel(),))
            defaults[keys.PREVIOUS_ACTION] = float("nan")
        if self.plan_key is not None:
            entries.update(self.planner.primer().primers.items())
            defaults[self.plan_key] = 0.0
        return TensorDictPrimer(Composite(entries), default_value=defaults)


class SafeMPCAgent(MPCAgent):
    """The MPC agent with a confidence gate: a planned action the model is unsure of is not executed as planned.

    At every step the gate imagines one step of the planned action ``a_plan`` from the current latent state
    and reads the model's confidence signals against its calibrated thresholds (``model.calibration``, from
    :func:`~rssm_mpc.diagnostics.calibrate_confidence`). A confident action is executed unchanged. Otherwise
    (*safe mode*) it tries the smaller steps ``a_ref + 2^-k (a_plan - a_ref)``, ``k = 1..steps``, from the
    reference action ``a_ref`` and executes the first one the model is confident of, or ``a_ref`` itself when
    none is. ``a_ref`` is the last executed action whose outcome the model predicted right (its one-step
    prediction error, once the next observation is seen, within the calibrated ``one_step_error``), and the
    centre of the action space at an episode start.

    When the planner declares a :class:`~rssm_mpc.planners.Constraint`, the gate keeps to it too: each
    candidate first action is imagined over the planner's horizon, followed by the rest of the plan (the
    planner's shifted warm start; one step when it keeps none), and a smaller step must also respect the
    limit there (with a tightened constraint, ``constraint.tighten``, less the planner's margin at each step, and
    the plan itself must keep it too: a multi-step gate). A known limit outranks the model's doubt: when no
    smaller step is both confident and feasible, the gate executes the first feasible candidate (the plan
    itself when it is feasible), and when none is feasible the one of least predicted excess. Without this,
    the gate shrinks exactly the actions that keep a system within its limits (a braking torque is a large
    action). Under an action-change limit the candidates (and the rest of the plan after them) are moved
    within it before they are checked.

    It writes, beside :class:`MPCAgent`'s entries: ``safe_mode`` (bool ``[*batch, 1]``: the planned action
    was replaced), the gated signal of the planned action (``[*batch, 1]``, under the signal's name, e.g.
    ``disagreement``) and ``planned_action`` (what the planner proposed). :attr:`interventions` counts the
    replaced actions.

    Args:
        model, planner, sample_posterior, observation_key: as :class:`MPCAgent` (continuous actions).
        signal: the confidence signal gated on (``disagreement`` for an ensemble, ``prior_entropy`` for one
            RSSM; ``None``: ``disagreement`` where the model gives it, else ``prior_entropy``).
        steps: the smaller steps tried (``k = 1..steps``).
        surprise: also flag the plan (whatever its signal) when the model mispredicted the previous step's
            outcome (beyond its calibrated ``one_step_error``): the ensemble's members can share an error and
            agree where they are all wrong, which the outcome shows and the signal does not.
    """

    def __init__(self, model: LatentDynamicsModel, planner, sample_posterior: bool = False,
                 observation_key=keys.OBSERVATION, signal: str | None = None, steps: int = 4,
                 surprise: bool = True, exploration_noise: float = 0.0):  # fmt: skip
        super().__init__(model, planner, sample_posterior, observation_key, exploration_noise)
        offered = model.confidence_signals
        if signal is None:
            signal = "disagreement" if "disagreement" in offered else "prior_entropy"
        if signal not in offered:
            raise ValueError(
                f"agent.safe: the gate reads the {signal!r} signal, which {type(model).__name__} does not give "
                f"(it gives: {', '.join(sorted(offered)) or 'none'}); a known-dynamics model has no confidence signal"
            )
        if signal not in model.calibration or "one_step_error" not in model.calibration:
            raise ValueError(
                f"agent.safe: the model has no calibrated {signal!r} and one_step_error thresholds "
                f"(calibrated: {', '.join(sorted(model.calibration)) or 'none'}); calibrate it on held-out data "
                "(rssm_mpc.diagnostics.calibrate_confidence; training runs save the thresholds with the checkpoint)"
            )
        if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
            raise ValueError(f"agent.safe_steps must be a positive integer, got {steps!r}")
        spec = planner.action_spec
        if spec.domain != "continuous":
            raise ValueError("agent.safe: the gate's smaller steps need continuous actions")
        self.signal, self.steps, self.surprise = signal, steps, bool(surprise)
        #: The planner's safety limits: the smaller steps keep to its observation limit (``None``, or none
        #: set: confidence alone decides) and the executed action to its change limit.
        self.constraint = getattr(planner, "constraint", None)
        self._limited = self.constraint if self.constraint is not None and self.constraint.limits_observations else None
        #: A tightened constraint's margin per imagined step (the planner's): the gate judges the plan and
        #: every smaller step over the horizon with it, and replaces a plan that fails it (``None``: no margin).
        self._margin = getattr(getattr(planner, "objective", None), "margin", None) if self._limited else None
        self.out_keys = [*self.out_keys, keys.SAFE_MODE, signal, keys.PLANNED_ACTION]
        low, high = spec.space.low.reshape(-1).float(), spec.space.high.reshape(-1).float()
        self.register_buffer("_centre", (low + high) / 2, persistent=False)
        #: Planned actions the gate replaced.
        self.interventions = 0
        self._memory = None  # (a_ref, predicted next observation, executed action) of the previous step

    def reset(self) -> None:
        super().reset()
        self._memory = None

    def gate(self, tensordict: TensorDictBase, h: torch.Tensor, s: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        model, batch = self.model, tensordict.batch_size
        planned = tensordict.get(self.action_key)
        a_plan = planned.reshape(*batch, -1).to(h.dtype)
        reference, surprised = self._reference(tensordict, obs, a_plan)
        fractions = 2.0 ** -torch.arange(0, self.steps + 1, device=h.device, dtype=h.dtype)  # 1, 1/2, .. 2^-steps
        candidates = reference[..., None, :] + fractions[:, None] * (a_plan - reference)[..., None, :]
        candidates = torch.cat([candidates, reference[..., None, :]], -2)  # [*B, steps + 2, act]
        if self.limits_change:  # the reference may lie farther from the previous action than the limit allows
            candidates = self.constraint.limit_change(candidates, self._previous[..., None, :].to(candidates.dtype))
        sequences = self._sequences(tensordict, candidates)  # [*B, steps + 2, T, act]
        # The gate draws its latent samples from a copy of the random state: where it lets the plan through, the
        # run goes on exactly as the plain agent's would (so the two compare step for step).
        devices = [h.device] if h.device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices):
            out = model.imagine(h[..., None, :], s[..., None, :], sequences, decode=self._limited is not None,
                                confidence=(self.signal,))  # fmt: skip
        signal = out[self.signal][..., 0, 0]  # [*B, steps + 2]
        passes = signal <= model.calibration[self.signal]
        if self.surprise:  # the model was just shown wrong here: the plan is not executed as it stands
            passes[..., 0] &= ~surprised
        passes[..., -1] = True  # the reference is executed when no step passes
        if self._limited is None:
            choice = passes.float().argmax(-1)  # the first that passes
        else:
            margin = None if self._margin is None else self._margin[: sequences.shape[-2]].to(h.device)
            cost = self._limited.excess(out["obs_preds"].float(), margin).sum(-1)  # [*B, steps + 2]
            feasible = cost <= 0
            # The first (in the order plan, 1/2, .., 2^-steps, reference) that is confident and feasible (the
            # plan itself need only be confident, unless the margin is tightened: then a plan that fails it
            # over its horizon gives way too), else the first feasible, else the one of least excess.
            first = passes.clone()
            first[..., -1] = signal[..., -1] <= model.calibration[self.signal]
            checked = 0 if self._margin is not None else 1
            first[..., checked:] &= feasible[..., checked:]
            choice = torch.where(
                first.any(-1), first.float().argmax(-1),
                torch.where(feasible.any(-1), feasible.float().argmax(-1), cost.argmin(-1)),
            )  # fmt: skip
        action = candidates.gather(-2, choice[..., None, None].expand(*batch, 1, a_plan.shape[-1]))[..., 0, :]
        replaced = choice > 0
        self.interventions += int(replaced.sum())
        executed = self.planner.action_spec.project(action.reshape(planned.shape).to(planned.dtype))
        action = executed.reshape(action.shape).to(action.dtype)
        tensordict.set(keys.PLANNED_ACTION, planned)
        tensordict.set(self.action_key, executed)
        tensordict.set(keys.SAFE_MODE, replaced.reshape(*batch, 1))
        tensordict.set(self.signal, signal[..., :1].reshape(*batch, 1))
        self._memory = (reference, None, action)
        return executed

    def _sequences(self, tensordict: TensorDictBase, candidates: torch.Tensor) -> torch.Tensor:
        """``[*B, C, T, act]``: each candidate first action followed by the rest of the plan when the gate keeps
        to a constraint (``T`` the planner's horizon; one step when the planner keeps no warm start), else
        the candidate alone (``T = 1``)."""
        if self._limited is None or self.plan_key is None:
            return candidates[..., None, :]
        shifted = tensordict.get((keys.NEXT, self.plan_key), None)
        if shifted is None:
            return candidates[..., None, :]
        batch = tuple(candidates.shape[:-2])
        tail = self.planner.plan_mean(shifted, batch)[..., :-1, :].to(candidates.dtype)
        tail = tail[..., None, :, :].expand(*candidates.shape[:-1], *tail.shape[-2:])
        sequences = torch.cat([candidates[..., None, :], tail], -2)
        if self.limits_change:  # the rest of the plan, step by step within the change limit of the new first step
            sequences = self.constraint.limit_sequence(sequences)
        return sequences

    def stepped(self, h_next: torch.Tensor) -> None:
        # What the model expects to see after the executed action, to judge it once it is seen.
        reference, _, action = self._memory
        predicted = self.model.decode(h_next, self.model.prior(h_next, sample=False).sample)
        self._memory = (reference, predicted, action)

    def _reference(
        self, tensordict: TensorDictBase, obs: torch.Tensor, a_plan: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``a_ref`` per batch element (the previous action if its outcome was predicted right, else the
        previous reference; the centre at an episode start) and whether the previous outcome surprised the
        model (``[*B]`` bool; never at an episode start)."""
        batch = tensordict.batch_size
        centre = self._centre.to(a_plan.dtype).expand_as(a_plan)
        memory = self._memory
        if memory is None or memory[0].shape != a_plan.shape:
            return centre, torch.zeros(a_plan.shape[:-1], dtype=torch.bool, device=a_plan.device)
        reference, predicted, executed = memory
        model = self.model
        error = (model.normalize_observation(predicted) - model.normalize_observation(obs)).pow(2).mean(-1).sqrt()
        right = error <= model.calibration["one_step_error"]
        reference = torch.where(right[..., None], executed, reference)
        surprised = ~right
        starts = episode_start_mask(tensordict)
        if starts is not None:
            starts = starts.reshape(tuple(batch)).to(reference.device)
            reference = torch.where(starts[..., None], centre, reference)
            surprised = surprised & ~starts
        return reference, surprised
