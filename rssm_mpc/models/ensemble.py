"""An ensemble of RSSMs behind the one world-model interface (PETS-style; Plan2Explore's disagreement).

``E`` RSSMs of the same settings, each with its own initialisation (and, as an
option, its own bootstrap of the training data), are one
:class:`~rssm_mpc.models.LatentDynamicsModel`: its latent state is the
members' states side by side, ``h [*batch, E * det]`` and ``s [*batch, E *
stoch]`` (the stochastic state holds ``E * num_categoricals`` categoricals),
so the imagination env, every planner, the diagnostic, the losses and the
checkpoints work on it unchanged. Its reward, termination logit and decoded
observation are the members' means.

Each member has its own latent space (the members are trained independently
and their class labels do not correspond), so a member's state is never
handed to another: PETS's TS1, which re-assigns each particle to a random
member at every step, is possible only where the state is shared (PETS's is
the observation). Here the propagation modes are:

* ``"all"``: every member imagines every candidate; the reward is their mean
  (what disagreement needs; E times the products of one RSSM);
* ``"ts_inf"``: each candidate is imagined by one member (candidate ``n`` by
  member ``n mod E``, fixed over the horizon): about one RSSM's products when
  the caller needs no states, so a planner ranks every candidate by one
  member's prediction; with states (a terminal value reads the whole
  ensemble's state) every member runs and only the rewards come from the
  candidate's member;
* ``"ts1"``: as ``"all"``, but the reward of each step comes from a member
  drawn afresh per candidate and step.

With ``confidence=True``, :meth:`RSSMEnsemble.imagine` also returns per
imagined step the members' disagreement (standard deviation across the
members of the standardised predicted observation and reward, averaged over
those ``obs_dim + 1`` entries), the mutual information of the categorical
latents (entropy of the members' mean distribution minus the mean of their
entropies, summed over the categoricals) and the prior's entropy (members'
mean); the population standard deviation, so one member has no disagreement (and no mutual
information).
"""

from __future__ import annotations

import torch
from torch import nn

from rssm_mpc.models.base import Latent, LatentDynamicsModel
from rssm_mpc.models.fused import StackedTrajectorySampling
from rssm_mpc.models.rssm import RSSM

#: The propagation modes of :class:`RSSMEnsemble` (see the module's docstring).
PROPAGATIONS = ("all", "ts_inf", "ts1")
BOOTSTRAPS = (False, "episodes", "windows")
BOOTSTRAP_TABLE = 4096  # episodes with their own bootstrap counts (ids wrap around past it)


def categorical_entropy(probs: torch.Tensor) -> torch.Tensor:
    """Entropy ``[...]`` (nats) of categoricals ``probs [..., C, K]``, summed over the ``C`` categoricals."""
    return -(probs * probs.clamp_min(1e-12).log()).sum((-1, -2))


class _FastPaths:
    """The members' fused kernels as one ``fast_path`` (its ``matmul_dtype`` reaches every member)."""

    def __init__(self, ensemble: "RSSMEnsemble"):
        self.ensemble = ensemble

    @property
    def matmul_dtype(self):
        return self.ensemble.members_list[0].fast_path.matmul_dtype

    @matmul_dtype.setter
    def matmul_dtype(self, dtype):
        for member in self.ensemble.members_list:
            member.fast_path.matmul_dtype = dtype

    @property
    def enabled(self) -> bool:
        """The ensemble's :attr:`RSSMEnsemble.fast_imagine` (the name this switch had before)."""
        return self.ensemble.fast_imagine

    @enabled.setter
    def enabled(self, value: bool):
        self.ensemble.fast_imagine = value

    def layers(self):
        """Every member's packed layers, or ``None`` when one of them does not take its fused kernel."""
        layers = [member.fast_path.layers() for member in self.ensemble.members_list]
        return None if any(x is None for x in layers) else layers

    def applies(self):
        return None if torch.is_grad_enabled() else self.layers()


