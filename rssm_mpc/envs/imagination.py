"""Rolling out in a world model's imagination, as a torchrl environment."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.data import Categorical, Composite, TensorSpec, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from rssm_mpc import keys


def _unexpand(tensor: torch.Tensor, batch_dims: int) -> torch.Tensor:
    """``tensor`` with every batch dimension of stride 0 (an ``expand``) narrowed to size 1: a view."""
    for dim in range(batch_dims):
        if tensor.stride(dim) == 0 and tensor.shape[dim] > 1:
            tensor = tensor.narrow(dim, 0, 1)
    return tensor


def _is_torchrl_world_model(model) -> bool:
    """A torchrl ``WorldModel`` (or anything shaped like one: a ``step_module`` and an ``encoder``)."""
    return isinstance(model, TensorDictModuleBase) and hasattr(model, "step_module") and hasattr(model, "encoder")


class _NextToRoot(TensorDictModuleBase):
    """Runs a torchrl ``WorldModel``'s step and moves what it writes under ``"next"`` to the root.

    ``ModelBasedEnvBase._step`` expects the next state, reward and done at the
    root (it nests them under ``"next"`` itself); ``WorldModel`` writes them
    under ``"next"``, as a real env's step output reads.
    """

    def __init__(self, step_module):
        super().__init__()
        self.step_module = step_module
        self.in_keys = list(step_module.in_keys)
        self.out_keys = [
            key[1:] if isinstance(key, tuple) and key[0] == keys.NEXT else key for key in step_module.out_keys
        ]
        self.out_keys = [key[0] if isinstance(key, tuple) and len(key) == 1 else key for key in self.out_keys]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.step_module(tensordict)
        nxt = out.pop(keys.NEXT, None)
        if nxt is not None:
            out.update(nxt)
        return out


class ImaginationEnv(ModelBasedEnvBase):
    """A batch-unlocked torchrl env whose dynamics are a world model's prior.

    With one of this package's world models (a
    :class:`~rssm_mpc.models.LatentDynamicsModel`: the RSSM, the oracles), the
    observation (and state) is the latent state: ``det_state`` ``[det_size]``
    and ``stoch_state`` ``[stoch_size]``. A step reads them with ``action``,
    writes ``("next", "reward")`` (the reward of that action from the current
    latent state), for models that predict it the termination logit and
    flags, and the next latent state (GRU step, then a prior draw).

    It also accepts a torchrl :class:`~torchrl.modules.WorldModel` that is not
    ours: its ``step_module`` (dynamics, reward head, optional done head)
    drives each step, and its latent entries are the env's observation.
    Their specs come from ``latent_spec``, or, without one, from one probe
    step of the world model's encoder and dynamics on zeros (which needs the
    encoder to start with a ``Linear`` layer, to size the observation).

    Beside ``env.rollout`` it has a batched fast path, :meth:`imagine`, that
    every planner of :mod:`rssm_mpc.planners` calls when it is there. What it
    adds over torchrl's own ``WorldModelEnv``: it is batch-unlocked (a planner
    expands one start state to ``[*B, N]`` candidates, which ``WorldModelEnv``'s
    fixed batch size rejects), its start state shared by the candidates is
    computed once, and it carries a world model's termination probability.

    Args:
        model: a :class:`~rssm_mpc.models.LatentDynamicsModel`, or a torchrl
            ``WorldModel``.
        action_spec: the real env's action spec (bounds are kept).
        sample: sample the prior at each step (``False``: its mode; our
            models only, a torchrl ``WorldModel`` decides for itself).
        latent_spec: the latent entries' specs of a torchrl ``WorldModel``
            (a ``Composite``); ignored for our models, which know their sizes.
    """

    def __init__(self, model, action_spec: TensorSpec, sample: bool = True, latent_spec: Composite | None = None):
        device = _model_device(model)
        self.foreign = _is_torchrl_world_model(model)
        if self.foreign:
            world_model = _NextToRoot(model.step_module)
            latent = latent_spec if latent_spec is not None else _probe_latent_spec(model, action_spec)
        else:
            # Reward and termination read the state before the step; then the transition and the prior draw.
            steps = [model.reward_module()]
            if model.predicts_termination:
                steps.append(model.termination_module())
            world_model = TensorDictSequential(*steps, model.transition_module(), model.prior_module(sample=sample))
            latent = Composite(
                {
                    keys.DET_STATE: Unbounded((model.det_size,)),
                    keys.STOCH_STATE: Unbounded((model.stoch_size,)),
                }
            )
        super().__init__(world_model, device=device)
        self.model = model
        self.sample = sample
        latent = latent.clone().to(self.device)
        self.latent_keys = sorted(latent.keys(True, True), key=str)
        self.observation_spec = latent.clone()
        self.state_spec = latent.clone()
        self.action_spec = action_spec.clone().to(self.device)
        self.reward_spec = Unbounded((1,), device=self.device)
        terminates = (
            (keys.NEXT, keys.DONE) in set(model.step_module.out_keys) if self.foreign else model.predicts_termination
        )
        if terminates:
            flag = Categorical(2, shape=(1,), dtype=torch.bool, device=self.device)
            self.full_done_spec = Composite(
                {keys.DONE: flag.clone(), keys.TERMINATED: flag.clone()}, device=self.device
            )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        batch = tensordict.batch_size if tensordict is not None else self.batch_size
        out = self.observation_spec.zero(batch)
        if not self.foreign:
            h, s = self.model.initial_state(tuple(batch), self.device)
            out.update({keys.DET_STATE: h, keys.STOCH_STATE: s})
        if tensordict is not None:
            # A given latent state is where imagination starts.
            out.update(tensordict.select(*self.latent_keys, strict=False))
        return out

    @property
    def confidence_signals(self) -> frozenset[str]:
        """The confidence entries :meth:`imagine` can write (``confidence=True``): the model's signals."""
        return frozenset() if self.foreign else frozenset(self.model.confidence_signals)

    @property
    def calibration(self) -> dict[str, float]:
        """The model's calibrated confidence thresholds (signal -> largest confident value)."""
        return {} if self.foreign else dict(self.model.calibration)

    @property
    def error_calibration(self) -> dict | None:
        """The model's k-step errors on held-out episodes, which a tightened constraint reads (``None``: none)."""
        return None if self.foreign else getattr(self.model, "error_calibration", None)

    def set_propagation(self, mode: str) -> None:
        """An ensemble's propagation of the candidates through its members (``all`` | ``ts_inf`` | ``ts1``)."""
        setter = None if self.foreign else getattr(self.model, "set_propagation", None)
        if setter is None:
            kind = type(self.model).__name__
            raise ValueError(f"propagation applies to an ensemble of world models; this env's is {kind}")
        setter(mode)

    @property
    def predicts_observations(self) -> bool:
        """Whether :meth:`imagine` can write the predicted observations (``observations=True``)."""
        return not self.foreign

    def imagine(
        self,
        tensordict: TensorDictBase,
        actions: torch.Tensor,
        states: bool = True,
        confidence=False,
        observations: bool = False,
    ) -> TensorDictBase:
        """Batched open-loop rollout: the fast path of the planners.

        Differentiable when gradients are on (a gradient-based planner);
        without them a world model may run a faster kernel (the RSSM's fused
        loop).

        Args:
            tensordict: ``[*B]`` start states (the latent entries).
            actions: ``[*B, H, *action_shape]``.
            states: also return the imagined latent states (a planner needs
                them only for a terminal value); without them the model may
                skip the transition after the last action.
            confidence: also write the model's :attr:`confidence_signals` of
                each step (``("next", "disagreement")`` ...; ``True``: all of
                them, or a collection of the names wanted), and, where the
                model has a calibrated threshold for a signal written,
                ``("next", "confident")``: every such signal within its threshold.
            observations: also write the predicted observations ``("next",
                "observation")`` (the model's decoder on each imagined state).

        Returns:
            ``[*B, H]`` tensordict shaped like ``env.rollout``'s output:
            ``("next", "reward")`` and the ``"next"`` latent entries; for a
            model that predicts termination also ``("next",
            "termination_logit")`` (ours) and the flags ``("next",
            "terminated")``, ``("next", "done")``.
        """
        if self.foreign:
            if confidence or observations:
                raise ValueError("ImaginationEnv: a torchrl WorldModel gives no confidence signal or observations")
            return self._imagine_steps(tensordict, actions)
        batch = tensordict.batch_size
        horizon = actions.shape[len(batch)]
        # A start state expanded over candidates (stride 0) reaches the model un-expanded,
        # so that its first-step products are paid once per start, not once per candidate.
        h = _unexpand(tensordict.get(keys.DET_STATE), len(batch))
        s = _unexpand(tensordict.get(keys.STOCH_STATE), len(batch))
        actions = actions.reshape(*batch, horizon, -1)
        extra = {"confidence": confidence} if confidence else {}
        decode = bool(observations)
        out = self.model.imagine(h, s, actions, sample=self.sample, decode=decode, states=states or decode, **extra)
        shape = (*batch, horizon)
        entries = {keys.REWARD: out["reward_preds"].reshape(*shape, 1).float()}
        if "termination_logits" in out:
            logit = out["termination_logits"].reshape(*shape, 1).float()
            entries[keys.TERMINATION_LOGIT] = logit
            entries[keys.TERMINATED], entries[keys.DONE] = logit > 0, logit > 0
        if confidence:
            confident = None
            calibration = self.model.calibration
            for name in self.model.confidence_signals:
                if name not in out:
                    continue
                entries[name] = out[name].reshape(*shape, 1).float()
                if name in calibration:
                    ok = entries[name] <= calibration[name]
                    confident = ok if confident is None else confident & ok
            if confident is not None:
                entries[keys.CONFIDENT] = confident
        if observations:
            entries[keys.OBSERVATION] = out["obs_preds"].reshape(*shape, -1).float()
        if states:
            entries[keys.DET_STATE] = out["det_states"].reshape(*shape, -1).float()
            entries[keys.STOCH_STATE] = out["stoch_states"].reshape(*shape, -1).float()
        return TensorDict({keys.NEXT: entries}, batch_size=shape, device=h.device)

    def _imagine_steps(self, tensordict: TensorDictBase, actions: torch.Tensor) -> TensorDictBase:
        """:meth:`imagine` for a torchrl ``WorldModel``: its step module, H times, without the rollout machinery."""
        batch = tensordict.batch_size
        horizon = actions.shape[len(batch)]
        state = tensordict.select(*self.latent_keys).expand(batch).clone(False)
        spec_keys = set(self.latent_keys) | {keys.REWARD, keys.DONE, keys.TERMINATED}
        steps = []
        for k in range(horizon):
            state.set(self.action_key, actions.select(len(batch), k))
            out = self.world_model(state.clone(False))
            nxt = out.select(*spec_keys, strict=False)
            steps.append(nxt)
            state = nxt.select(*self.latent_keys)
        return TensorDict({keys.NEXT: torch.stack(steps, len(batch))}, batch_size=(*batch, horizon), device=self.device)


