"""Known dynamics as drop-in world models: tell planner error from model error."""

from __future__ import annotations

import math

import torch

from rssm_mpc.models.base import Latent, LatentDynamicsModel


def angle_normalize(x: torch.Tensor) -> torch.Tensor:
    return torch.remainder(x + math.pi, 2 * math.pi) - math.pi


class KnownDynamics(LatentDynamicsModel):
    """Base of the oracles: the latent state is the physical state.

    ``s`` is the state read from the observation by :meth:`posterior`; ``h``
    is the state the dynamics predict for the next step (:meth:`sequence_step`),
    and the prior is that prediction exactly. Subclasses give the dynamics,
    the reward and the two conversions between state and observation.
    """

    learned = False
    det_size: int
    stoch_size: int

    def __init__(self):
        super().__init__()
        self.register_buffer("_anchor", torch.zeros(()), persistent=False)  # carries the device

    def initial_state(self, batch, device=None):
        batch = (batch,) if isinstance(batch, int) else tuple(batch)
        device = self.device if device is None else device
        return torch.zeros(*batch, self.det_size, device=device), torch.zeros(*batch, self.stoch_size, device=device)

    @staticmethod
    def _latent(state: torch.Tensor) -> Latent:
        # A point mass: one "categorical" with one class, probability 1.
        ones = state.new_ones(*state.shape[:-1], 1, 1)
        return Latent(state, ones, torch.zeros_like(ones))

    def state_from_obs(self, obs: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def obs_from_state(self, state: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def posterior(self, h, obs, sample: bool = True) -> Latent:
        return self._latent(self.state_from_obs(obs))

    def prior(self, h, sample: bool = True) -> Latent:
        return self._latent(h)

    def decode(self, h, s):
        return self.obs_from_state(s)


class PendulumOracle(KnownDynamics):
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
            raise ValueError(
                f"PendulumOracle models Pendulum-v1 (obs_dim=3, action_dim=1), got {obs_dim}, {action_dim}"
            )
        self.config = dict(
            obs_dim=obs_dim, action_dim=action_dim, g=g, m=m, l=l, dt=dt, max_speed=max_speed, max_torque=max_torque
        )
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.g, self.m, self.l, self.dt = g, m, l, dt
        self.max_speed, self.max_torque = max_speed, max_torque

    def state_from_obs(self, obs):
        return torch.stack([torch.atan2(obs[..., 1], obs[..., 0]), obs[..., 2]], -1)

    def obs_from_state(self, state):
        return torch.stack([torch.cos(state[..., 0]), torch.sin(state[..., 0]), state[..., 1]], -1)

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


class CartPoleOracle(KnownDynamics):
    """Gymnasium's CartPole-v1 equations (Euler integration), batched in torch, with the RSSM's interface.

    The observation is the state ``(x, ẋ, θ, θ̇)``: :meth:`posterior` reads it
    as ``s``; ``h`` is the state the dynamics predict for the next step, and
    the prior is that prediction exactly. Every step earns 1 (the failing one
    included, as in Gymnasium); :meth:`termination_logit` is large and
    positive when the step leaves the cart or the pole past its threshold.

    Args:
        obs_dim, action_dim: must be 4 and 2 (CartPole's state; its two
            actions one-hot, push left / push right); accepted so the config
            can fill them from the env like any model's.
        gravity, masscart, masspole, length, force_mag, tau, theta_threshold,
            x_threshold: CartPole-v1's constants (``length`` is half the pole's).
    """

    predicts_termination = True
    det_size = 4
    stoch_size = 4
    #: The termination logit's magnitude: a certain prediction, finite for the losses that may read it.
    certainty = 30.0

    def __init__(
        self,
        obs_dim: int = 4,
        action_dim: int = 2,
        gravity: float = 9.8,
        masscart: float = 1.0,
        masspole: float = 0.1,
        length: float = 0.5,
        force_mag: float = 10.0,
        tau: float = 0.02,
        theta_threshold: float = 12 * 2 * math.pi / 360,
        x_threshold: float = 2.4,
    ):
        super().__init__()
        if (obs_dim, action_dim) != (4, 2):
            raise ValueError(
                f"CartPoleOracle models CartPole-v1 (obs_dim=4, action_dim=2), got {obs_dim}, {action_dim}"
            )
        self.config = dict(
            obs_dim=obs_dim, action_dim=action_dim, gravity=gravity, masscart=masscart, masspole=masspole,
            length=length, force_mag=force_mag, tau=tau, theta_threshold=theta_threshold, x_threshold=x_threshold,
        )  # fmt: skip
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.gravity, self.masspole, self.length = gravity, masspole, length
        self.total_mass = masspole + masscart
        self.polemass_length = masspole * length
        self.force_mag, self.tau = force_mag, tau
        self.theta_threshold, self.x_threshold = theta_threshold, x_threshold

    def state_from_obs(self, obs):
        return obs

    def obs_from_state(self, state):
        return state

    def sequence_step(self, h, s, action):
        x, x_dot, theta, theta_dot = s.unbind(-1)
        # One-hot [left, right]: push right when the second entry wins (Gymnasium's action 1).
        force = torch.where(action[..., 1] > action[..., 0], self.force_mag, -self.force_mag).to(s.dtype)
        cos, sin = torch.cos(theta), torch.sin(theta)
        temp = (force + self.polemass_length * theta_dot**2 * sin) / self.total_mass
        theta_acc = (self.gravity * sin - cos * temp) / (
            self.length * (4.0 / 3.0 - self.masspole * cos**2 / self.total_mass)
        )
        x_acc = temp - self.polemass_length * theta_acc * cos / self.total_mass
        return torch.stack(
            [
                x + self.tau * x_dot,
                x_dot + self.tau * x_acc,
                theta + self.tau * theta_dot,
                theta_dot + self.tau * theta_acc,
            ],
            -1,
        )

    def failed(self, state: torch.Tensor) -> torch.Tensor:
        """``[*batch]`` bool: the state is past CartPole's thresholds (the episode has ended)."""
        return (state[..., 0].abs() > self.x_threshold) | (state[..., 2].abs() > self.theta_threshold)

    def termination_logit(self, h, s, action):
        failed = self.failed(self.sequence_step(h, s, action))
        return torch.where(failed, self.certainty, -self.certainty).to(s.dtype)[..., None]

    def reward(self, h, s, action):
        return torch.ones(*s.shape[:-1], 1, device=s.device, dtype=s.dtype)
