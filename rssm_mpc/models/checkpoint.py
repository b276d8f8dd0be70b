"""Saving and loading world models with the settings needed to rebuild them, safely.

A checkpoint is plain data: a format tag and version, the model's registered
class name, its constructor settings, its tensors and metadata. Loading reads it
with ``torch.load(weights_only=True)`` (no object in the file is unpickled into
code) and builds the class from :data:`MODEL_REGISTRY`, never from an import
path found in the file. Writes are atomic: a file appears complete or not at all.
"""

from __future__ import annotations

import pickle
import pickletools
import re
import warnings
import zipfile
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
    if getattr(model, "error_calibration", None):
        payload["error_calibration"] = model.error_calibration
    return atomic_write(path, lambda tmp: torch.save(payload, tmp))


def _whole_sentences(line: str, limit: int = 200) -> str:
    """``line`` cut to the sentences that end within ``limit`` characters (all of it if the first one is longer)."""
    if len(line) <= limit:
        return line
    ends = [m.end() for m in re.finditer(r"\.(?=\s)", line[:limit])]
    return line[: ends[-1]] if ends else line


def _first_line(err: BaseException) -> str:
    return _whole_sentences((str(err).splitlines() or [type(err).__name__])[0])


#: How torch names the global its safe unpickler refused (``GLOBAL builtins.print was not an allowed global``).
_REFUSED_GLOBAL = re.compile(r"Unsupported global: GLOBAL (\S+) was not an allowed global")
#: Pickle opcodes that name a global (a class or function the unpickler would import and call).
_GLOBAL_OPCODES = ("GLOBAL", "INST")
_STRING_OPCODES = ("SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE", "SHORT_BINSTRING", "BINSTRING")


def _globals_of_plain_pickle(path: Path) -> list[str]:
    """The globals a plain pickle file (not torch's zip format) names, read opcode by opcode, never loaded.

    torch's safe unpickler stops at the first opcode it does not support (a protocol-4 frame, say) before it
    reaches a global, so its message does not tell a pickle of code from damage; this scan does.
    """
    if zipfile.is_zipfile(path):
        return []
    names, strings = [], []
    try:
        with open(path, "rb") as f:
            for opcode, arg, _ in pickletools.genops(f):  # stops at the first pickle's STOP
                if opcode.name in _GLOBAL_OPCODES:
                    names.append(str(arg).replace(" ", "."))
                elif opcode.name == "STACK_GLOBAL":
                    names.append(".".join(strings[-2:]) if len(strings) >= 2 else "a global")
                elif opcode.name in _STRING_OPCODES:
                    strings.append(str(arg))
    except Exception:  # not a complete pickle: damage, whatever it names
        return []
    return list(dict.fromkeys(names))


def _cause(err: BaseException) -> str:
    """The underlying error in full and in torch's own words, without torch's advice on loading it anyway."""
    text = str(err)
    inner = re.search(r"WeightsUnpickler error:(.*)", text, re.S)
    if inner:  # the text before it is torch's advice to switch the safe unpickler off
        text = inner.group(1)
    text = re.split(r"\s*(?:Please use `torch\.serialization|Check the documentation of torch\.load)", text)[0]
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    line = _whole_sentences(lines[0] if lines else "").rstrip(" .;:")
    return f"{type(err).__name__}: {line}" if line else f"{type(err).__name__}, with no message"


def load_error_message(
    path: str | Path, err: BaseException, what: str = "checkpoint", writer: str = "save_checkpoint"
) -> str:
    """Why ``torch.load(path, weights_only=True)`` failed with ``err``, in full sentences: a file whose
    unpickling would run code (naming the globals it asks for), or one that is not a ``what`` at all.

    Args:
        path: the file.
        err: what ``torch.load`` raised.
        what: what the file should have been, in words.
        writer: the rssm_mpc function that writes such files.
    """
    path = Path(path)
    refused = _REFUSED_GLOBAL.findall(str(err)) if isinstance(err, pickle.UnpicklingError) else []
    if isinstance(err, pickle.UnpicklingError) and not refused:
        refused = _globals_of_plain_pickle(path)
    if refused:
        named = ", ".join(repr(name) for name in refused)
        return (
            f"{path}: refused: it holds Python objects that would run code when loaded ({named}), and rssm_mpc "
            f"loads {what}s only as plain data; it was not written by rssm_mpc's {writer}, or it was altered."
        )
    if isinstance(err, (PermissionError, IsADirectoryError)):
        return f"{path}: cannot be read ({err.strerror or _cause(err)})."
    # Other OS errors come from torch's reader too: a truncated archive, read past its end, raises EINVAL.
    size = path.stat().st_size if path.is_file() else 0
    if size == 0:
        return f"{path}: not a {what}: the file is empty (damaged or truncated)."
    return f"{path}: not a {what} (damaged, truncated or another kind of file, {size} bytes: {_cause(err)})."


def _read(path: Path) -> dict:
    try:
        with warnings.catch_warnings():
            # torch's note on a pickle protocol it may not read: the error below says what is wrong, if anything.
            warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
            payload = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError, AttributeError, IndexError) as err:
        message = load_error_message(path, err)
        hint = "" if message.startswith(f"{path}: refused") else " Train again (overwrite=true), or restore the file."
        raise CheckpointError(message + hint) from None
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
        if payload.get("error_calibration"):
            model.error_calibration = payload["error_calibration"]
    except (TypeError, ValueError, RuntimeError) as err:
        raise CheckpointError(
            f"checkpoint {path}: its {name} settings or weights do not fit the class: {_first_line(err)}"
        ) from None
    return model.to(device).eval(), payload.get("metadata", {})
