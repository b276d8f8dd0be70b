"""A training run's resumable state: what it has done, and everything needed to go on exactly where it stopped.

``scripts/train.py`` writes ``training_state.pt`` into its run directory at the
start, after each saved dataset, every ``train.checkpoint_every`` epochs, after
training and after the terminal value. It holds the phase reached, the
world model's weights and optimiser, the epoch, the round of planner-collected
data, the history so far, the wall times and the random number generators'
states (torch, CUDA, numpy, Python), so a resumed run draws the same numbers
as an uninterrupted one. It is plain data (loaded with
``torch.load(weights_only=True)``) and written atomically; it is removed when
the run completes (``results.json`` then marks the run as done).

``resume=<run dir>`` (or ``resume=auto``: the run's own directory, if it holds
a state) continues from it; :func:`config_differences` refuses a resume whose
settings differ from the interrupted run's, apart from :data:`FREE_SETTINGS`.
"""

from __future__ import annotations

import pickle
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rssm_mpc.files import atomic_write

STATE = "training_state.pt"
FORMAT = "rssm_mpc.training_state"
FORMAT_VERSION = 1
#: Phases in the order a run reaches them.
PHASES = ("start", "data", "world_model", "round_data", "trained", "value")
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
    if state.get("phase") not in PHASES:
        raise ValueError(f"unknown phase {state.get('phase')!r}; expected one of {PHASES}")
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
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError) as err:
        raise ResumeError(
            f"{path}: damaged or not a training state ({str(err).splitlines()[0][:200]}); "
            "start the run again with overwrite=true"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ResumeError(f"{path}: not an rssm_mpc training state")
    if payload.get("version", 0) > FORMAT_VERSION:
        raise ResumeError(
            f"{path}: training-state version {payload['version']} is newer than this rssm_mpc reads "
            f"({FORMAT_VERSION}); upgrade rssm_mpc"
        )
    return payload


def config_differences(saved: dict, current: dict, prefix: str = "") -> list[str]:
    """Settings (dotted names) whose values differ between two resolved configs, :data:`FREE_SETTINGS` aside."""
    out = []
    for key in sorted(set(saved) | set(current)):
        name = f"{prefix}{key}"
        if not prefix and key in FREE_SETTINGS:
            continue
        a, b = saved.get(key, "<unset>"), current.get(key, "<unset>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_differences(a, b, prefix=f"{name}.")
        elif a != b:
            out.append(f"{name}: {a!r} in the run, {b!r} now")
    return out


def describe(state: dict[str, Any], epochs_total: int) -> str:
    """Where a saved run stopped, in words."""
    phase = state["phase"]
    if phase == "start":
        return "before its data was collected"
    if phase == "data":
        return f"after saving its {' and '.join(state.get('splits', []))} data"
    if phase in ("world_model", "round_data"):
        rounds = f", planner round {state['round']}" if state.get("round") else ""
        return f"after epoch {state['epoch']} of {epochs_total}{rounds}"
    if phase == "trained":
        return "after training the world model (checkpoint.pt saved)"
    return "after learning the terminal value (value.pt saved)"
