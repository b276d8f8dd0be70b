"""Training throughput of the default RSSM: updates per second and sampled steps per second.

    python benchmarks/train_throughput.py                  # batch 32 x 50 steps, reference sizes
    python benchmarks/train_throughput.py --threads 2

Collects a few random Pendulum episodes (not timed), then times ELBO updates
(sample a batch of windows, forward, backward, Adam step) after a warm-up, with
the posterior filter of ``rssm_mpc.models.filtering`` (the default) and with the
generic autograd loop (``RSSM.fast_filter = False``), alternately on two copies
of one model: "generic/fast" is the median of the per-pair ratios.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch

from rssm_mpc import RSSM, ELBOLoss
from rssm_mpc.data import collect_episodes, make_env, make_sequence_buffer, sample_windows
from rssm_mpc.training import data_statistics


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--seq-len", type=int, default=50)
    parser.add_argument("--updates", type=int, default=40)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    data = collect_episodes(make_env("Pendulum-v1", seed=0), args.episodes)
    buffer = make_sequence_buffer(data, args.batch_size, args.seq_len)
    model = RSSM(3, 1)
    model.set_normalization(**data_statistics(data))
    generic = copy.deepcopy(model)
    generic.fast_filter = False
    setups = []
    for m in (model, generic):
        setups.append((ELBOLoss(m), torch.optim.Adam(m.parameters(), lr=3e-4), m))

    def update(setup) -> tuple[float, float]:
        loss_module, optimizer, m = setup
        start = time.perf_counter()
        batch = sample_windows(buffer)
        sampled = time.perf_counter()
        out = loss_module(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(m.parameters(), 100.0)
        optimizer.step()
        return time.perf_counter() - start, sampled - start

    times: list[list[float]] = [[], []]
    sample_times: list[float] = []
    ratios = []
    for i in range(args.updates + 5):
        pair = [update(setup) for setup in setups]
        if i >= 5:  # warm-up
            for j, (t, s) in enumerate(pair):
                times[j].append(t)
            sample_times.append(pair[0][1])
            ratios.append(pair[1][0] / pair[0][0])
    steps = args.batch_size * args.seq_len
    print(
        f"RSSM det=128 stoch=16x16 hidden=128, batch {args.batch_size} x {args.seq_len} steps, "
        f"{args.threads} thread(s)"
    )
    for name, samples in (("fast filter", times[0]), ("generic loop", times[1])):
        per_update = statistics.median(samples)
        print(
            f"  {name:>12}: {per_update * 1e3:.1f} ms per update: {1 / per_update:.2f} updates/s, "
            f"{steps / per_update:,.0f} sampled steps/s"
        )
    print(f"  sampling the batch: {statistics.median(sample_times) * 1e3:.1f} ms; "
          f"generic/fast {statistics.median(ratios):.2f}x")  # fmt: skip


if __name__ == "__main__":
    main()