def _model_device(model) -> torch.device:
    device = getattr(model, "device", None)
    if isinstance(device, torch.device):
        return device
    param = next(iter(model.parameters()), None) if hasattr(model, "parameters") else None
    return param.device if param is not None else torch.device("cpu")


def _probe_latent_spec(model, action_spec: TensorSpec) -> Composite:
    """The latent entries of a torchrl ``WorldModel``, from one step of its encoder and dynamics on zeros."""
    first = next((m for m in model.encoder.modules() if isinstance(m, torch.nn.Linear)), None)
    obs_keys = list(model.encoder.in_keys)
    if first is None or len(obs_keys) != 1:
        raise ValueError(
            "ImaginationEnv: cannot size this WorldModel's latent state (its encoder does not start with a Linear "
            "layer reading one entry); pass latent_spec=Composite({<latent key>: Unbounded((<size>,))})"
        )
    probe = TensorDict({obs_keys[0]: torch.zeros(1, first.in_features, device=first.weight.device)}, [1])
    with torch.no_grad():
        encoded = model.encode(probe)
        encoded.set(keys.ACTION, action_spec.zero((1,)).to(first.weight.device))
        stepped = model.step_module(encoded)
    latent = {}
    for key in stepped.get(keys.NEXT).keys(True, True):
        if key in (keys.REWARD, keys.DONE, keys.TERMINATED) or (
            isinstance(key, tuple) and key[-1] in (keys.REWARD, keys.DONE)
        ):
            continue
        latent[key] = Unbounded(stepped.get((keys.NEXT, *((key,) if isinstance(key, str) else key))).shape[1:])
    return Composite(latent)
