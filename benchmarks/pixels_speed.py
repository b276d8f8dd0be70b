"""What planning from pixels costs against planning from the state, in the same run (ratios).

    python benchmarks/pixels_speed.py                     # PlaNet's depth 32, the default batch (32 x 50)
    python benchmarks/pixels_speed.py --depth 16 --batch 16 --seq-len 32

Times, alternately (so both see the same machine state): one world-model update (ELBO, backward, Adam step)
of the state RSSM and of the image RSSM (the same latent sizes, convolutions for the frames); one control step
of the MPC agent (encode the observation, plan with CEM at the reference settings, step the latent) on each.
The state model reads Pendulum's 3 numbers, the image model 64 x 64 RGB frames of the same task. Also measures
the replay buffer's memory per 100,000 collected frames. Report ratios with the CPU this prints.
"""

from __future__ import annotations

import argparse
import platform
import subprocess
import sys
from pathlib import Path

import torch
from torchrl.data import Bounded

from rssm_mpc import RSSM, keys
from rssm_mpc.agent import MPCAgent
from rssm_mpc.data import collect_episodes, make_env, make_sequence_buffer, sample_windows
from rssm_mpc.envs import ImaginationEnv
from rssm_mpc.planners import CEMPlanner
from rssm_mpc.training import ELBOLoss, data_statistics

sys.path.insert(0, str(Path(__file__).resolve().parent))
from planner_speed import timed_pair  # noqa: E402


def cpu_name() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        return next(line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name"))
    except Exception:
        return platform.processor() or "unknown CPU"


def updater(model, data, batch: int, seq_len: int):
    model.set_normalization(**data_statistics(data))
    buffer = make_sequence_buffer(data, batch, seq_len)
    loss, opt = ELBOLoss(model), torch.optim.Adam(model.parameters(), 3e-4)

    def update():
        out = loss(sample_windows(buffer))
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    return update


def control_step(model, data):
    planner = CEMPlanner(ImaginationEnv(model.eval(), Bounded(-2.0, 2.0, shape=(1,))), planning_horizon=5,
                         optim_steps=5, num_candidates=500, top_k=50)  # fmt: skip
    agent = MPCAgent(model, planner)
    td = data[:1].select(keys.OBSERVATION, keys.STEP_COUNT).clone()

    def step():
        agent.reset()
        agent(td.clone())

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--depth", type=int, default=32, help="the image model's cnn_depth")
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--seq-len", type=int, default=50)
    parser.add_argument("--episodes", type=int, default=2, help="Pendulum episodes to sample the windows from")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    state = collect_episodes(make_env("Pendulum-v1", seed=0), args.episodes, frames_per_batch=200)
    frames = collect_episodes(make_env("Pendulum-v1", seed=0, from_pixels=True), args.episodes, frames_per_batch=200)
    state_model = RSSM(3, 1)
    image_model = RSSM(frames[keys.OBSERVATION].shape[-1], 1, image_shape=(3, 64, 64), cnn_depth=args.depth)
    print(f"{cpu_name()}, {args.threads} thread(s), torch {torch.__version__}; windows {args.batch} x {args.seq_len}, "
          f"image model cnn_depth={args.depth}")  # fmt: skip

    a, b, ratio = timed_pair(updater(state_model, state, args.batch, args.seq_len),
                             updater(image_model, frames, args.batch, args.seq_len), args.repeats)  # fmt: skip
    print(f"world-model update: state {a * 1e3:.0f} ms, pixels {b * 1e3:.0f} ms, pixels/state {ratio:.1f}x")
    a, b, ratio = timed_pair(control_step(state_model, state), control_step(image_model, frames), args.repeats)
    print(f"control step (encode + CEM N=500 H=5 5 iterations): state {a * 1e3:.1f} ms, pixels {b * 1e3:.1f} ms, "
          f"pixels/state {ratio:.2f}x")  # fmt: skip

    per_frame = frames.bytes() / frames.shape[0]
    buffer = make_sequence_buffer(frames, args.batch, args.seq_len, capacity=frames.shape[0])
    stored = buffer.storage[: len(buffer)].bytes() / len(buffer)
    print(f"replay buffer: {stored:,.0f} bytes per stored step (collected {per_frame:,.0f}; the frame is kept as "
          f"observation and as next observation, uint8): {stored * 1e5 / 2**30:.2f} GiB per 100,000 frames")


if __name__ == "__main__":
    main()
