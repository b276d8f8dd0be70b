"""When does gradient-based planning beat CEM, and where does it get stuck? The reference recipe's extension exercise.

    python benchmarks/gradient_study.py --checkpoint outputs/<run>   # the run's RSSM and value, and the true dynamics

From the hanging start (theta = pi, theta_dot = 0) and from --starts random starts, one 200-step Pendulum-v1 episode per
planner and model: the gradient planner, CEM at the same number of imagined model steps, and CEM + gradient; on the
learned model (H=5, with the run's terminal value) and on the true dynamics (PendulumOracle, H=--oracle-horizon, no
value). Prints each episode's return, whether it swung up (|theta| < 0.5 rad over the last 50 steps) and the planning
time per step, and draws the imagined return landscape from the hanging start over sequences of two constant torques
(u1 for the first half of the horizon, u2 for the second) with the gradient planner's iterates from the hanging start
(the warm-start sequence, averaged over each half) to --figure.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import gymnasium as gym
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.data import Bounded  # noqa: E402

from rssm_mpc import keys, load_checkpoint  # noqa: E402
from rssm_mpc.agent import MPCAgent  # noqa: E402
from rssm_mpc.envs import ImaginationEnv  # noqa: E402
from rssm_mpc.models import PendulumOracle  # noqa: E402
from rssm_mpc.planners import CEMGradientPlanner, CEMPlanner, GradientPlanner  # noqa: E402

SPEC = Bounded(-2.0, 2.0, shape=(1,))


def planners(env, horizon: int, value) -> dict:
    """The three planners at about the same imagined model steps per control step (forward)."""
    return {
        "gradient": GradientPlanner(env, horizon, optim_steps=10, num_candidates=8, lr=0.1, value_module=value),
        "cem": CEMPlanner(env, horizon, optim_steps=5, num_candidates=18, top_k=2, value_module=value),
        "cem_gradient": CEMGradientPlanner(env, horizon, 3, 16, 2, grad_steps=1, lr=0.05, value_module=value),
    }


def episode(model, planner, state: np.ndarray, steps: int = 200) -> tuple[float, bool, float]:
    """One episode from ``state`` in gymnasium's simulator: return, swung up, planning seconds per step."""
    env = gym.make("Pendulum-v1", max_episode_steps=steps)
    env.reset(seed=0)
    env.unwrapped.state = state.astype(np.float64)
    agent = MPCAgent(model, planner)
    total, thetas, spent = 0.0, [], 0.0
    obs = np.array([math.cos(state[0]), math.sin(state[0]), state[1]], dtype=np.float32)
    for t in range(steps):
        td = TensorDict({keys.OBSERVATION: torch.as_tensor(obs)[None], keys.STEP_COUNT: torch.tensor([[t]])}, [1])
        start = time.perf_counter()
        with torch.no_grad():
            action = agent(td)[keys.ACTION][0].numpy()
        spent += time.perf_counter() - start
        obs, reward, _, _, _ = env.step(action)
        total += float(reward)
        thetas.append(math.atan2(obs[1], obs[0]))
    env.close()
    return total, bool(np.all(np.abs(thetas[-50:]) < 0.5)), spent / steps


