"""A policy and a value in the world model's latent space (the terminal value of the planner).

The value must be that of acting *well*, not of the policy that collected
the data: a value fitted by TD on random-policy data is the random policy's.
So, as in Dreamer and TD-MPC2, the value is learned jointly with a policy, by
an actor-critic in imagination (:func:`rssm_mpc.training.train_actor_critic`).
"""

from __future__ import annotations

import copy

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from rssm_mpc import keys


def _mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(in_dim, hidden),
        nn.LayerNorm(hidden),
        nn.SiLU(),
        nn.Linear(hidden, hidden),
        nn.LayerNorm(hidden),
        nn.SiLU(),
        nn.Linear(hidden, out_dim),
    )


class LatentActorCritic(nn.Module):
    """Tanh-Gaussian actor ``pi(a | h, s)`` and critic ``V(h, s)`` on a world model's latent state.

    Args:
        det_size, stoch_size: the world model's latent sizes.
        action_low, action_high: ``[action_dim]`` bounds the actor's actions fill.
        hidden_size: width of both networks.
        value_scale: the critic predicts ``V / value_scale`` (set it to the
            size of a typical return, e.g. ``reward_scale / (1 - gamma)``).
        min_std, max_std: the actor's std range (before the tanh).
    """

    def __init__(
        self,
        det_size: int,
        stoch_size: int,
        action_low,
        action_high,
        hidden_size: int = 128,
        value_scale: float = 1.0,
        min_std: float = 0.05,
        max_std: float = 1.0,
    ):
        super().__init__()
        low = torch.as_tensor(action_low, dtype=torch.float32).reshape(-1)
        high = torch.as_tensor(action_high, dtype=torch.float32).reshape(-1)
        if value_scale <= 0:
            raise ValueError(f"LatentActorCritic: value_scale must be positive, got {value_scale!r}")
        self.config = dict(
            det_size=det_size,
            stoch_size=stoch_size,
            action_low=low.tolist(),
            action_high=high.tolist(),
            hidden_size=hidden_size,
            value_scale=float(value_scale),
            min_std=min_std,
            max_std=max_std,
        )
        self.det_size, self.stoch_size = det_size, stoch_size
        self.action_dim = low.numel()
        self.min_std, self.max_std = min_std, max_std
        self.actor = _mlp(det_size + stoch_size, hidden_size, 2 * self.action_dim)
        self.critic = _mlp(det_size + stoch_size, hidden_size, 1)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.register_buffer("action_loc", (high + low) / 2)
        self.register_buffer("action_half_range", (high - low) / 2)
        self.register_buffer("value_scale", torch.tensor(float(value_scale)))

    def action_distribution(self, h: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pre-tanh mean and std, each ``[*batch, action_dim]``."""
        mean, raw_std = self.actor(torch.cat([h, s], -1)).chunk(2, -1)
        std = self.min_std + (self.max_std - self.min_std) * torch.sigmoid(raw_std + 2.0)
        return mean, std

    def act(self, h: torch.Tensor, s: torch.Tensor, deterministic: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """A (reparameterised) action in the env's bounds and the Gaussian's entropy proxy ``log std``."""
        mean, std = self.action_distribution(h, s)
        pre = mean if deterministic else mean + std * torch.randn_like(mean)
        return self.action_loc + self.action_half_range * torch.tanh(pre), std.log().sum(-1)

    def value(self, h: torch.Tensor, s: torch.Tensor, target: bool = False) -> torch.Tensor:
        """``V(h, s)`` ``[*batch, 1]`` in return units."""
        net = self.target_critic if target else self.critic
        return net(torch.cat([h, s], -1)) * self.value_scale

    @torch.no_grad()
    def update_target(self, tau: float) -> None:
        for target, source in zip(self.target_critic.parameters(), self.critic.parameters()):
            target.lerp_(source, tau)

    def value_module(self) -> TensorDictModule:
        """Reads ``det_state``, ``stoch_state``; writes ``value`` (the planner's terminal value)."""
        return TensorDictModule(_Value(self), in_keys=[keys.DET_STATE, keys.STOCH_STATE], out_keys=[keys.VALUE])

    def policy_module(self, deterministic: bool = True) -> TensorDictModule:
        """Reads ``det_state``, ``stoch_state``; writes ``action``."""
        return TensorDictModule(
            _Act(self, deterministic), in_keys=[keys.DET_STATE, keys.STOCH_STATE], out_keys=[keys.ACTION]
        )


class _Value(nn.Module):
    def __init__(self, ac: LatentActorCritic):
        super().__init__()
        self.ac = ac

    def forward(self, h, s):
        return self.ac.value(h, s)


class _Act(nn.Module):
    def __init__(self, ac: LatentActorCritic, deterministic: bool):
        super().__init__()
        self.ac = ac
        self.deterministic = deterministic

    def forward(self, h, s):
        return self.ac.act(h, s, self.deterministic)[0]


class MemberActorCritics(nn.Module):
    """One :class:`LatentActorCritic` per member of an ensemble, each on its member's own latent state.

    An ensemble's latent state is its members' states side by side (:class:`~rssm_mpc.models.RSSMEnsemble`),
    and the members' latent spaces do not correspond. Here each member gets the actor-critic one RSSM
    would get, learned in that member's imagination (:func:`~rssm_mpc.jobs.train.train_value` with
    ``value.per_member``), and the two read the ensemble's joint state:

    * :meth:`value`: the members' mean value, as the ensemble's reward is the members' mean (a terminal
      value for ``propagation=all``);
    * :meth:`act`: row ``i`` of the last batch dimension acts with member ``i mod E``'s actor on that member's
      state (a batch with no batch dimension: member 0), so a planner's policy proposals come from every
      member's policy, and are never an average of policies that may swing opposite ways.

    Both pair with the ensemble's ``propagation=all`` (every member imagines every candidate, the reward is
    their mean). Under ``ts_inf`` the value is still the members' mean, not the candidate's member's.

    Args:
        members: ``E``.
        det_size, stoch_size: one member's latent sizes (the joint state is ``E`` times each).
        action_low, action_high: the actions' bounds.
        **settings: every member's other :class:`LatentActorCritic` settings (``hidden_size``,
            ``value_scale``, ``min_std``, ``max_std``).
    """

    def __init__(self, members: int, det_size: int, stoch_size: int, action_low, action_high, **settings):
        super().__init__()
        if not isinstance(members, int) or isinstance(members, bool) or members < 1:
            raise ValueError(f"MemberActorCritics: members must be a positive integer, got {members!r}")
        self.members_list = nn.ModuleList(
            LatentActorCritic(det_size, stoch_size, action_low, action_high, **settings) for _ in range(members)
        )
        first = self.members_list[0]
        self.config = dict(first.config, members=members)
        self.member_det, self.member_stoch = det_size, stoch_size
        self.det_size, self.stoch_size = members * det_size, members * stoch_size
        self.action_dim = first.action_dim

    @property
    def value_scale(self) -> torch.Tensor:
        return self.members_list[0].value_scale

    def split(self, h: torch.Tensor, s: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Each member's ``(h, s)`` (views) of the joint state."""
        if h.shape[-1] != self.det_size or s.shape[-1] != self.stoch_size:
            raise ValueError(
                f"MemberActorCritics: a joint state of sizes {self.det_size}+{self.stoch_size} "
                f"({len(self.members_list)} members), got {h.shape[-1]}+{s.shape[-1]}"
            )
        return list(zip(h.split(self.member_det, -1), s.split(self.member_stoch, -1)))

    def value(self, h: torch.Tensor, s: torch.Tensor, target: bool = False) -> torch.Tensor:
        """The members' mean ``V_e(h_e, s_e)`` ``[*batch, 1]``, in return units."""
        parts = zip(self.members_list, self.split(h, s))
        return torch.stack([ac.value(hm, sm, target) for ac, (hm, sm) in parts]).mean(0)

    def act(self, h: torch.Tensor, s: torch.Tensor, deterministic: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """Row ``i`` of the last batch dimension acts with member ``i mod E`` (class docstring)."""
        count = len(self.members_list)
        parts = self.split(h, s)
        if count == 1 or h.dim() < 2:
            return self.members_list[0].act(*parts[0], deterministic)
        rows = h.shape[-2]
        action = h.new_empty(*h.shape[:-1], self.action_dim)
        log_std = h.new_empty(h.shape[:-1])
        for e, (ac, (hm, sm)) in enumerate(zip(self.members_list, parts)):
            if e >= rows:
                break
            a, ls = ac.act(hm[..., e::count, :], sm[..., e::count, :], deterministic)
            action[..., e::count, :], log_std[..., e::count] = a, ls
        return action, log_std

    def value_module(self) -> TensorDictModule:
        """Reads ``det_state``, ``stoch_state``; writes ``value`` (the planner's terminal value)."""
        return TensorDictModule(_Value(self), in_keys=[keys.DET_STATE, keys.STOCH_STATE], out_keys=[keys.VALUE])

    def policy_module(self, deterministic: bool = True) -> TensorDictModule:
        """Reads ``det_state``, ``stoch_state``; writes ``action``."""
        return TensorDictModule(
            _Act(self, deterministic), in_keys=[keys.DET_STATE, keys.STOCH_STATE], out_keys=[keys.ACTION]
        )
