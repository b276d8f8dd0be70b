"""Run directories: every file a job reads from or writes into one, in one module.

A training run's directory holds ``checkpoint.pt``, ``value.pt``, ``results.json``,
``data/<split>`` (datasets with provenance) and its figures; the other jobs write
``eval_results.json``, ``diagnosis.json``, ``cell.json``, ``lab.*`` or
``stability.*``. Nothing a user saved is replaced: :func:`write_json` refuses an
existing file, and the jobs check their outputs before they start.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from rssm_mpc.data import make_env, package_versions
from rssm_mpc.files import (
    sha256,
    write_json,  # noqa: F401  (the jobs write their JSON through this module)
)
from rssm_mpc.jobs.build import env_kwargs
from rssm_mpc.models import (
    CheckpointError,
    LatentActorCritic,
    LatentDynamicsModel,
    MemberActorCritics,
    load_checkpoint,
)

CHECKPOINT = "checkpoint.pt"
VALUE = "value.pt"
RESULTS = "results.json"
FAILURE = "failure.json"
#: An image model's open-loop prediction figure (true frames over the model's, k steps ahead).
OPEN_LOOP_FIGURE = "open_loop_prediction.png"
#: What a training run writes under fixed names (``overwrite=true`` moves an earlier run's aside).
#: Not ``run.lock`` (:mod:`rssm_mpc.jobs.lock`): the lock belongs to whoever holds the directory, not to the
#: run that wrote the files. A job takes the lock first (refused while another run holds it, taking over a
#: stale one) and only then moves the earlier files aside, leaving its own lock in place; moving the lock
#: with them would free the directory for a second run while this one works in it.
RUN_FILES = (
    CHECKPOINT,
    RESULTS,
    VALUE,
    "data",
    FAILURE,
    "training_state.pt",
    "training_curves.png",
    "compound_error.png",
    OPEN_LOOP_FIGURE,
    "returns.png",
    "episodes",
)


def git_revision(path: Path | None = None) -> dict[str, Any] | None:
    """The git commit of the checkout holding the package (and whether it has uncommitted changes), if any."""
    here = Path(path or Path(__file__).resolve().parent)
    try:
        commit = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10
        )
        if commit.returncode != 0:
            return None
        status = subprocess.run(
            ["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=10,
        )  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit.stdout.strip(), "uncommitted_changes": bool(status.stdout.strip())}


#: CPU features that change how fast (and, for bfloat16, how) torch computes: recorded when present.
SPEED_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")


def _cpu_model_and_flags() -> tuple[str, list[str]]:
    """The CPU's model name and which of :data:`SPEED_FLAGS` it has (``/proc/cpuinfo``, else what the OS says)."""
    model, flags = None, set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key in ("model name", "Model", "cpu model") and model is None:
                model = value.strip()
            elif key in ("flags", "Features") and not flags:
                flags = set(value.split())
    except OSError:
        pass
    if not model and sys.platform == "darwin":
        try:
            model = subprocess.run(
                ["sysctl", "-n", "machdep.cpu.brand_string"], capture_output=True, text=True, timeout=5
            ).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            model = None
    if not model:
        try:
            out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=5).stdout
            model = next((ln.split(":", 1)[1].strip() for ln in out.splitlines() if ln.startswith("Model name")), None)
        except (OSError, subprocess.SubprocessError):
            model = None
    # platform.processor() is often just the architecture (x86_64): the last resort, with the machine type.
    return model or platform.processor() or platform.machine(), [f for f in SPEED_FLAGS if f in flags]


def _torch_build() -> dict[str, Any]:
    """The torch build that computed the run: version, CUDA, oneDNN, the BLAS and the CPU kernels it uses."""
    shown = torch.__config__.show()
    blas = re.search(r"BLAS_INFO=([^,\s]+)", shown)
    capability = re.search(r"CPU capability usage: *(\S+)", shown)
    return {
        "version": torch.__version__,
        "cuda": torch.version.cuda,
        "mkldnn": torch.backends.mkldnn.is_available(),
        "blas": blas.group(1) if blas else None,
        "cpu_capability": capability.group(1) if capability else None,
    }


def reproducibility(cfg: DictConfig) -> dict[str, Any]:
    """What a results file records to reproduce it (the resolved config is stored beside it).

    The seed, the command, package versions, the git commit, and what the numbers depend on beyond them:
    the CPU (its model name and the speed-relevant features it has: :data:`SPEED_FLAGS`), the threads
    (torch's intra- and inter-op threads, the cores the machine has and this process may use) and the
    torch build (version, CUDA, oneDNN, BLAS, the CPU kernels torch picked).
    """
    cpu, flags = _cpu_model_and_flags()
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on every platform
        usable = os.cpu_count()
    return {
        "seed": cfg.seed,
        "command": [Path(sys.argv[0]).name, *sys.argv[1:]],
        "versions": package_versions(),
        "git": git_revision(),
        "torch_threads": torch.get_num_threads(),
        "torch_interop_threads": torch.get_num_interop_threads(),
        "cpu_count": os.cpu_count(),
        "cpus_usable": usable,
        "cpu": cpu,
        "cpu_flags": flags,
        "torch_build": _torch_build(),
        "deterministic_on": "the CPU with the same number of threads (see the README's reliability section)",
    }


