"""Training throughput of the default RSSM: updates per second and sampled steps per second.

    python benchmarks/train_throughput.py                  # batch 32 x 50 steps, reference sizes
    python benchmarks/train_throughput.py --threads 2

Collects a few random Pendulum episodes (not timed), then times ELBO updates
(sample a batch of windows, forward, backward, Adam step) after a warm-up.
"""

from __future__ import annotations

import argparse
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
    loss_module = ELBOLoss(model)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-4)
    times, sample_times = [], []
    for i in range(args.updates + 5):
        start = time.perf_counter()
        batch = sample_windows(buffer)
        sampled = time.perf_counter()
        out = loss_module(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 100.0)
        optimizer.step()
        if i >= 5:  # warm-up
            times.append(time.perf_counter() - start)
            sample_times.append(sampled - start)
    per_update = statistics.median(times)
    steps = args.batch_size * args.seq_len
    print(
        f"RSSM det=128 stoch=16x16 hidden=128, batch {args.batch_size} x {args.seq_len} steps, "
        f"{args.threads} thread(s)\n"
        f"  {per_update * 1e3:.1f} ms per update (of which sampling {statistics.median(sample_times) * 1e3:.1f} ms): "
        f"{1 / per_update:.2f} updates/s, {steps / per_update:,.0f} sampled steps/s"
    )


if __name__ == "__main__":
    main()
