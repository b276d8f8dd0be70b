"""A training run's resumable state: what it has done, and everything needed to go on exactly where it stopped.

``scripts/train.py`` writes ``training_state.pt`` into its run directory at the
start, at the end of each phase and at the points where a phase saves its progress
(each saved dataset, every ``train.checkpoint_every`` epochs, every record of the
value's updates, each batch of evaluation episodes): :class:`~rssm_mpc.jobs.runner.Runner`.
It holds the phases done and their outputs, the phase in progress and how far it got
(weights, optimisers, histories), the wall times and the random number generators'
states (torch, CUDA, numpy, Python), so a resumed run draws the same numbers
as an uninterrupted one. It is plain data (loaded with
``torch.load(weights_only=True)``) and written atomically; it is removed when
the run completes (``results.json`` then marks the run as done).

``resume=<run dir>`` (or ``resume=auto``: the run's own directory, if it holds
a state) continues from it; :func:`config_differences` refuses a resume whose
settings differ from the interrupted run's, apart from :data:`FREE_SETTINGS` and,
after a divergence, the settings the diverged phase names as its remedies.
"""

from __future__ import annotations

import pickle
import random
import warnings
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from rssm_mpc.files import atomic_write
from rssm_mpc.models.checkpoint import load_error_message

STATE = "training_state.pt"
FORMAT = "rssm_mpc.training_state"
FORMAT_VERSION = 2
#: Settings a resumed run may change: where and how it reports, not what it computes.
FREE_SETTINGS = ("resume", "overwrite", "progress", "logger", "threads", "device")


class ResumeError(ValueError):
    """A run directory that cannot be resumed; the message says why and what to do."""


def rng_state() -> dict[str, Any]:
    """The states of every random number generator a run draws from, as plain data."""
    np_state = np.random.get_state(legacy=False)
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {
            "bit_generator": np_state["bit_generator"],
            "key": torch.from_numpy(np_state["state"]["key"].astype(np.int64)),
            "pos": int(np_state["state"]["pos"]),
            "has_gauss": int(np_state["has_gauss"]),
            "gauss": float(np_state["gauss"]),
        },
        "python": list(_plain(random.getstate())),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore :func:`rng_state`'s generators."""
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    npy = state["numpy"]
    np.random.set_state(
        {
            "bit_generator": npy["bit_generator"],
            "state": {"key": npy["key"].numpy().astype(np.uint32), "pos": npy["pos"]},
            "has_gauss": npy["has_gauss"],
            "gauss": npy["gauss"],
        }
    )
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))


def _plain(value):
    return [_plain(v) for v in value] if isinstance(value, tuple) else value


def save_state(run_dir: Path, state: dict[str, Any]) -> Path:
    """Write the run's state (atomically: the previous state stays until the new one is complete)."""
    if not isinstance(state.get("done"), list) or "rng" not in state:
        raise ValueError("save_state: a state holds the phases done and the random streams")
    payload = {"format": FORMAT, "version": FORMAT_VERSION, **state}
    return atomic_write(Path(run_dir) / STATE, lambda tmp: torch.save(payload, tmp))


def load_state(run_dir: Path) -> dict[str, Any] | None:
    """The saved state of the run in ``run_dir``, or ``None`` when there is none.

    Raises:
        ResumeError: the file is damaged, of another format or of a newer version.
    """
    path = Path(run_dir) / STATE
    if not path.is_file():
        return None
    try:
        with warnings.catch_warnings():
            # torch's note on a pickle protocol it may not read: the error below says what is wrong, if anything.
            warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
            payload = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError, AttributeError, IndexError) as err:
        message = load_error_message(path, err, what="training state", writer="save_state")
        hint = "" if message.startswith(f"{path}: refused") else " Start the run again with overwrite=true."
        raise ResumeError(message + hint) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ResumeError(f"{path}: not an rssm_mpc training state")
    if payload.get("version", 0) > FORMAT_VERSION:
        raise ResumeError(
            f"{path}: training-state version {payload['version']} is newer than this rssm_mpc reads "
            f"({FORMAT_VERSION}); upgrade rssm_mpc"
        )
    if payload.get("version", 0) < FORMAT_VERSION:
        raise ResumeError(
            f"{path}: a training state of version {payload.get('version')}, written by an older rssm_mpc, which "
            f"this one (version {FORMAT_VERSION}) cannot continue; start a new run, or on the saved data with "
            f"collect.load_from={Path(run_dir) / 'data'}"
        )
    return payload


#: Settings added since runs were first saved, with the value that leaves a run as it was: a run saved before one
#: existed continues when the setting has that value now.
ADDED_SETTINGS = {"env.from_pixels": False, "env.image_size": 64, "model.image_shape": None, "model.cnn_depth": 32,
                  "constraint.tighten": None, "constraint.confidence": 0.9}  # fmt: skip


def config_differences(saved: dict, current: dict, prefix: str = "", allowed: Sequence[str] = ()) -> list[str]:
    """Settings (dotted names) whose values differ between two resolved configs, :data:`FREE_SETTINGS` and the
    ``allowed`` dotted names aside (and a setting of :data:`ADDED_SETTINGS` the run predates, at its value)."""
    out = []
    for key in sorted(set(saved) | set(current)):
        name = f"{prefix}{key}"
        if (not prefix and key in FREE_SETTINGS) or name in allowed:
            continue
        if key not in saved and name in ADDED_SETTINGS and current.get(key) == ADDED_SETTINGS[name]:
            continue
        a, b = saved.get(key, "<unset>"), current.get(key, "<unset>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_differences(a, b, prefix=f"{name}.", allowed=allowed)
        elif a != b:
            out.append(f"{name}: {a!r} in the run, {b!r} now")
    return out


def changed_settings(saved: dict, current: dict, names: Sequence[str]) -> dict[str, list]:
    """``{name: [in the run, now]}`` for the dotted ``names`` whose values differ."""

    def value(cfg, name):
        for part in name.split("."):
            cfg = cfg.get(part, "<unset>") if isinstance(cfg, dict) else "<unset>"
        return cfg

    return {n: [value(saved, n), value(current, n)] for n in names if value(saved, n) != value(current, n)}
