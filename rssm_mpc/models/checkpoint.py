"""Saving and loading world models with the settings needed to rebuild them."""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

import torch
from torch import nn


def save_checkpoint(
    path: str | Path, model: nn.Module, metadata: dict[str, Any] | None = None, overwrite: bool = False
) -> Path:
    """Write ``model`` (class, constructor settings, weights) and ``metadata`` to ``path``.

    The model must expose its constructor keyword arguments as ``model.config``.
    An existing file is never replaced unless ``overwrite=True``.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"checkpoint {path} exists; refusing to overwrite it")
    path.parent.mkdir(parents=True, exist_ok=True)
    cls = type(model)
    payload = {
        "class": f"{cls.__module__}.{cls.__qualname__}",
        "config": dict(model.config),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "metadata": metadata or {},
    }
    torch.save(payload, path)
    return path


def load_checkpoint(path: str | Path, device: torch.device | str = "cpu") -> tuple[nn.Module, dict[str, Any]]:
    """Rebuild the model saved by :func:`save_checkpoint`; returns ``(model, metadata)``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint: no file at {path}")
    payload = torch.load(path, map_location="cpu", weights_only=False)
    module_name, _, cls_name = payload["class"].rpartition(".")
    cls = getattr(importlib.import_module(module_name), cls_name)
    model = cls(**payload["config"])
    model.load_state_dict(payload["state_dict"])
    return model.to(device).eval(), payload.get("metadata", {})
