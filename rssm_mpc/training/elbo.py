"""The RSSM's evidence lower bound, as a torchrl loss module."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule

from rssm_mpc import keys
from rssm_mpc.models.base import LatentDynamicsModel
from rssm_mpc.models.rollout import latent_rollout


def categorical_kl(p_probs: torch.Tensor, p_logits: torch.Tensor, q_logits: torch.Tensor) -> torch.Tensor:
    """``KL(p || q)`` summed over categoricals: inputs ``[..., C, K]``, output ``[...]``."""
    return (p_probs * (p_logits - q_logits)).sum((-1, -2))


def balanced_kl(
    post_probs: torch.Tensor,
    post_logits: torch.Tensor,
    prior_logits: torch.Tensor,
    balance: float = 0.8,
    free_nats: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """KL balancing (DreamerV2) with free bits (per sample, DreamerV3).

    ``balance`` of the gradient trains the prior towards the (fixed) posterior,
    the rest regularises the posterior towards the (fixed) prior. Each
    direction is clipped below at ``free_nats`` per sample, so a KL already
    that small carries no gradient.

    Returns:
        ``(loss, kl)``: the scalar loss and the raw ``KL(post || prior)``
        ``[...]`` (for logging).
    """
    kl_prior = categorical_kl(post_probs.detach(), post_logits.detach(), prior_logits)
    kl_post = categorical_kl(post_probs, post_logits, prior_logits.detach())
    loss = balance * kl_prior.clamp(min=free_nats).mean() + (1.0 - balance) * kl_post.clamp(min=free_nats).mean()
    return loss, kl_prior.detach()


def latent_overshooting(
    model: LatentDynamicsModel,
    det_states: torch.Tensor,
    stoch_states: torch.Tensor,
    post_probs: torch.Tensor,
    post_logits: torch.Tensor,
    actions: torch.Tensor,
    distance: int,
) -> torch.Tensor:
    """Latent overshooting (PlaNet): multi-step priors against the posterior where they land.

    From every posterior state ``z_t`` the prior is rolled ``k = 1..distance``
    steps under the real actions (one :func:`~rssm_mpc.models.rollout.latent_rollout`
    from all starts at once); at each landing step ``t+k`` inside the window
    the KL from the (detached) posterior ``q(s_{t+k})`` to that ``k``-step
    prior is taken, averaged over the starts, weighted by ``1/k``, and the
    weighted mean over ``k`` returned. The sample that continues each rollout
    comes from the same prior call as the distribution that is penalised.

    Args:
        det_states, stoch_states: ``[B, T, *]`` posterior latent states.
        post_probs, post_logits: ``[B, T, C, K]`` posterior distributions.
        actions: ``[B, T, act_dim]``.
        distance: longest rollout ``D`` (``1 <= D < T``).
    """
    horizon = det_states.shape[1]
    if not 1 <= distance < horizon:
        raise ValueError(
            f"latent overshooting: distance must be in [1, {horizon - 1}] for windows of {horizon} steps, "
            f"got {distance}"
        )
    device = det_states.device
    starts = torch.arange(horizon - 1, device=device)  # t = 0 .. T-2
    ks = torch.arange(1, distance + 1, device=device)
    landing = starts[:, None] + ks  # [T-1, D]: where the k-step prior from t lands
    inside = landing < horizon
    # Actions a_t .. a_{t+D-1} of every start; past the window's end they only feed landings that are dropped.
    window = actions[:, (landing - 1).clamp(max=horizon - 1)]  # [B, T-1, D, act]
    rollout = latent_rollout(
        model, det_states[:, :-1], stoch_states[:, :-1], distance, actions=window, rewards=False, priors=True
    )
    landed = landing.clamp(max=horizon - 1)
    kl = categorical_kl(post_probs.detach()[:, landed], post_logits.detach()[:, landed], rollout["prior_logits"])
    per_k = (kl * inside).sum((0, 1)) / (inside.sum(0) * kl.shape[0])  # mean over the starts that land inside
    weights = 1.0 / ks.to(kl.dtype)
    return (per_k * weights).sum() / weights.sum()


class ELBOLoss(LossModule):
    """Observation reconstruction + reward prediction + balanced KL.

    Reads a ``[B, T]`` tensordict of consecutive steps of one episode each
    (as :func:`rssm_mpc.data.make_sequence_buffer` samples them):
    ``observation`` ``[B, T, obs_dim]``, ``action`` ``[B, T, act_dim]`` and
    ``("next", "reward")`` ``[B, T, 1]``, with ``observation[t]`` preceding
    ``action[t]``.

    Writes ``loss_obs`` (squared error of the standardised observation, summed
    over dimensions), ``loss_reward`` (squared error of the standardised
    reward), ``loss_kl`` (balanced, free-bits KL, times ``kl_weight``),
    for a model that predicts termination ``loss_termination`` (binary cross
    entropy of its logit against ``("next", "terminated")``: a failure, not a
    time limit) and, for logging only, ``kl`` (the raw KL(posterior || prior)
    in nats).
    A torchrl :class:`~torchrl.trainers.Trainer` sums the ``loss_*`` entries.

    Args:
        model: the world model to train (any :class:`~rssm_mpc.models.LatentDynamicsModel`).
        kl_balance: share of the KL gradient that moves the prior.
        free_nats: KL below this (per sample, summed over categoricals) is free.
        obs_weight, reward_weight, kl_weight, termination_weight: weights of the terms.
    """

    def __init__(
        self,
        model: LatentDynamicsModel,
        kl_balance: float = 0.8,
        free_nats: float = 1.0,
        obs_weight: float = 1.0,
        reward_weight: float = 1.0,
        kl_weight: float = 1.0,
        termination_weight: float = 1.0,
        overshooting_distance: int = 0,
        overshooting_weight: float = 0.5,
    ):
        super().__init__()
        if overshooting_distance < 0 or overshooting_weight < 0:
            raise ValueError(
                f"ELBOLoss: overshooting distance and weight must be >= 0, "
                f"got {overshooting_distance!r}, {overshooting_weight!r}"
            )
        self.overshooting_distance = overshooting_distance
        self.overshooting_weight = overshooting_weight
        if not 0.0 <= kl_balance <= 1.0:
            raise ValueError(f"ELBOLoss: kl_balance must be in [0, 1], got {kl_balance!r}")
        if free_nats < 0:
            raise ValueError(f"ELBOLoss: free_nats must be >= 0, got {free_nats!r}")
        self.model = model
        self.kl_balance = kl_balance
        self.free_nats = free_nats
        self.obs_weight = obs_weight
        self.reward_weight = reward_weight
        self.kl_weight = kl_weight
        self.termination_weight = termination_weight

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        model = self.model
        obs = tensordict.get(keys.OBSERVATION)
        # Frames come as uint8: the actions take the model's float type, not theirs.
        actions = tensordict.get(keys.ACTION).to(obs.dtype if obs.is_floating_point() else torch.float32)
        rewards = tensordict.get((keys.NEXT, keys.REWARD))
        if obs.dim() != 3:
            raise ValueError(
                f"ELBOLoss expects a [batch, time] tensordict, got batch size {tuple(tensordict.batch_size)}"
            )
        terminated = None
        if model.predicts_termination:
            terminated = tensordict.get((keys.NEXT, keys.TERMINATED), None)
            if terminated is None:
                raise KeyError('ELBOLoss: the model predicts termination but the batch has no ("next", "terminated")')
        members = model.members()
        if len(members) == 1 and members[0] is model:
            return TensorDict(self._terms(model, obs, actions, rewards, terminated), batch_size=[])
        # An ensemble: each member its own ELBO (on its own bootstrap of the data, if asked, while training:
        # in eval mode every member is scored on the whole batch); the mean is reported, so the terms read as
        # one model's and each member's gradient is its own loss's.
        bootstrap = getattr(model, "bootstrap", False) if model.training else False
        weights = None
        if bootstrap == "episodes":
            ids = tensordict.get(keys.TRAJ_ID, None)
            if ids is None:
                raise KeyError(f"ELBOLoss: bootstrap='episodes' needs the windows' episode ids {keys.TRAJ_ID}")
            weights = model.bootstrap_weights(ids[:, 0])  # [E, B]: each member's count of each window's episode
        per_member = []
        for m, member in enumerate(members):
            pick, keep = None, None
            if bootstrap == "windows":
                pick = torch.randint(obs.shape[0], (obs.shape[0],), device=obs.device)
            elif weights is not None:
                # The member's resample of the batch: windows in proportion to their episode's count. A batch
                # with none of its episodes is drawn uniformly and its loss zeroed (no host sync either way).
                empty = weights[m].sum() == 0
                pick = torch.multinomial(weights[m] + empty.to(weights.dtype), obs.shape[0], replacement=True)
                keep = (~empty).to(actions.dtype)
            if pick is None:
                batch = (obs, actions, rewards, terminated)
            else:
                batch = (obs[pick], actions[pick], rewards[pick], None if terminated is None else terminated[pick])
            terms = self._terms(member, *batch)
            if keep is not None:
                terms = {key: value * keep for key, value in terms.items()}
            per_member.append(terms)
        out = {key: torch.stack([terms[key] for terms in per_member]).mean() for key in per_member[0]}
        return TensorDict(out, batch_size=[])

    def _terms(self, model, obs, actions, rewards, terminated) -> dict[str, torch.Tensor]:
        """The loss terms of one model on one batch."""
        post = model.observe(obs, actions)
        h, s = post["det_states"], post["stoch_states"]
        obs_target = model.normalize_observation(obs)
        reward_target = model.normalize_reward(rewards)

        loss_obs = (model.decode_normalized(h, s) - obs_target).pow(2).sum(-1).mean()
        loss_reward = (model.reward_normalized(h, s, actions) - reward_target).pow(2).mean()
        # The first step has no history: its prior cannot know o_0, so it is not penalised.
        prior_logits = model.prior(h[:, 1:]).logits
        loss_kl, kl = balanced_kl(
            post["posterior_probs"][:, 1:],
            post["posterior_logits"][:, 1:],
            prior_logits,
            self.kl_balance,
            self.free_nats,
        )
        out = {
            keys.LOSS_OBS: self.obs_weight * loss_obs,
            keys.LOSS_REWARD: self.reward_weight * loss_reward,
            keys.LOSS_KL: self.kl_weight * loss_kl,
            "kl": kl.mean(),
        }
        if terminated is not None:
            logit = model.termination_logit(h, s, actions)
            out[keys.LOSS_TERMINATION] = self.termination_weight * F.binary_cross_entropy_with_logits(
                logit, terminated.to(logit.dtype).reshape(logit.shape)
            )
        if self.overshooting_distance > 0:
            out[keys.LOSS_OVERSHOOT] = self.overshooting_weight * latent_overshooting(
                model, h, s, post["posterior_probs"], post["posterior_logits"], actions, self.overshooting_distance
            )
        return out
