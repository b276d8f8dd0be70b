"""The world-model training loop."""

from __future__ import annotations

import math
import time
from typing import Callable, Iterable

import torch
from tensordict import TensorDictBase
from torch import nn
from tqdm.auto import tqdm

from rssm_mpc import keys
from rssm_mpc.data.buffer import sample_windows


def data_statistics(data: TensorDictBase) -> dict[str, torch.Tensor]:
    """Mean and std of observations and rewards (the model's standardisation).

    Frames (uint8 observations) get the fixed scaling of images, 0..255 to [-0.5, 0.5], not per-pixel
    statistics (a pixel that never changes in the data would be divided by almost nothing).
    """
    obs = data.get(keys.OBSERVATION)
    reward = data.get((keys.NEXT, keys.REWARD)).float()
    if obs.dtype == torch.uint8:
        obs_loc, obs_scale = torch.full(obs.shape[1:], 127.5), torch.full(obs.shape[1:], 255.0)
    else:
        obs = obs.float()
        obs_loc, obs_scale = obs.mean(0), obs.std(0).clamp(min=1e-3)
    return {
        "obs_loc": obs_loc,
        "obs_scale": obs_scale,
        "reward_loc": reward.mean().reshape(1),
        "reward_scale": reward.std().clamp(min=1e-3).reshape(1),
    }


def updates_per_epoch(num_frames: int, batch_size: int, seq_len: int) -> int:
    """Updates that sample as many steps as the dataset holds (one epoch, in expectation)."""
    return max(1, math.ceil(num_frames / (batch_size * seq_len)))


def train_world_model(
    loss_module: nn.Module,
    buffer,
    epochs: int,
    updates: int,
    lr: float = 3e-4,
    grad_clip: float = 100.0,
    logger=None,
    epoch_hooks: Iterable[Callable[[int], dict | None]] = (),
    progress: bool = True,
    *,
    optimizer: torch.optim.Optimizer | None = None,
    start_epoch: int = 0,
    epoch_offset: int = 0,
    on_epoch_end: Callable[[int, dict, torch.optim.Optimizer], None] | None = None,
    skip_nonfinite: bool = False,
) -> list[dict[str, float]]:
    """Train with Adam on windows sampled from ``buffer``.

    Args:
        loss_module: returns a tensordict whose ``loss_*`` entries are summed
            (e.g. :class:`~rssm_mpc.training.ELBOLoss`); other scalar entries
            are averaged and logged too.
        buffer: a :func:`~rssm_mpc.data.make_sequence_buffer` buffer.
        epochs: number of epochs.
        updates: gradient updates per epoch.
        lr: Adam learning rate.
        grad_clip: max global gradient norm.
        logger: a torchrl logger (or ``None``); gets every per-epoch value.
        epoch_hooks: called as ``hook(epoch)`` after each epoch; a returned
            dict of scalars is logged and stored in the history.
        progress: show a progress bar.
        optimizer: the optimiser to step (default: a new Adam at ``lr`` over the loss's parameters); pass
            a restored one to continue a run.
        start_epoch: epochs already done (a resumed run continues with epoch ``start_epoch + 1``).
        epoch_offset: added to the epoch numbers logged, given to the hooks and stored in the history
            (a later training phase continues the numbering).
        on_epoch_end: called as ``on_epoch_end(epoch, record, optimizer)`` after each epoch's hooks
            (where a job saves its resumable state).
        skip_nonfinite: skip (and count, as ``skipped_updates``) an update whose loss or gradient norm is
            not finite instead of stopping; costs one host sync per update. An epoch whose every update
            is skipped still stops training.

    Raises:
        FloatingPointError: a loss term or the gradient norm was not finite in an epoch (named), or with
            ``skip_nonfinite`` no update of an epoch was finite.

    Returns:
        One dict per epoch: ``obs_loss``, ``reward_loss``, ``kl_loss``,
        ``total_loss``, ``kl``, ``grad_norm``, ``epoch_time_s`` (+ hook values).
    """
    if epochs <= 0 or updates <= 0:
        raise ValueError(f"train.epochs and updates per epoch must be positive, got {epochs}, {updates}")
    if not 0 <= start_epoch <= epochs:
        raise ValueError(f"start_epoch must be in [0, epochs={epochs}], got {start_epoch}")
    params = [p for p in loss_module.parameters() if p.requires_grad]
    if optimizer is None:
        optimizer = torch.optim.Adam(params, lr=lr)
    history: list[dict[str, float]] = []
    bar = tqdm(range(start_epoch + 1, epochs + 1), desc="train", disable=not progress, unit="epoch")
    loss_module.train()
    for local_epoch in bar:
        epoch = local_epoch + epoch_offset
        start = time.perf_counter()
        sums: dict[str, torch.Tensor] = {}
        skipped = 0
        for _ in range(updates):
            batch = sample_windows(buffer)
            out = loss_module(batch)
            total = sum(v for k, v in out.items() if k.startswith("loss_"))
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            grad_norm = nn.utils.clip_grad_norm_(params, grad_clip)
            if skip_nonfinite and not bool(torch.isfinite(total) & torch.isfinite(grad_norm)):
                skipped += 1
                optimizer.zero_grad(set_to_none=True)
                continue
            optimizer.step()
            # Accumulate on the device: no host sync inside the epoch.
            values = dict(out.detach().items())
            values["loss_total"] = total.detach()
            values["grad_norm"] = grad_norm.detach()
            for k, v in values.items():
                sums[k] = sums[k] + v if k in sums else v
        done = updates - skipped
        if done == 0:
            raise FloatingPointError(
                f"training diverged in epoch {epoch}: every one of its {updates} updates had a non-finite loss or "
                "gradient (skipped). Lower train.lr or train.grad_clip, or check the data for NaN or infinite values"
            )
        record = {_name(k): float(v) / done for k, v in sums.items()}
        diverged = sorted(k for k, v in record.items() if not math.isfinite(v))
        if diverged:
            # Checked once per epoch (no host sync per update): the weights of this epoch are not to be trusted.
            raise FloatingPointError(
                f"training diverged in epoch {epoch}: {', '.join(diverged)} not finite (mean over the epoch's "
                f"{updates} updates); the last finite epoch was {epoch - 1}. Lower train.lr or train.grad_clip, "
                "or check the data for NaN or infinite values"
            )
        if skip_nonfinite:
            record["skipped_updates"] = skipped
        record["epoch"] = epoch
        record["epoch_time_s"] = time.perf_counter() - start
        for hook in epoch_hooks:
            extra = hook(epoch)
            if extra:
                record.update(extra)
        history.append(record)
        if logger is not None:
            for k, v in record.items():
                if k != "epoch":
                    logger.log_scalar(f"train/{k}", v, step=epoch)
        bar.set_postfix(total=f"{record['total_loss']:.3f}", obs=f"{record['obs_loss']:.3f}", kl=f"{record['kl']:.2f}")
        if on_epoch_end is not None:
            on_epoch_end(epoch, record, optimizer)
    loss_module.eval()
    return history


def _name(key: str) -> str:
    """``loss_obs`` -> ``obs_loss`` (the reference recipe's history keys)."""
    return f"{key[5:]}_loss" if key.startswith("loss_") else key