class RSSMEnsemble(LatentDynamicsModel):
    """``members`` RSSMs trained together, imagined as one model.

    Args:
        obs_dim, action_dim: as :class:`~rssm_mpc.models.RSSM`.
        members: ensemble size ``E`` (>= 1; ``E = 1`` is one RSSM).
        propagation: ``"all"`` | ``"ts_inf"`` | ``"ts1"`` (module docstring); a
            setting of imagination only, changeable at any time
            (:meth:`set_propagation`).
        bootstrap: what each member trains on. ``False``: every member on
            every batch's windows. ``"episodes"``: a bootstrap of the data
            (PETS), by episode: each member weighs each episode by its own
            Poisson(1) count, drawn once at construction and kept in the
            checkpoint (so about a third of the episodes are out of each
            member's data and fine-tuning keeps the same resample); the
            members then disagree where few episodes went. ``"windows"``
            (or ``True``): each member on its own resample (with replacement)
            of every batch's windows, which varies the gradient noise only.
        **rssm_kwargs: every member's :class:`~rssm_mpc.models.RSSM` settings.

    Examples:
        >>> import torch
        >>> model = RSSMEnsemble(obs_dim=3, action_dim=1, members=3, det_size=32, hidden_size=32,
        ...                      num_categoricals=4, num_classes=4)
        >>> h, s = model.initial_state(2)
        >>> h.shape, s.shape
        (torch.Size([2, 96]), torch.Size([2, 48]))
        >>> out = model.imagine(h, s, torch.zeros(2, 5, 1), confidence=True)
        >>> out["reward_preds"].shape, out["disagreement"].shape
        (torch.Size([2, 5, 1]), torch.Size([2, 5, 1]))
    """

    learned = True
    #: ``ts_inf`` without states runs every member in one loop over their stacked weights where it can
    #: (:class:`~rssm_mpc.models.fused.StackedTrajectorySampling`); ``False``: one member's fused kernel after
    #: the other. The members' own fast paths are :attr:`fast_imagine` and :attr:`fast_filter`.
    fast_ts_inf = True

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        members: int = 5,
        propagation: str = "all",
        bootstrap: bool = False,
        **rssm_kwargs,
    ):
        super().__init__()
        if not isinstance(members, int) or isinstance(members, bool) or members < 1:
            raise ValueError(f"RSSMEnsemble: members must be a positive integer, got {members!r}")
        self.members_list = nn.ModuleList(RSSM(obs_dim, action_dim, **rssm_kwargs) for _ in range(members))
        first = self.members_list[0]
        if bootstrap is True:
            bootstrap = "windows"
        if not (bootstrap is False or (isinstance(bootstrap, str) and bootstrap in BOOTSTRAPS)):
            raise ValueError(
                f"RSSMEnsemble: bootstrap must be one of false, {', '.join(b for b in BOOTSTRAPS if b)}, "
                f"got {bootstrap!r}"
            )
        self.config = dict(first.config, members=members, propagation=propagation, bootstrap=bootstrap)
        self.ensemble_size = members
        self.bootstrap = bootstrap
        if bootstrap == "episodes":
            # Episode ids index this table modulo its width: every member's count of every episode.
            counts = torch.poisson(torch.ones(members, BOOTSTRAP_TABLE))
            self.register_buffer("bootstrap_counts", counts)
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.member_det, self.member_stoch = first.det_size, first.stoch_size
        self.det_size, self.stoch_size = members * first.det_size, members * first.stoch_size
        self.num_categoricals, self.num_classes = members * first.num_categoricals, first.num_classes
        self.predicts_termination = first.predicts_termination
        self.unimix = first.unimix
        self.propagation = "all"
        self.set_propagation(propagation)

    def __getstate__(self):
        # The stacked loop's weight cache is rebuilt on demand: keep it out of pickles and copies.
        return {k: v for k, v in self.__dict__.items() if k != "_stacked"}

    # ------------------------------------------------------------ settings
    def set_propagation(self, mode: str) -> None:
        """How :meth:`imagine` propagates candidates through the members (module docstring)."""
        if mode not in PROPAGATIONS:
            raise ValueError(f"RSSMEnsemble: propagation must be one of {', '.join(PROPAGATIONS)}, got {mode!r}")
        self.propagation = mode

    def members(self) -> list[LatentDynamicsModel]:
        return list(self.members_list)

    def subset(self, indices) -> RSSMEnsemble:
        """A new ensemble of the members ``indices`` (in that order), copies of their weights.

        The members train independently (each on its own ELBO, its own bootstrap counts kept), so
        any subset of a trained ensemble is a trained ensemble of that size: PETS's elites, or the
        figures of a smaller ensemble from one larger run. Standardisation and propagation carry over;
        the confidence thresholds do not (they are quantiles of the whole ensemble's signals: calibrate
        the subset anew). Torch's random stream is left as it was.
        """
        indices = [int(i) for i in indices]
        if not indices or len(set(indices)) != len(indices) or not all(0 <= i < self.ensemble_size for i in indices):
            raise ValueError(
                f"RSSMEnsemble.subset: indices must be distinct members in 0..{self.ensemble_size - 1}, got {indices}"
            )
        config = dict(self.config, members=len(indices))
        obs_dim, action_dim = config.pop("obs_dim", self.obs_dim), config.pop("action_dim", self.action_dim)
        with torch.random.fork_rng(devices=[]):  # its fresh weights are overwritten: leave the caller's draws alone
            smaller = type(self)(obs_dim, action_dim, **config)
        for new, old in zip(smaller.members_list, indices, strict=True):
            new.load_state_dict(self.members_list[old].state_dict())
        if self.bootstrap == "episodes":
            smaller.bootstrap_counts.copy_(self.bootstrap_counts[indices])
        return smaller.to(self.device).train(self.training)

    def bootstrap_weights(self, episode_ids: torch.Tensor) -> torch.Tensor:
        """``[E, *ids]``: each member's bootstrap count of each episode (``bootstrap="episodes"``)."""
        if self.bootstrap != "episodes":
            raise ValueError(f"RSSMEnsemble: bootstrap_weights needs bootstrap='episodes', not {self.bootstrap!r}")
        return self.bootstrap_counts[:, episode_ids.long().remainder(BOOTSTRAP_TABLE)]

    @property
    def confidence_signals(self) -> frozenset[str]:
        return frozenset({"prior_entropy", "disagreement", "mutual_information"})

    @property
    def device(self) -> torch.device:
        return self.members_list[0].device

    @property
    def fast_path(self) -> _FastPaths:
        """The members' fused kernels (``matmul_dtype`` set on all of them)."""
        return _FastPaths(self)

    @property
    def fast_imagine(self) -> bool:
        """Whether the members imagine through their fused kernels (:attr:`RSSM.fast_imagine`; set on all)."""
        return all(member.fast_imagine for member in self.members_list)

    @fast_imagine.setter
    def fast_imagine(self, value: bool) -> None:
        for member in self.members_list:
            member.fast_imagine = bool(value)

    @property
    def fast_filter(self) -> bool:
        """Whether the members filter with their fast filters (:attr:`RSSM.fast_filter`; set on all)."""
        return all(member.fast_filter for member in self.members_list)

    @fast_filter.setter
    def fast_filter(self, value: bool) -> None:
        for member in self.members_list:
            member.fast_filter = bool(value)

    @property
    def stacked_ts_inf(self) -> bool:
        """:attr:`fast_ts_inf` by the name it had before."""
        return self.fast_ts_inf

    @stacked_ts_inf.setter
    def stacked_ts_inf(self, value: bool) -> None:
        self.fast_ts_inf = bool(value)

    @torch.no_grad()
    def set_normalization(self, obs_loc, obs_scale, reward_loc=0.0, reward_scale=1.0) -> None:
        """Every member's standardisation (they share it: their predictions compare in one set of units)."""
        for member in self.members_list:
            member.set_normalization(obs_loc, obs_scale, reward_loc, reward_scale)

    # The members' shared standardisation (read-only views of the first member's buffers).
    #: ``(C, H, W)`` of image observations (the members'), ``None`` for a state vector.
    image_shape = property(lambda self: self.members_list[0].image_shape)
    obs_loc = property(lambda self: self.members_list[0].obs_loc)
    obs_scale = property(lambda self: self.members_list[0].obs_scale)
    reward_loc = property(lambda self: self.members_list[0].reward_loc)
    reward_scale = property(lambda self: self.members_list[0].reward_scale)

    def normalize_observation(self, obs: torch.Tensor) -> torch.Tensor:
        return self.members_list[0].normalize_observation(obs)

    def normalize_reward(self, reward: torch.Tensor) -> torch.Tensor:
        return self.members_list[0].normalize_reward(reward)

    # ------------------------------------------------------- state layout
    def split_det(self, h: torch.Tensor) -> list[torch.Tensor]:
        """Each member's ``h`` ``[*batch, det]`` (views) of the ensemble's ``[*batch, E * det]``."""
        return list(h.split(self.member_det, -1))

    def split_stoch(self, s: torch.Tensor) -> list[torch.Tensor]:
        """Each member's ``s`` ``[*batch, stoch]`` (views) of the ensemble's ``[*batch, E * stoch]``."""
        return list(s.split(self.member_stoch, -1))

    def _members_latent(self, latents: list[Latent]) -> Latent:
        return Latent(
            torch.cat([x.sample for x in latents], -1),
            torch.cat([x.probs for x in latents], -2),
            torch.cat([x.logits for x in latents], -2),
        )

    # ------------------------------------------------------ the single steps
    def initial_state(self, batch, device=None):
        states = [member.initial_state(batch, device) for member in self.members_list]
        return torch.cat([h for h, _ in states], -1), torch.cat([s for _, s in states], -1)

    def posterior(self, h: torch.Tensor, obs: torch.Tensor, sample: bool = True) -> Latent:
        return self._members_latent(
            [member.posterior(hm, obs, sample) for member, hm in zip(self.members_list, self.split_det(h))]
        )

    def prior(self, h: torch.Tensor, sample: bool = True) -> Latent:
        parts = zip(self.members_list, self.split_det(h))
        return self._members_latent([member.prior(hm, sample) for member, hm in parts])

    def sequence_step(self, h: torch.Tensor, s: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        parts = zip(self.members_list, self.split_det(h), self.split_stoch(s))
        return torch.cat([member.sequence_step(hm, sm, action) for member, hm, sm in parts], -1)

    def _member_mean(self, method: str, h, s, *args) -> torch.Tensor:
        parts = zip(self.members_list, self.split_det(h), self.split_stoch(s))
        return torch.stack([getattr(member, method)(hm, sm, *args) for member, hm, sm in parts]).mean(0)

    def reward(self, h: torch.Tensor, s: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The members' mean predicted reward ``[*batch, 1]``."""
        return self._member_mean("reward", h, s, action)

    def termination_logit(self, h: torch.Tensor, s: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The members' mean termination logit ``[*batch, 1]``."""
        if not self.predicts_termination:
            raise NotImplementedError("this ensemble was built with termination=False")
        return self._member_mean("termination_logit", h, s, action)

    def decode(self, h: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """The members' mean predicted observation ``[*batch, obs_dim]``."""
        return self._member_mean("decode", h, s)

    def observe(self, obs, actions, state=None, sample=True) -> dict[str, torch.Tensor]:
        """Each member filters the sequence on its own (its fast filter), the results side by side.

        A member draws its samples for the whole sequence before the next
        member does, so ``E = 1`` filters exactly as one RSSM.
        """
        det = self.split_det(state[0]) if state is not None else [None] * len(self.members_list)
        outs = [
            member.observe(obs, actions, None if h is None else (h, None), sample)
            for member, h in zip(self.members_list, det)
        ]
        return {
            "det_states": torch.cat([o["det_states"] for o in outs], -1),
            "stoch_states": torch.cat([o["stoch_states"] for o in outs], -1),
            "posterior_probs": torch.cat([o["posterior_probs"] for o in outs], -2),
            "posterior_logits": torch.cat([o["posterior_logits"] for o in outs], -2),
        }

    def _sequence_context(self, obs: torch.Tensor) -> list[torch.Tensor]:
        return [member._sequence_context(obs) for member in self.members_list]

    def _posterior_step(self, h, context, t, sample):
        parts = zip(self.members_list, self.split_det(h), context)
        return self._members_latent([member._posterior_step(hm, c, t, sample) for member, hm, c in parts])

    # ------------------------------------------------------------ imagination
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
        """Open-loop rollout of every member (per :attr:`propagation`); outputs as
        :meth:`LatentDynamicsModel.imagine`, plus with ``confidence`` (``True``, or the names wanted)
        ``disagreement``, ``mutual_information`` and ``prior_entropy`` ``[*batch, H, 1]`` (module docstring).

        Each member runs its own imagination (its fused kernel without
        gradients), so every candidate sees the same draws as that member
        alone would give it.
        """
        batch, horizon = actions.shape[:-2], actions.shape[-2]
        members = self.members_list
        if self.propagation == "ts_inf" and not states and not confidence and len(batch) and len(members) > 1:
            return self._imagine_split(h, s, actions, sample)
        need_states = states or confidence
        layers = self.fast_path.applies() if states else None
        if layers is not None:
            # The members' fused kernels write their states straight into the joint ones (no concatenation).
            joint = [
                torch.empty(*batch, horizon, size, device=h.device, dtype=torch.float32)
                for size in (self.det_size, self.stoch_size)
            ]
            views = zip(*(x.split(size, -1) for x, size in zip(joint, (self.member_det, self.member_stoch))))
            outs = [
                member.fast_path(lay, hm, sm, actions, sample, decode, True, out=view)
                for member, lay, hm, sm, view in zip(members, layers, self.split_det(h), self.split_stoch(s), views)
            ]
        else:
            outs = [
                member.imagine(hm, sm, actions, sample=sample, decode=decode and need_states, states=need_states)
                for member, hm, sm in zip(members, self.split_det(h), self.split_stoch(s))
            ]
        rewards = torch.stack([out["reward_preds"] for out in outs])  # [E, *batch, H, 1]
        if self.propagation == "all" or len(members) == 1:
            reward = rewards.mean(0)
        elif self.propagation == "ts_inf":
            which = torch.arange(batch[-1] if len(batch) else 1, device=rewards.device) % len(members)
            which = which.view(*([1] * max(len(batch) - 1, 0)), -1) if len(batch) else which.view(())
            reward = _pick(rewards, which.expand(batch) if len(batch) else which, horizon)
        else:  # ts1
            which = torch.randint(len(members), (*batch, horizon), device=rewards.device)
            reward = rewards.gather(0, which[None, ..., None]).squeeze(0)
        out = {"reward_preds": reward}
        if self.predicts_termination:
            out["termination_logits"] = torch.stack([o["termination_logits"] for o in outs]).mean(0)
        if confidence:
            out.update(self._confidence(outs, rewards, self._wanted(confidence)))
        if not states:
            return out
        if layers is not None:
            out["det_states"], out["stoch_states"] = joint
        else:
            out["det_states"] = torch.cat([o["det_states"] for o in outs], -1)
            out["stoch_states"] = torch.cat([o["stoch_states"] for o in outs], -1)
        if decode:
            out["obs_preds"] = torch.stack([o["obs_preds"] for o in outs]).mean(0)
        return out

    def _confidence(self, outs: list[dict], rewards: torch.Tensor, wanted: frozenset[str]) -> dict[str, torch.Tensor]:
        """The ``wanted`` signals (each costs the members' decoder or prior on every imagined state)."""
        members = self.members_list
        out = {}
        if "disagreement" in wanted:
            if "obs_preds" in outs[0]:
                obs = torch.stack([self.normalize_observation(o["obs_preds"]) for o in outs])
            else:
                obs = torch.stack(
                    [m.decode_normalized(o["det_states"], o["stoch_states"]) for m, o in zip(members, outs)]
                )
            predicted = torch.cat([obs, self.normalize_reward(rewards)], -1)
            out["disagreement"] = predicted.std(0, unbiased=False).mean(-1, keepdim=True)
        if wanted & {"mutual_information", "prior_entropy"}:
            probs = torch.stack([m.prior(o["det_states"], sample=False).probs for m, o in zip(members, outs)])
            entropies = categorical_entropy(probs)
            if "prior_entropy" in wanted:
                out["prior_entropy"] = entropies.mean(0).unsqueeze(-1)
            if "mutual_information" in wanted:
                mutual = categorical_entropy(probs.mean(0)) - entropies.mean(0)
                out["mutual_information"] = mutual.clamp_min(0.0).unsqueeze(-1)
        return out

    def _imagine_split(self, h, s, actions, sample):
        """``ts_inf`` without states: member ``e`` imagines candidates ``e, e + E, ...`` only.

        All members in one loop over their stacked weights where it applies
        (:class:`~rssm_mpc.models.fused.StackedTrajectorySampling`: CPU, float32, as many
        candidates per member), else one member after the other.
        """
        members = list(self.members_list)
        count = len(members)
        batch = actions.shape[:-2]
        reward = actions.new_empty(*batch, actions.shape[-2], 1, dtype=torch.float32)
        termination = torch.empty_like(reward) if self.predicts_termination else None
        full_h = h.dim() >= 2 and h.shape[-2] == batch[-1] and len(h.shape[:-1]) == len(batch) and batch[-1] > 1
        full_s = s.dim() >= 2 and s.shape[-2] == batch[-1] and len(s.shape[:-1]) == len(batch) and batch[-1] > 1
        hs = [hm[..., e::count, :] if full_h else hm for e, hm in enumerate(self.split_det(h))]
        ss = [sm[..., e::count, :] if full_s else sm for e, sm in enumerate(self.split_stoch(s))]
        kernel = self.__dict__.get("_stacked")
        if kernel is None:
            kernel = self.__dict__["_stacked"] = StackedTrajectorySampling()
        layers = kernel.applies(members, h, batch[-1]) if self.fast_ts_inf else None
        if layers is not None and batch.numel() <= members[0].fast_path.chunk_rows:
            parts = kernel(members, layers, hs, ss, torch.stack([actions[..., e::count, :, :] for e in range(count)]),
                           sample)  # fmt: skip
            parts = [{key: value[e] for key, value in parts.items()} for e in range(count)]
        else:
            parts = [member.imagine(hm, sm, actions[..., e::count, :, :], sample=sample, decode=False, states=False)
                     for e, (member, hm, sm) in enumerate(zip(members, hs, ss))]  # fmt: skip
        for e, part in enumerate(parts):
            reward[..., e::count, :, :] = part["reward_preds"]
            if termination is not None:
                termination[..., e::count, :, :] = part["termination_logits"]
        out = {"reward_preds": reward}
        if termination is not None:
            out["termination_logits"] = termination
        return out


def _pick(stacked: torch.Tensor, which: torch.Tensor, horizon: int) -> torch.Tensor:
    """``stacked [E, *batch, H, 1]`` at member ``which [*batch]`` for every step."""
    index = which.reshape(1, *which.shape, 1, 1).expand(1, *which.shape, horizon, stacked.shape[-1])
    return stacked.gather(0, index).squeeze(0)
