"""Time one CEM planning step: ours against torchrl's CEMPlanner on the same imagination env.

    python benchmarks/planner_speed.py                 # reference settings, untrained RSSM of default size
    python benchmarks/planner_speed.py --checkpoint outputs/<run>/checkpoint.pt --repeats 20

Reference settings: N=500 candidates, H=5, 5 iterations, 50 elites, batch 1 and 20.
Also times the planning step's matrix multiplies alone (same shapes, same count):
the arithmetic bound of this model on this machine. Speed is reported as ratios
measured in the same run; absolute times vary between machines and runs.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.modules.planners import CEMPlanner as TorchRLCEMPlanner

from rssm_mpc import RSSM, keys, load_checkpoint
from rssm_mpc.envs import ImaginationEnv
from rssm_mpc.planners import CEMPlanner


def timed(fn, repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def matmul_bound(model: RSSM, rows: int, horizon: int, iterations: int, repeats: int) -> float:
    """Median time of the planning step's matrix multiplies alone."""
    weights = [
        model.transition_in[0].weight,
        model.gru.weight_ih,
        model.gru.weight_hh,
        *[m.weight for m in model.prior_net if isinstance(m, torch.nn.Linear)],
        *[m.weight for m in model.reward_net if isinstance(m, torch.nn.Linear)],
    ]
    inputs = [torch.randn(rows, w.shape[1]) for w in weights]
    transposed = [w.detach().t().contiguous() for w in weights]

    def run():
        for _ in range(horizon * iterations):
            for x, w in zip(inputs, transposed):
                torch.mm(x, w)

    return timed(run, repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default=None, help="a trained checkpoint (default: untrained, reference sizes)")
    parser.add_argument("--candidates", type=int, default=500)
    parser.add_argument("--horizon", type=int, default=5)
    parser.add_argument("--iterations", type=int, default=5)
    parser.add_argument("--top-k", type=int, default=50)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 20])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = load_checkpoint(args.checkpoint)[0] if args.checkpoint else RSSM(3, 1).eval()
    env = ImaginationEnv(model, Bounded(-2.0, 2.0, shape=(1,)))
    common = dict(
        planning_horizon=args.horizon, optim_steps=args.iterations, num_candidates=args.candidates, top_k=args.top_k
    )
    ours = CEMPlanner(env, **common)
    theirs = TorchRLCEMPlanner(env, **common)
    print(
        f"CEM planning step: N={args.candidates}, H={args.horizon}, {args.iterations} iterations, K={args.top_k}, "
        f"RSSM det={model.det_size} stoch={model.num_categoricals}x{model.num_classes} hidden={model.config['hidden_size']}, "
        f"{args.threads} thread(s)"
    )
    print(f"{'batch':>5} {'ours ms':>9} {'torchrl ms':>11} {'torchrl/ours':>13} {'matmul ms':>10} {'ours/matmul':>12}")
    for batch in args.batches:
        h = torch.randn(batch, model.det_size) * 0.1
        s = model.prior(h).sample
        td = TensorDict({keys.DET_STATE: h, keys.STOCH_STATE: s}, [batch])
        with torch.no_grad():
            t_ours = timed(lambda: ours(td.clone()), args.repeats)
            t_theirs = timed(lambda: theirs(td.clone()), max(3, args.repeats // 3))
        t_mm = matmul_bound(model, batch * args.candidates, args.horizon, args.iterations, args.repeats)
        print(
            f"{batch:>5} {t_ours * 1e3:>9.1f} {t_theirs * 1e3:>11.1f} {t_theirs / t_ours:>12.2f}x "
            f"{t_mm * 1e3:>10.1f} {t_ours / t_mm:>11.2f}x"
        )


if __name__ == "__main__":
    main()
