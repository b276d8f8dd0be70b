"""Saving and loading world models with the settings needed to rebuild them, safely.

A checkpoint is plain data: a format tag and version, the model's registered
class name, its constructor settings, its tensors and metadata. Loading reads it
with ``torch.load(weights_only=True)`` (no object in the file is unpickled into
code) and builds the class from :data:`MODEL_REGISTRY`, never from an import
path found in the file. Writes are atomic: a file appears complete or not at all.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import torch
from torch import nn

from rssm_mpc.files import atomic_write
from rssm_mpc.models.ensemble import RSSMEnsemble
from rssm_mpc.models.oracle import CartPoleOracle, PendulumOracle
from rssm_mpc.models.rssm import RSSM
from rssm_mpc.models.value import LatentActorCritic, MemberActorCritics

FORMAT = "rssm_mpc.checkpoint"
#: Version 1 added the format tag and registered class names (files without them are read as version 0).
FORMAT_VERSION = 1
#: The classes a checkpoint may name: the package's models. Add your own with :func:`register_model`.
MODEL_REGISTRY: dict[str, type[nn.Module]] = {
    cls.__name__: cls
    for cls in (RSSM, RSSMEnsemble, PendulumOracle, CartPoleOracle, LatentActorCritic, MemberActorCritics)
}


class CheckpointError(ValueError):
    """A file that is not a loadable checkpoint; the message names the file, what is wrong and what to do."""


def register_model(cls: type[nn.Module]) -> type[nn.Module]:
    """Allow checkpoints of ``cls`` (a model whose ``config`` holds its constructor's keyword arguments).

    Usable as a class decorator.
    """
    MODEL_REGISTRY[cls.__name__] = cls
    return cls


def save_checkpoint(
    path: str | Path, model: nn.Module, metadata: dict[str, Any] | None = None, overwrite: bool = False
) -> Path:
    """Write ``model`` (registered class name, constructor settings, weights) and ``metadata`` to ``path``.

    The model's class must be in :data:`MODEL_REGISTRY` and expose its constructor
    keyword arguments as ``model.config``; ``metadata`` must be plain data (dicts,
    lists, strings, numbers, tensors). An existing file is never replaced unless
    ``overwrite=True``.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"checkpoint {path} exists; refusing to overwrite it")
    name = type(model).__name__
    if MODEL_REGISTRY.get(name) is not type(model):
        raise ValueError(f"save_checkpoint: {name} is not a registered model class; register it with register_model")
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "class": name,
        "config": dict(model.config),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "metadata": metadata or {},
    }
    calibration = getattr(model, "calibration", None)
    if calibration:
        payload["calibration"] = {str(k): float(v) for k, v in calibration.items()}
    return atomic_write(path, lambda tmp: torch.save(payload, tmp))


def _first_line(err: BaseException) -> str:
    return (str(err).splitlines() or [type(err).__name__])[0][:200]


def _read(path: Path) -> dict:
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        # A GLOBAL the safe unpickler will not resolve is code the file asks to run; anything else is damage.
        if "Unsupported global" in str(err):
            raise CheckpointError(
                f"checkpoint {path}: refused: it holds objects other than tensors and plain data, which loading "
                f"would run as code; it was not written by rssm_mpc's save_checkpoint. Load only files you trust "
                f"({_first_line(err)})"
            ) from None
        raise CheckpointError(
            f"checkpoint {path}: damaged or not a checkpoint (unpickling failed: {_first_line(err)})"
        ) from None
    except (RuntimeError, EOFError, OSError, ValueError, AttributeError, IndexError) as err:
        size = path.stat().st_size
        raise CheckpointError(
            f"checkpoint {path}: damaged, truncated or not a torch file ({size} bytes): {_first_line(err)}. "
            "Train again (overwrite=true), or restore the file"
        ) from None
    if not isinstance(payload, dict) or not {"class", "config", "state_dict"} <= set(payload):
        raise CheckpointError(f"checkpoint {path}: not an rssm_mpc checkpoint (no class, config and state_dict)")
    return payload


def load_checkpoint(path: str | Path, device: torch.device | str = "cpu") -> tuple[nn.Module, dict[str, Any]]:
    """Rebuild the model saved by :func:`save_checkpoint`; returns ``(model, metadata)``.

    Raises:
        FileNotFoundError: no file at ``path``.
        CheckpointError: a damaged or foreign file, an unknown or unregistered model class, a newer format,
            or weights that do not fit the class's settings; the message names the file and what to do.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint: no file at {path}")
    payload = _read(path)
    version = payload.get("version", 0)
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path}: format version {version!r} is newer than this rssm_mpc reads ({FORMAT_VERSION}); "
            "upgrade rssm_mpc"
        )
    name = payload["class"]
    if version == 0 and isinstance(name, str) and name.startswith("rssm_mpc."):
        name = name.rsplit(".", 1)[-1]  # version 0 stored the import path of one of the package's classes
    cls = MODEL_REGISTRY.get(name) if isinstance(name, str) else None
    if cls is None:
        raise CheckpointError(
            f"checkpoint {path}: model class {payload['class']!r} is not one this package loads "
            f"({', '.join(sorted(MODEL_REGISTRY))}); register your own with rssm_mpc.models.register_model"
        )
    config = payload["config"]
    if not isinstance(config, dict):
        raise CheckpointError(f"checkpoint {path}: its settings are not a mapping")
    try:
        model = cls(**config)
        model.load_state_dict(payload["state_dict"])
        if payload.get("calibration"):
            model.calibration = payload["calibration"]
    except (TypeError, ValueError, RuntimeError) as err:
        raise CheckpointError(
            f"checkpoint {path}: its {name} settings or weights do not fit the class: {_first_line(err)}"
        ) from None
    return model.to(device).eval(), payload.get("metadata", {})
