"""Time one CEM planning step: ours against torchrl's CEMPlanner on the same imagination env.

    python benchmarks/planner_speed.py                 # reference settings, untrained RSSM of default size
    python benchmarks/planner_speed.py --checkpoint outputs/<run>/checkpoint.pt --repeats 20

    python benchmarks/planner_speed.py --checkpoint <run>/checkpoint.pt --batches 1 --planners   # every planner

Reference settings: N=500 candidates, H=5, 5 iterations, 50 elites, batch 1 and 20. ``--planners`` also times
each planner of configs/planner/ at its defaults against our CEM at the reference settings, alternately.
Also times the planning step's matrix multiplies alone (same shapes, same count):
the model's dense products in float32 ("matmul", the arithmetic bound of a plain
implementation), and the products our fused loop runs ("fused mm", one-hot products
replaced by lookups, in --dtype). Ours and torchrl's run alternately; "torchrl/ours" is the
median of the per-pair ratios. Speed is reported as ratios
measured in the same run; absolute times vary between machines and runs.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.modules.planners import CEMPlanner as TorchRLCEMPlanner

from rssm_mpc import RSSM, keys, load_checkpoint
from rssm_mpc.envs import ImaginationEnv
from rssm_mpc.jobs.precision import ranking_agreement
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


def timed_pair(fn_a, fn_b, repeats: int, warmup: int = 2) -> tuple[float, float, float]:
    """Median times of ``fn_a`` and ``fn_b`` run alternately, and the median of their per-pair ratios ``b / a``.

    Alternating puts both under the same machine state (other load, clock,
    cache) at nearly the same moment: on a shared virtual CPU the ratio of one
    pair is far steadier than either time.
    """
    for _ in range(warmup):
        fn_a()
        fn_b()
    a, b = [], []
    for _ in range(repeats):
        for fn, samples in ((fn_a, a), (fn_b, b)):
            start = time.perf_counter()
            fn()
            samples.append(time.perf_counter() - start)
    return statistics.median(a), statistics.median(b), statistics.median(y / x for x, y in zip(a, b))


def matmul_bound(
    model: RSSM, rows: int, horizon: int, iterations: int, repeats: int, fused: bool = False, dtype=torch.float32
) -> float:
    """Median time of the planning step's matrix multiplies alone.

    ``fused=False``: the model's dense products as written (one-hot state times
    the input layers included), in float32: the arithmetic bound of a
    straightforward implementation. ``fused=True``: the products our fused
    imagination loop actually runs (the one-hot products are lookups there), in
    ``dtype``: what is left of ours once element-wise work is subtracted.
    """
    if fused:
        det = model.det_size
        weights = [
            torch.cat([model.gru.weight_hh, model.reward_net[0].weight[:, :det]]),
            model.gru.weight_ih,
            *[m.weight for m in model.prior_net if isinstance(m, torch.nn.Linear)],
            *[m.weight for m in list(model.reward_net)[1:] if isinstance(m, torch.nn.Linear)],
        ]
    else:
        weights = [
            model.transition_in[0].weight,
            model.gru.weight_ih,
            model.gru.weight_hh,
            *[m.weight for m in model.prior_net if isinstance(m, torch.nn.Linear)],
            *[m.weight for m in model.reward_net if isinstance(m, torch.nn.Linear)],
        ]
    inputs = [torch.randn(rows, w.shape[1], dtype=dtype) for w in weights]
    transposed = [w.detach().to(dtype).t() for w in weights]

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
    parser.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32", help="our fast path's precision")
    parser.add_argument(
        "--planners",
        nargs="*",
        default=None,
        metavar="NAME",
        help="also time these planners (configs/planner/<name>.yaml defaults; none given: all) against our CEM",
    )
    parser.add_argument(
        "--chunking",
        action="store_true",
        help="also time our planner with large batches run in one pass (no chunks), alternately with the default",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = load_checkpoint(args.checkpoint)[0] if args.checkpoint else RSSM(3, 1).eval()
    spec = Bounded(-2.0, 2.0, shape=(1,))
    env = ImaginationEnv(model, spec)
    common = dict(
        planning_horizon=args.horizon, optim_steps=args.iterations, num_candidates=args.candidates, top_k=args.top_k
    )
    dtype = getattr(torch, args.dtype)
    # Our fast path's precision is the model's setting; torchrl's planner steps the env's modules, not the fast path.
    model.fast_path.matmul_dtype = None if dtype == torch.float32 else dtype
    ours = CEMPlanner(env, **common)
    theirs = TorchRLCEMPlanner(env, **common)
    print(
        f"CEM planning step: N={args.candidates}, H={args.horizon}, {args.iterations} iterations, K={args.top_k}, "
        f"RSSM det={model.det_size} stoch={model.num_categoricals}x{model.num_classes} "
        f"hidden={model.config['hidden_size']}, "
        f"{args.threads} thread(s), our imagination in {args.dtype}"
    )
    print(
        f"{'batch':>5} {'ours ms':>9} {'torchrl ms':>11} {'torchrl/ours':>13} {'matmul ms':>10} {'ours/matmul':>12} "
        f"{'fused mm ms':>12} {'ours/fused':>11}"
    )
    for batch in args.batches:
        h = torch.randn(batch, model.det_size) * 0.1
        s = model.prior(h).sample
        td = TensorDict({keys.DET_STATE: h, keys.STOCH_STATE: s}, [batch])
        with torch.no_grad():
            t_ours, t_theirs, speedup = timed_pair(lambda: ours(td.clone()), lambda: theirs(td.clone()), args.repeats)
        t_mm = matmul_bound(model, batch * args.candidates, args.horizon, args.iterations, args.repeats)
        t_fused = matmul_bound(model, batch * args.candidates, args.horizon, args.iterations, args.repeats, True, dtype)
        print(
            f"{batch:>5} {t_ours * 1e3:>9.1f} {t_theirs * 1e3:>11.1f} {speedup:>12.2f}x "
            f"{t_mm * 1e3:>10.1f} {t_ours / t_mm:>11.2f}x {t_fused * 1e3:>12.1f} {t_ours / t_fused:>10.2f}x"
        )
    if args.chunking:
        # The fused loop splits a CPU batch into chunks of about model.fast_path.chunk_rows rows;
        # one pass for comparison.
        default_rows = model.fast_path.chunk_rows
        print(
            f"{'batch':>5} {'chunked ms':>11} {'one pass ms':>12} {'one pass/chunked':>17}  "
            f"({default_rows} rows per chunk)"
        )
        for batch in args.batches:
            h = torch.randn(batch, model.det_size) * 0.1
            td = TensorDict({keys.DET_STATE: h, keys.STOCH_STATE: model.prior(h).sample}, [batch])

            def planned(rows):
                model.fast_path.chunk_rows = rows
                ours(td.clone())

            with torch.no_grad():
                t_chunked, t_whole, ratio = timed_pair(
                    lambda: planned(default_rows), lambda: planned(1 << 62), args.repeats
                )
            model.fast_path.chunk_rows = default_rows
            print(f"{batch:>5} {t_chunked * 1e3:>11.1f} {t_whole * 1e3:>12.1f} {ratio:>16.2f}x")
    if args.planners is not None:
        time_planners(args, model, spec, ours)
    if dtype != torch.float32:
        with torch.no_grad():
            rho, overlap = ranking_agreement(
                model, spec, dtype, candidates=args.candidates, horizon=args.horizon, top_k=args.top_k, starts=20
            )
        print(
            f"{args.dtype} against float32 on the same candidates: "
            f"rank correlation {rho:.3f}, elite overlap {overlap:.0%}"
        )


def time_planners(args, model, spec, cem) -> None:
    """Each planner at its config defaults (horizon --horizon; no terminal value or actor: a planner that needs the
    actor is skipped), alternately with our CEM at the reference settings."""
    from hydra import compose, initialize_config_dir

    from rssm_mpc.jobs.build import build_planner

    configs = Path(__file__).resolve().parents[1] / "configs" / "planner"
    names = args.planners or sorted(p.stem for p in configs.glob("*.yaml"))
    print(f"{'planner':>16} {'steps':>7} {'ms':>8} {'CEM ms':>8} {'CEM/planner':>12}  (batch {args.batches[0]})")
    batch = args.batches[0]
    h = torch.randn(batch, model.det_size) * 0.1
    td = TensorDict({keys.DET_STATE: h, keys.STOCH_STATE: model.prior(h).sample}, [batch])
    for name in names:
        with initialize_config_dir(config_dir=str(configs.parent), version_base="1.3"):
            cfg = compose(config_name="config", overrides=[f"planner={name}"]).planner  # as a run composes it
        try:
            planner = build_planner(cfg, model, spec, horizon=args.horizon)
        except ValueError as err:
            print(f"{name:>16} skipped: {err}")
            continue
        with torch.no_grad():
            t_cem, t_planner, _ = timed_pair(lambda: cem(td.clone()), lambda: planner(td.clone()), args.repeats)
        ratio = t_cem / t_planner
        print(f"{name:>16} {planner.imagined_steps:>7} {t_planner * 1e3:>8.1f} {t_cem * 1e3:>8.1f} {ratio:>11.1f}x")


if __name__ == "__main__":
    main()
