"""Collecting episodes with torchrl's Collector, and saving them with their provenance."""

from __future__ import annotations

import datetime as _dt
import json
import platform
from importlib import metadata as _metadata
from pathlib import Path
from typing import Any, Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import EnvBase
from tqdm.auto import tqdm

from rssm_mpc import keys

_PACKAGES = ("rssm_mpc", "torch", "torchrl", "tensordict", "gymnasium", "numpy")


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            versions[name] = _metadata.version(name)
        except _metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def collect_episodes(
    env: EnvBase | Callable[[], EnvBase],
    episodes: int,
    policy=None,
    frames_per_batch: int = 1000,
    max_frames: int | None = None,
    progress: bool = False,
) -> TensorDictBase:
    """Run ``policy`` (default: uniformly random actions) for whole episodes.

    Uses :class:`torchrl.collectors.Collector` and keeps exactly the first
    ``episodes`` complete episodes, so episodes of any length (time limits or
    terminations) are handled alike.

    ``progress=True`` shows a progress bar of the episodes finished.

    Returns:
        A flat ``[frames]`` tensordict in the collector's layout
        (``observation``, ``action``, ``("next", "reward")``, ...), with
        ``("collector", "traj_ids")`` numbered ``0 .. episodes-1``.
    """
    if episodes <= 0:
        raise ValueError(f"collect.episodes must be a positive integer, got {episodes!r}")
    collector = Collector(
        env,
        policy=policy,
        frames_per_batch=frames_per_batch,
        total_frames=-1 if max_frames is None else max_frames,
    )
    batches, finished = [], 0
    bar = tqdm(total=episodes, desc="collect", unit="episode", disable=not progress, leave=False)
    try:
        for batch in collector:
            batches.append(batch.clone())
            done = int(batch[keys.NEXT, keys.DONE].sum())
            finished += done
            bar.update(min(done, episodes - bar.n))
            if finished >= episodes:
                break
    finally:
        bar.close()
        collector.shutdown()
    data = torch.cat(batches)
    done = data[keys.NEXT, keys.DONE].reshape(-1)
    if int(done.sum()) < episodes:
        raise RuntimeError(f"collection stopped after {int(done.sum())} of {episodes} episodes")
    last = int(done.nonzero()[episodes - 1])
    data = data[: last + 1]
    # Renumber episodes 0..n-1 in the order they finished.
    starts = torch.zeros_like(done[: last + 1], dtype=torch.long)
    starts[1:] = done[:last].long()
    data.set(keys.TRAJ_ID, starts.cumsum(0))
    return data


def split_episodes(data: TensorDictBase) -> list[TensorDictBase]:
    """Split a flat collected tensordict into one tensordict per episode."""
    ids = data.get(keys.TRAJ_ID)
    boundaries = torch.nonzero(ids[1:] != ids[:-1]).reshape(-1) + 1
    edges = [0, *boundaries.tolist(), ids.shape[0]]
    return [data[a:b] for a, b in zip(edges[:-1], edges[1:])]


def save_dataset(data: TensorDictBase, path: str | Path, provenance: dict[str, Any]) -> Path:
    """Save ``data`` under the folder ``path`` with ``provenance.json`` beside it.

    The provenance gets the save time and the package versions added. An
    existing folder is never written into.
    """
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"dataset folder {path} exists; refusing to overwrite it")
    path.mkdir(parents=True)
    data.memmap(path / "data")
    info = dict(provenance)
    info.setdefault("saved_at", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
    info.setdefault("versions", package_versions())
    info["frames"] = int(data.shape[0])
    info["episodes"] = int(data.get(keys.TRAJ_ID).unique().numel())
    (path / "provenance.json").write_text(json.dumps(info, indent=2, default=str))
    return path


def load_dataset(path: str | Path) -> tuple[TensorDictBase, dict[str, Any]]:
    """Load a dataset saved by :func:`save_dataset`: returns ``(data, provenance)``."""
    path = Path(path)
    if not (path / "data").is_dir():
        raise FileNotFoundError(f"no dataset at {path} (expected {path / 'data'})")
    data = TensorDict.load_memmap(path / "data").to_tensordict()
    provenance = json.loads((path / "provenance.json").read_text()) if (path / "provenance.json").exists() else {}
    return data, provenance
