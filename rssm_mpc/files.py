"""Writing files so that they appear complete or not at all, and checking files against what was recorded.

Every file the package writes goes through :func:`atomic_write` (one file) or
:func:`atomic_dir` (a folder, such as a dataset): the content is written to a
temporary name in the same directory, flushed to disk, and renamed into place.
A crash or a kill at any moment leaves either the previous state or the new
one, never a partial file, and never a file a rerun would mistake for a
finished one.

:func:`write_json` writes plain data; non-finite floats are written as the
strings ``"NaN"``, ``"Infinity"`` and ``"-Infinity"`` (JSON has no such
numbers, and ``null`` would read as missing data). :func:`file_manifest` and
:func:`verify_manifest` record and check the size and SHA-256 of every file of
a folder.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator

import torch


def _fsync_dir(path: Path) -> None:
    """Flush a directory's entries (the rename) to disk, where the platform allows it."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: str | Path, write: Callable[[Path], Any]) -> Path:
    """Call ``write(tmp_path)`` on a temporary file beside ``path``, flush it to disk, then rename it to ``path``.

    A crash or a kill leaves either the old file or the new one, never a partial one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return path


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """A temporary folder beside ``path`` to fill; renamed to ``path`` when the block ends without an error.

    ``path`` must not exist. On an error (or a kill) the temporary folder is
    removed (or left under a hidden ``.<name>.*.tmp`` name that nothing reads).
    """
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path} exists; refusing to overwrite it")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        for file in tmp.rglob("*"):
            if file.is_file():
                with open(file, "rb") as f:
                    os.fsync(f.fileno())
        os.rename(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _fsync_dir(path.parent)


def json_ready(value: Any) -> Any:
    """Plain JSON data: tensors as lists, tuples as lists, non-finite floats as ``"NaN"`` / ``"Infinity"``."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, torch.Tensor):
        return json_ready(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return "NaN" if math.isnan(value) else ("Infinity" if value > 0 else "-Infinity")
    if isinstance(value, Path):
        return str(value)
    return value


def write_json(path: str | Path, payload: Any, overwrite: bool = False) -> Path:
    """Write ``payload`` as indented JSON, atomically; an existing file is refused unless ``overwrite``."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; refusing to overwrite it")
    text = json.dumps(json_ready(payload), indent=2, allow_nan=False, default=str)
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def sha256(path: str | Path, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def file_manifest(folder: str | Path) -> dict[str, dict[str, Any]]:
    """``{relative path: {"bytes": size, "sha256": digest}}`` of every file under ``folder``."""
    folder = Path(folder)
    return {
        file.relative_to(folder).as_posix(): {"bytes": file.stat().st_size, "sha256": sha256(file)}
        for file in sorted(folder.rglob("*"))
        if file.is_file()
    }


def verify_manifest(folder: str | Path, manifest: dict[str, dict[str, Any]]) -> list[str]:
    """The problems of ``folder`` against a :func:`file_manifest`: each missing, resized or changed file, named.

    Files the manifest does not list are not problems. Returns an empty list when everything matches.
    """
    folder = Path(folder)
    problems = []
    for name, expected in manifest.items():
        file = folder / name
        if not file.is_file():
            problems.append(f"{name} is missing")
            continue
        size = file.stat().st_size
        if size != expected["bytes"]:
            problems.append(f"{name} has {size} bytes, {expected['bytes']} were saved")
        elif sha256(file) != expected["sha256"]:
            problems.append(f"{name} has the saved size but other content (checksum mismatch)")
    return problems
