"""Known dynamics as drop-in world models: tell planner error from model error."""

from __future__ import annotations

import math

import torch

from rssm_mpc.models.base import Latent, LatentDynamicsModel


def angle_normalize(x: torch.Tensor) -> torch.Tensor:
    return torch.remainder(x + math.pi, 2 * math.pi) - math.pi


class PendulumOracle(LatentDynamicsModel):
    """Gymnasium's Pendulum-v1 equations, batched in torch, with the RSSM's interface.

    The latent state is physical: ``s = (θ, θ̇)`` is the state read from the
    observation ``(cos θ, sin θ, θ̇)`` by :meth:`posterior`; ``h`` is the state
    the dynamics predict for the next step, and the prior is that prediction
    exactly. Rewards are Pendulum's, from the state before the step and the
    (clipped) torque.

    Args:
        obs_dim, action_dim: must be 3 and 1 (Pendulum's); accepted so the
            config can fill them from the env like any model's.
        g, m, l, dt, max_speed, max_torque: Pendulum-v1's constants.
    """

    learned = False
    det_size = 2
    stoch_size = 2

    def __init__(
        self,
        obs_dim: int = 3,
        action_dim: int = 1,
        g: float = 10.0,
        m: float = 1.0,
        l: float = 1.0,  # noqa: E741 (the physics' name)
        dt: float = 0.05,
        max_speed: float = 8.0,
        max_torque: float = 2.0,
    ):
        super().__init__()
        if (obs_dim, action_dim) != (3, 1):
            raise ValueError(f"PendulumOracle models Pendulum-v1 (obs_dim=3, action_dim=1), got {obs_dim}, {action_dim}")
        self.config = dict(obs_dim=obs_dim, action_dim=action_dim, g=g, m=m, l=l, dt=dt, max_speed=max_speed, max_torque=max_torque)
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.g, self.m, self.l, self.dt = g, m, l, dt
        self.max_speed, self.max_torque = max_speed, max_torque
        self.register_buffer("_anchor", torch.zeros(()), persistent=False)

    def initial_state(self, batch, device=None):
        batch = (batch,) if isinstance(batch, int) else tuple(batch)
        device = self.device if device is None else device
        return torch.zeros(*batch, 2, device=device), torch.zeros(*batch, 2, device=device)

    @staticmethod
    def _latent(state: torch.Tensor) -> Latent:
        # A point mass: one "categorical" with one class, probability 1.
        ones = state.new_ones(*state.shape[:-1], 1, 1)
        return Latent(state, ones, torch.zeros_like(ones))

    def posterior(self, h, obs, sample: bool = True) -> Latent:
        return self._latent(torch.stack([torch.atan2(obs[..., 1], obs[..., 0]), obs[..., 2]], -1))

    def prior(self, h, sample: bool = True) -> Latent:
        return self._latent(h)

    def sequence_step(self, h, s, action):
        th, thdot = s[..., 0], s[..., 1]
        u = action[..., 0].clamp(-self.max_torque, self.max_torque)
        newthdot = thdot + (3 * self.g / (2 * self.l) * torch.sin(th) + 3.0 / (self.m * self.l**2) * u) * self.dt
        newthdot = newthdot.clamp(-self.max_speed, self.max_speed)
        return torch.stack([th + newthdot * self.dt, newthdot], -1)

    def reward(self, h, s, action):
        th, thdot = s[..., 0], s[..., 1]
        u = action[..., 0].clamp(-self.max_torque, self.max_torque)
        return -(angle_normalize(th) ** 2 + 0.1 * thdot**2 + 0.001 * u**2)[..., None]

    def decode(self, h, s):
        return torch.stack([torch.cos(s[..., 0]), torch.sin(s[..., 0]), s[..., 1]], -1)