def run_name(cfg: DictConfig, model_name: str, job_number: int | None = None) -> str:
    """cleanrl-style ``env__model__seed__time``, plus ``__job<n>`` for a sweep's cells
    (which start in the same second)."""
    return f"{cfg.env.name}__{model_name}__{cfg.seed}__{_dt.datetime.now():%Y%m%d-%H%M%S}" + job_suffix(job_number)


def job_suffix(job_number: int | None) -> str:
    """``__job<n>`` for a sweep's cell, nothing for a single run."""
    return "" if job_number is None else f"__job{job_number}"


def refuse_existing(run_dir: Path, names: tuple[str, ...], hint: str = "choose another hydra.run.dir") -> None:
    """Raise before any work if ``run_dir`` already holds one of ``names``."""
    for name in names:
        if (Path(run_dir) / name).exists():
            raise FileExistsError(f"{run_dir} already holds {name}; {hint}")


def resolve_checkpoints(checkpoint: str, value_checkpoint: str | None) -> tuple[Path, Path | None]:
    """``checkpoint`` may be the file or its run directory; ``value_checkpoint="auto"`` finds ``value.pt`` beside it."""
    path = Path(checkpoint).expanduser()
    if path.is_dir():
        path = path / CHECKPOINT
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint={checkpoint!r}: no checkpoint file at {path}")
    if value_checkpoint == "auto":
        value = path.with_name(VALUE)
        return path, value if value.is_file() else None
    if value_checkpoint is None:
        return path, None
    value = Path(value_checkpoint).expanduser()
    if not value.is_file():
        raise FileNotFoundError(f"value_checkpoint={value_checkpoint!r}: no file at {value}")
    return path, value


def recommended_horizon_of_run(run_dir: Path) -> int:
    """The recommended horizon a training run's diagnostic wrote to its ``results.json``."""
    path = Path(run_dir) / RESULTS
    profile = json.loads(path.read_text()).get("error_profile") if path.is_file() else None
    if not profile:
        raise ValueError(f"planner.horizon=auto needs the run's diagnostic, and {path} has none; set a number")
    return int(profile["recommended_max_horizon"])


def data_of_run(run_dir: Path, split: str = "heldout") -> Path:
    """A training run's ``split`` folder (``train`` or ``heldout``): saved in the run, or in the dataset it
    was trained from (``collect.load_from``, named by its ``results.json``, or while the run has no results
    yet by its composed ``.hydra/config.yaml``)."""
    if split not in ("train", "heldout"):
        raise ValueError(f"data_of_run: split must be train or heldout, got {split!r}")
    own = Path(run_dir) / "data" / split
    if own.is_dir():
        return own
    results = Path(run_dir) / RESULTS
    source = json.loads(results.read_text()).get("data", {}).get("loaded_from") if results.is_file() else None
    composed = Path(run_dir) / ".hydra" / "config.yaml"
    if source is None and composed.is_file():  # a run still going (or stopped) names its dataset in its config
        source = OmegaConf.load(composed).get("collect", {}).get("load_from")
    if source is None:
        raise FileNotFoundError(
            f"data=auto: {run_dir} has no data/{split} and names no dataset it loaded; give data=<folder>"
        )
    return Path(source).expanduser() / split


def heldout_data_of_run(run_dir: Path) -> Path:
    """A training run's held-out episodes: saved in the run, or in the dataset it was trained from."""
    return data_of_run(run_dir, "heldout")


def profile_and_floor(source: str) -> tuple[dict, float | None]:
    """A compound-error profile (and the random policy's mean return, if known)
    from a run directory or a diagnosis.json."""
    path = Path(source)
    if path.is_file():
        payload = json.loads(path.read_text())
    elif (path / RESULTS).is_file():
        payload = json.loads((path / RESULTS).read_text())
    else:
        raise FileNotFoundError(f"{source}: neither a diagnosis.json nor a run directory with results.json")
    profile = payload.get("error_profile")
    if not profile:
        raise ValueError(f"{source} holds no compound-error profile (a known-dynamics run has none)")
    randoms = payload.get("random_returns")
    if randoms is None and payload.get("checkpoint"):
        # A diagnosis of a saved run: the random baseline is in that run's results.
        beside = Path(payload["checkpoint"]).parent / RESULTS
        randoms = json.loads(beside.read_text()).get("random_returns") if beside.is_file() else None
    return profile, (sum(randoms) / len(randoms) if randoms else None)


