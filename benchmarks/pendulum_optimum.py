"""The optimum of Pendulum-v1 episodes: the ceiling every Pendulum return is read against.

    python benchmarks/pendulum_optimum.py                         # seeds 1000-1019, the evaluation starts
    python benchmarks/pendulum_optimum.py --first-seed 5000 --episodes 50

Finite-horizon dynamic programming on the two-dimensional state: the value of each of the remaining 1..200
steps on a grid of angle x angular speed (361 x 321 by default: 1 degree, 0.05 rad/s), with bilinear
interpolation between grid points (the angle wraps around), over a grid of torques (81: 0.05 N m). Each episode
is then played from its seeded start exactly as the package evaluates a planner (``rssm_mpc.evaluate_policy``:
the same env wrappers, seeds and simulator), greedily against the value of the steps left: the actions are the
DP's, the dynamics and the rewards gymnasium's. Prints each episode's return, their mean and
standard deviation, and the grid sizes; a finer grid changes the mean by well under one return unit.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

from rssm_mpc.evaluation import evaluate_policy

G, M, L, DT, MAX_SPEED, MAX_TORQUE = 10.0, 1.0, 1.0, 0.05, 8.0, 2.0


def step(theta: torch.Tensor, speed: torch.Tensor, torque: torch.Tensor):
    """Pendulum-v1's dynamics and reward (gymnasium's equations), batched."""
    norm = torch.remainder(theta + math.pi, 2 * math.pi) - math.pi
    reward = -(norm**2 + 0.1 * speed**2 + 0.001 * torque**2)
    new_speed = (speed + (3 * G / (2 * L) * torch.sin(theta) + 3.0 / (M * L**2) * torque) * DT).clamp(
        -MAX_SPEED, MAX_SPEED
    )
    return theta + new_speed * DT, new_speed, reward


class Grid:
    """Bilinear interpolation of a value table over angle (periodic) x angular speed."""

    def __init__(self, angles: int, speeds: int):
        self.angles, self.speeds = angles, speeds
        self.theta = torch.linspace(-math.pi, math.pi, angles, dtype=torch.float64)[:-1]  # the last point wraps
        self.speed = torch.linspace(-MAX_SPEED, MAX_SPEED, speeds, dtype=torch.float64)
        self.d_theta = 2 * math.pi / (angles - 1)
        self.d_speed = 2 * MAX_SPEED / (speeds - 1)

    def weights(self, theta: torch.Tensor, speed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat indices ``[..., 4]`` of the four grid points around each state, and their bilinear weights."""
        n = self.theta.numel()
        a = torch.remainder(theta + math.pi, 2 * math.pi) / self.d_theta
        i0 = a.floor().long() % n
        wa = a - a.floor()
        b = ((speed + MAX_SPEED) / self.d_speed).clamp(0, self.speeds - 1 - 1e-9)
        j0 = b.floor().long()
        wb = b - j0
        i1, j1 = (i0 + 1) % n, j0 + 1
        index = torch.stack(
            [i0 * self.speeds + j0, i0 * self.speeds + j1, i1 * self.speeds + j0, i1 * self.speeds + j1], -1
        )
        weight = torch.stack([(1 - wa) * (1 - wb), (1 - wa) * wb, wa * (1 - wb), wa * wb], -1)
        return index, weight

    def lookup(self, values: torch.Tensor, theta: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        index, weight = self.weights(theta, speed)
        return (values.reshape(-1)[index] * weight).sum(-1)


def solve(grid: Grid, torques: torch.Tensor, horizon: int) -> list[torch.Tensor]:
    """``values[k]``: the best return of the remaining ``k`` steps at each grid point (``values[0] = 0``)."""
    theta, speed = torch.meshgrid(grid.theta, grid.speed, indexing="ij")
    nxt_theta, nxt_speed, reward = step(theta[..., None], speed[..., None], torques)
    index, weight = grid.weights(nxt_theta, nxt_speed)  # the next states are the same at every iteration
    values = [torch.zeros_like(theta)]
    for _ in range(horizon):
        q = reward + (values[-1].reshape(-1)[index] * weight).sum(-1)
        values.append(q.max(-1).values)
    return values


class GreedyPolicy:
    """A torchrl policy: the torque greedy against the value of the steps left (read from ``step_count``)."""

    def __init__(self, grid: Grid, values: list[torch.Tensor], torques: torch.Tensor, horizon: int):
        self.grid, self.values, self.torques, self.horizon = grid, values, torques, horizon

    def __call__(self, tensordict):
        obs = tensordict.get("observation").double()
        theta, speed = torch.atan2(obs[..., 1], obs[..., 0]), obs[..., 2]
        left = self.horizon - tensordict.get("step_count").reshape(-1)
        nxt_theta, nxt_speed, reward = step(theta[:, None], speed[:, None], self.torques)
        actions = torch.empty(obs.shape[0], 1)
        for i in range(obs.shape[0]):
            k = int(left[i].clamp(1, self.horizon))
            q = reward[i] + self.grid.lookup(self.values[k - 1], nxt_theta[i], nxt_speed[i])
            actions[i, 0] = float(self.torques[q.argmax()])
        return tensordict.set("action", actions)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--first-seed", type=int, default=1000)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--angles", type=int, default=361, help="grid points over [-pi, pi] (1 degree apart)")
    parser.add_argument("--speeds", type=int, default=321, help="grid points over [-8, 8] rad/s")
    parser.add_argument("--torques", type=int, default=81, help="actions over [-2, 2] N m")
    parser.add_argument("--horizon", type=int, default=200, help="steps per episode (Pendulum-v1's time limit)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    grid = Grid(args.angles, args.speeds)
    torques = torch.linspace(-MAX_TORQUE, MAX_TORQUE, args.torques, dtype=torch.float64)
    start = time.perf_counter()
    values = solve(grid, torques, args.horizon)
    solved = time.perf_counter() - start
    # The same seeded starts, env wrappers and simulator as every evaluation of the package.
    result = evaluate_policy(
        "Pendulum-v1", GreedyPolicy(grid, values, torques, args.horizon), args.episodes, args.first_seed,
        max_steps=args.horizon, env_kwargs={"max_episode_steps": args.horizon},
    )  # fmt: skip
    seeds, returns = result["seeds"], result["returns"]
    for seed, ret in zip(seeds, returns):
        print(f"seed {seed}: {ret:.1f}")
    print(
        f"optimum of seeds {seeds[0]}-{seeds[-1]}: {np.mean(returns):.1f} ± {np.std(returns):.1f} "
        f"(grid {args.angles} x {args.speeds}, {args.torques} torques, {args.horizon} steps; DP {solved:.0f} s)"
    )


if __name__ == "__main__":
    main()
