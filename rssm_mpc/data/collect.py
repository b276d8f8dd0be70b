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
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.envs import EnvBase
from tqdm.auto import tqdm

from rssm_mpc import keys
from rssm_mpc.files import atomic_dir, file_manifest, json_ready, verify_manifest

PROVENANCE = "provenance.json"

_PACKAGES = ("rssm_mpc", "torch", "torchrl", "tensordict", "gymnasium", "numpy")


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            versions[name] = _metadata.version(name)
        except _metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


class ScaledRandomPolicy(TensorDictModuleBase):
    """Uniform random actions from the central ``scale`` share of a bounded continuous action spec.

    ``scale=0.25`` on Pendulum's ``[-2, 2]`` draws from ``[-0.5, 0.5]``: data that covers only part of the
    state space (small torques never swing the pendulum up), for studies of what a model does not know.
    """

    def __init__(self, action_spec, scale: float, action_key=keys.ACTION):
        super().__init__()
        if not 0.0 < float(scale) <= 1.0:
            raise ValueError(f"collect.random_action_scale must be in (0, 1], got {scale!r}")
        if action_spec.domain != "continuous" or not hasattr(action_spec.space, "low"):
            raise ValueError("collect.random_action_scale applies to bounded continuous actions only")
        low, high = action_spec.space.low, action_spec.space.high
        centre, half = (low + high) / 2, (high - low) / 2 * float(scale)
        self.register_buffer("low", (centre - half).float())
        self.register_buffer("high", (centre + half).float())
        self.action_key, self.shape = action_key, tuple(action_spec.shape)
        self.in_keys, self.out_keys = [], [action_key]

    def forward(self, tensordict):
        batch = tensordict.batch_size
        u = torch.rand(*batch, *self.shape, device=self.low.device, dtype=self.low.dtype)
        tensordict.set(self.action_key, (self.low + (self.high - self.low) * u).to(tensordict.device or u.device))
        return tensordict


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
        # Our envs carry what our policies read (make_env adds the step counter); add nothing behind the caller.
        auto_register_policy_transforms=False,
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


class DatasetError(ValueError):
    """A saved dataset that cannot be trusted (damaged, incomplete, edited); the message names the file."""


def save_dataset(data: TensorDictBase, path: str | Path, provenance: dict[str, Any]) -> Path:
    """Save ``data`` under the folder ``path`` with ``provenance.json`` beside it.

    The provenance gets the save time, the package versions and a manifest of
    the saved files (size and SHA-256 of each), which :func:`load_dataset`
    checks. The folder appears complete or not at all (it is written under a
    temporary name and renamed), and an existing folder is never written into.
    """
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"dataset folder {path} exists; refusing to overwrite it")
    with atomic_dir(path) as tmp:
        data.memmap(tmp / "data")
        info = dict(provenance)
        info.setdefault("saved_at", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
        info.setdefault("versions", package_versions())
        info["frames"] = int(data.shape[0])
        info["episodes"] = int(data.get(keys.TRAJ_ID).unique().numel())
        info["files"] = file_manifest(tmp / "data")
        (tmp / PROVENANCE).write_text(json.dumps(json_ready(info), indent=2, default=str))
    return path


def read_provenance(path: str | Path) -> dict[str, Any]:
    """A dataset folder's ``provenance.json``.

    Raises:
        DatasetError: the file is missing or not valid JSON (named).
    """
    file = Path(path) / PROVENANCE
    if not file.is_file():
        raise DatasetError(
            f"dataset {path}: no {PROVENANCE}, so neither its env nor its files can be checked; "
            "collect it again (or give a folder written by rssm_mpc's save_dataset)"
        )
    try:
        info = json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DatasetError(f"dataset {path}: {file} is damaged (not valid JSON: {err})") from None
    if not isinstance(info, dict):
        raise DatasetError(f"dataset {path}: {file} is not a JSON object")
    return info


def load_dataset(path: str | Path, verify: bool = True) -> tuple[TensorDictBase, dict[str, Any]]:
    """Load a dataset saved by :func:`save_dataset`: returns ``(data, provenance)``, ``data`` in memory.

    Every file is checked against the size and checksum recorded when it was
    saved (``verify=False`` skips the checksums, not the sizes), and the files
    are opened read-only: loading never changes a saved dataset. Datasets saved
    before manifests were recorded load with their sizes checked against their
    own metadata.

    Raises:
        FileNotFoundError: no dataset at ``path``.
        DatasetError: a missing, resized, changed or unreadable file, named.
    """
    path = Path(path)
    if not (path / "data").is_dir():
        raise FileNotFoundError(f"no dataset at {path} (expected {path / 'data'})")
    provenance = read_provenance(path)
    manifest = provenance.get("files")
    if manifest is not None:
        if not verify:
            manifest = {k: {**v, "sha256": None} for k, v in manifest.items()}
        problems = [p for p in verify_manifest(path / "data", manifest) if verify or "checksum" not in p]
        if problems:
            raise DatasetError(
                f"dataset {path}: damaged or edited since it was saved: {'; '.join(problems[:5])}"
                f"{' ...' if len(problems) > 5 else ''}. Collect it again, or restore the folder"
            )
    try:
        stored = TensorDict.load_memmap(path / "data", mode="r")
        _check_sizes(stored, path / "data")
        data = stored.to_tensordict()
    except DatasetError:
        raise
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DatasetError(f"dataset {path}: a meta.json under {path / 'data'} is damaged ({err})") from None
    except (RuntimeError, ValueError, OSError, KeyError, TypeError) as err:
        raise DatasetError(f"dataset {path}: its files cannot be read ({str(err).splitlines()[0][:200]})") from None
    return data, provenance


def _check_sizes(stored: TensorDictBase, folder: Path) -> None:
    """Each memory-mapped file holds exactly the bytes its metadata promises (a truncated file is refused)."""
    for key, tensor in stored.items(True, True):
        name = "/".join(key) if isinstance(key, tuple) else key
        file = folder / f"{name}.memmap"
        if file.is_file():
            expected = tensor.numel() * tensor.element_size()
            size = file.stat().st_size
            if size != expected:
                raise DatasetError(
                    f"dataset {folder.parent}: {file.relative_to(folder)} has {size} bytes where its metadata "
                    f"promises {expected} (truncated or damaged). Collect it again, or restore the folder"
                )