def landscape(model, env, value, horizon: int, figure: Path, title: str) -> None:
    """Imagined return over two-constant-torque sequences from the hanging start, and the gradient's iterates."""
    obs = torch.tensor([[-1.0, 0.0, 0.0]])
    h, _ = model.initial_state(1)
    s = model.posterior(h, obs, sample=False).sample
    start = TensorDict({keys.DET_STATE: h, keys.STOCH_STATE: s}, [1])
    grid = torch.linspace(-2, 2, 41)
    u1, u2 = torch.meshgrid(grid, grid, indexing="ij")
    half = horizon // 2
    actions = torch.cat(
        [u1.reshape(-1, 1, 1).expand(-1, half, 1), u2.reshape(-1, 1, 1).expand(-1, horizon - half, 1)], 1
    )
    planner = GradientPlanner(env, horizon, optim_steps=30, num_candidates=1, lr=0.1, value_module=value)
    with torch.no_grad():
        returns = planner.evaluate(start.expand(1, actions.shape[0]), actions[None])[0].reshape(41, 41)
    # The gradient planner's iterates from the hanging start (its warm start: the zero-torque sequence).
    path, a = [], torch.zeros(1, 1, horizon, 1, requires_grad=True)
    opt = torch.optim.Adam([a], lr=0.1)
    for _ in range(31):
        path.append((float(a[..., :half, :].mean()), float(a[..., half:, :].mean())))
        ret = planner.evaluate(start.expand(1, 1), a).sum()
        (grad,) = torch.autograd.grad(ret, a)
        a.grad = -grad
        opt.step()
        with torch.no_grad():
            a.clamp_(-2, 2)
    fig, ax = plt.subplots(figsize=(5.6, 4.6))
    mesh = ax.pcolormesh(grid, grid, returns.T.numpy(), shading="auto", cmap="viridis")
    fig.colorbar(mesh, ax=ax, label="imagined return")
    xs, ys = zip(*path)
    ax.plot(xs, ys, "w.-", label="gradient iterates (30 Adam steps)")
    ax.set_xlabel(f"torque u1 (steps 0-{half - 1})")
    ax.set_ylabel(f"torque u2 (steps {half}-{horizon - 1})")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    figure.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(figure, dpi=120)
    plt.close(fig)
    best = np.unravel_index(int(returns.argmax()), returns.shape)
    print(
        f"landscape ({title}): best two-torque sequence u1={float(grid[best[0]]):.1f}, "
        f"u2={float(grid[best[1]]):.1f} ({float(returns.max()):.1f}); "
        f"gradient from zero torque ends at u1={xs[-1]:.2f}, u2={ys[-1]:.2f}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, help="a training run (checkpoint.pt and value.pt)")
    parser.add_argument("--starts", type=int, default=5, help="random starts besides the hanging one")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--horizon", type=int, default=5, help="planning horizon on the learned model (with its value)")
    parser.add_argument("--oracle-horizon", type=int, default=20, help="planning horizon on the true dynamics")
    parser.add_argument("--figure", default="docs/gradient_landscape.png")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    run = Path(args.checkpoint)
    model, _ = load_checkpoint(run / "checkpoint.pt" if run.is_dir() else run)
    actor_critic, _ = load_checkpoint((run if run.is_dir() else run.parent) / "value.pt")
    rng = np.random.default_rng(args.seed)
    starts = [("hanging", np.array([math.pi, 0.0]))]
    starts += [
        (f"random {i}", np.array([rng.uniform(-math.pi, math.pi), rng.uniform(-1, 1)])) for i in range(args.starts)
    ]
    setups = [("learned", model, args.horizon, actor_critic.value_module()),
              ("oracle", PendulumOracle(), args.oracle_horizon, None)]  # fmt: skip
    print(f"{'model':>8} {'planner':>13} {'steps':>6} {'start':>9} {'return':>8} {'up':>4} {'ms/step':>8}")
    for label, world, horizon, value in setups:
        env = ImaginationEnv(world, SPEC)
        for name, planner in planners(env, horizon, value).items():
            results = []
            for start_name, state in starts:
                torch.manual_seed(args.seed)
                ret, up, sec = episode(world, planner, state)
                results.append((ret, up, sec))
                print(f"{label:>8} {name:>13} {planner.imagined_steps:>6} {start_name:>9} {ret:>8.1f} "
                      f"{'yes' if up else 'no':>4} {sec * 1e3:>8.1f}")  # fmt: skip
            rets = [r[0] for r in results]
            print(f"{label:>8} {name:>13} mean return {np.mean(rets):.1f}, swung up {sum(r[1] for r in results)} "
                  f"of {len(results)}, {np.mean([r[2] for r in results]) * 1e3:.1f} ms per step")  # fmt: skip
    figure = Path(args.figure)
    landscape(model, ImaginationEnv(model, SPEC, sample=False), actor_critic.value_module(), args.horizon, figure,
              f"learned model, H={args.horizon} with the terminal value, from hanging still")  # fmt: skip
    oracle_figure = figure.with_name(figure.stem + "_oracle" + figure.suffix)
    oracle = PendulumOracle()
    landscape(oracle, ImaginationEnv(oracle, SPEC), None, args.oracle_horizon, oracle_figure,
              f"true dynamics, H={args.oracle_horizon}, no value, from hanging still")  # fmt: skip


if __name__ == "__main__":
    main()