def saved_profile(run_dir: Path, source: str = "auto") -> tuple[dict | None, Path]:
    """The compound-error profile a run saved (``source="auto"``: its ``results.json``), and the file read."""
    path = Path(run_dir) / RESULTS if source == "auto" else Path(source).expanduser()
    profile = json.loads(path.read_text()).get("error_profile") if path.is_file() else None
    return profile, path


@dataclass
class TrainedRun:
    """What a planning job loads from a training run: the model, its env, the terminal value."""

    model: LatentDynamicsModel
    metadata: dict
    env_cfg: DictConfig
    action_spec: Any
    actor_critic: LatentActorCritic | MemberActorCritics | None
    checkpoint: Path
    value_checkpoint: Path | None

    def value_module(self):
        return None if self.actor_critic is None else self.actor_critic.value_module()

    def policy_module(self):
        """The terminal value's actor, sampling (a planner's policy prior); ``None`` without a value file."""
        return None if self.actor_critic is None else self.actor_critic.policy_module(deterministic=False)


def planner_of_run(metadata: dict) -> str | None:
    """The name of the planner config a training run planned with (from its checkpoint's metadata), if known."""
    return (metadata.get("config") or {}).get("planner", {}).get("name")


def check_value_is_of(value_meta: dict, value_checkpoint: Path, checkpoint: Path) -> None:
    """Refuse a terminal value learned on another model than ``checkpoint``'s (``value.pt`` records the SHA-256
    of the checkpoint it was learned on; a value file of an older version, without it, is checked by its sizes
    only)."""
    learned_on = (value_meta or {}).get("model_checkpoint") or {}
    if learned_on.get("sha256") and learned_on["sha256"] != sha256(checkpoint):
        raise CheckpointError(
            f"value_checkpoint={value_checkpoint}: learned on another model than {checkpoint} (its model "
            f"checkpoint's SHA-256 is {learned_on['sha256'][:12]}..., this one's {sha256(checkpoint)[:12]}...): it "
            "would plan with a value of other latent states; give the value.pt saved beside this checkpoint, or "
            "value_checkpoint=null to plan without a terminal value"
        )


def load_trained_run(checkpoint: Path, value_checkpoint: Path | None, device: torch.device | str = "cpu") -> TrainedRun:
    """Load a checkpoint, the action spec of the env it was trained on and (if given) its terminal value."""
    model, meta = load_checkpoint(checkpoint, device)
    env_cfg = OmegaConf.create(meta["env"])
    env = make_env(env_cfg.id, **env_kwargs(env_cfg))
    action_spec = env.action_spec.clone()
    env.close()
    actor_critic, value_meta = load_checkpoint(value_checkpoint, device) if value_checkpoint else (None, {})
    if actor_critic is not None:
        check_value_is_of(value_meta, value_checkpoint, checkpoint)
        if not isinstance(actor_critic, (LatentActorCritic, MemberActorCritics)):
            raise CheckpointError(
                f"value_checkpoint={value_checkpoint}: holds a {type(actor_critic).__name__}, not a terminal value "
                "(LatentActorCritic, MemberActorCritics); give the run's value.pt"
            )
        sizes = (getattr(model, "det_size", None), getattr(model, "stoch_size", None))
        if (actor_critic.det_size, actor_critic.stoch_size) != sizes:
            raise CheckpointError(
                f"value_checkpoint={value_checkpoint}: learned on latent states of sizes "
                f"{actor_critic.det_size}+{actor_critic.stoch_size}, but {checkpoint} has {sizes[0]}+{sizes[1]}: "
                "it belongs to another model; give the value.pt saved beside this checkpoint"
            )
        if isinstance(actor_critic, MemberActorCritics):
            members = model.members()
            own = (len(actor_critic.members_list), actor_critic.member_det, actor_critic.member_stoch)
            if own != (len(members), getattr(members[0], "det_size", None), getattr(members[0], "stoch_size", None)):
                raise CheckpointError(
                    f"value_checkpoint={value_checkpoint}: one actor-critic per member of {own[0]} members of sizes "
                    f"{own[1]}+{own[2]}, but {checkpoint} has {len(members)} members: it belongs to another model; "
                    "give the value.pt saved beside this checkpoint"
                )
        if actor_critic.action_dim != int(action_spec.shape.numel()):
            raise CheckpointError(
                f"value_checkpoint={value_checkpoint}: its actor has {actor_critic.action_dim} action dimensions, "
                f"{env_cfg.id} has {int(action_spec.shape.numel())}"
            )
    return TrainedRun(model, meta, env_cfg, action_spec, actor_critic, Path(checkpoint), value_checkpoint)
