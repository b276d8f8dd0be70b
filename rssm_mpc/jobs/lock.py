"""A run directory belongs to one run at a time: ``<run dir>/run.lock``.

:class:`RunLock` creates ``run.lock`` when a job starts and removes it when the job
ends. The file holds who holds the directory: the process id, the host, when it
started and its command. A second job that asks for the directory is refused
(:class:`RunDirBusy`) with the holder's description, so two processes never train
into, resume or overwrite the same directory at once.

A process killed with SIGKILL (or a machine that lost power) cannot remove its
lock; the next job finds it *stale*: its process is gone (``os.kill(pid, 0)``),
is a zombie, or the pid now belongs to another process (its start time in
``/proc/<pid>/stat`` differs from the recorded one), or the machine has booted
since. Only a job told it may (``take_stale=True``, what ``resume=<dir>`` means)
takes a stale lock over; otherwise :class:`StaleRunLock` names it. A lock taken
on another host cannot be checked from here and is never taken over.

The file appears complete or not at all: it is written under a temporary name
and hard-linked into place, which fails if a lock is already there (where the
file system has no hard links, ``O_CREAT | O_EXCL`` creates it). Take-overs are
serialised by an advisory ``flock`` on the directory, so two resumers of the same
stopped run cannot both take it.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import shlex
import socket
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any, Iterator

try:  # POSIX only; without it take-overs are not serialised (locks themselves still are)
    import fcntl
except ImportError:  # pragma: no cover
    fcntl = None  # type: ignore[assignment]

LOCK_FILE = "run.lock"
#: A lock file that cannot be read is taken to be one being written for this long, then to be debris.
UNREADABLE_GRACE_S = 10.0


class RunDirBusy(FileExistsError):
    """The run directory is held by another run; the message names the holder and the directory."""


class StaleRunLock(RunDirBusy):
    """The run directory holds the lock of a run that no longer runs, and this job may not take it over."""


def _boot_id() -> str | None:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return None


def _proc_stat(pid: int) -> tuple[str, int] | None:
    """``(state, start time in clock ticks since boot)`` of a process, from ``/proc/<pid>/stat``, if readable."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    # The command name (field 2) may hold spaces and parentheses: the fields after it follow the last ")".
    fields = text.rsplit(")", 1)[-1].split()
    try:
        return fields[0], int(fields[19])
    except (IndexError, ValueError):
        return None


def _describe(holder: dict[str, Any]) -> str:
    return (
        f"process {holder.get('pid', '?')} on {holder.get('host', '?')}, started {holder.get('started', '?')}: "
        f"{holder.get('command', '?')}"
    )


def holder_state(holder: dict[str, Any]) -> str:
    """Whether the process named by a lock still runs: ``"live"``, ``"stale"`` or ``"elsewhere"``
    (another host, which cannot be checked from here)."""
    if holder.get("host") != socket.gethostname():
        return "elsewhere"
    boot = _boot_id()
    if holder.get("boot_id") and boot and holder["boot_id"] != boot:
        return "stale"  # the machine has restarted since: no process of before survives
    try:
        pid = int(holder["pid"])
    except (KeyError, TypeError, ValueError):
        return "stale"
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return "stale"
    except PermissionError:
        pass  # a process of another user: it exists
    stat = _proc_stat(pid)
    if stat is not None:
        state, start = stat
        if state == "Z":
            return "stale"  # killed, not yet reaped by its parent: it runs nothing
        if holder.get("proc_start") is not None and start != holder["proc_start"]:
            return "stale"  # the pid was reused by a later process
    return "live"


class RunLock:
    """The lock of one run directory; use as a context manager, or :meth:`acquire` then :meth:`release`.

    Args:
        run_dir: the directory to hold (created if missing).
        take_stale: whether :meth:`acquire` (the context manager) takes over a stale lock.
        command: what the lock records as the holder's command (default: this process's ``sys.argv``).
        take_over_hint: how the stale-lock refusal says to take it over (default: ``resume=<run dir>``).

    Example:
        >>> import tempfile
        >>> with RunLock(tempfile.mkdtemp()) as lock:
        ...     lock.held
        True
    """

    def __init__(
        self,
        run_dir: str | Path,
        take_stale: bool = False,
        command: str | None = None,
        take_over_hint: str | None = None,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_FILE
        self.take_stale = take_stale
        self.command = command if command is not None else shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]])
        self.take_over_hint = take_over_hint or f"resume={self.run_dir} takes it over"
        self._token: str | None = None
        self._pid: int | None = None

    @property
    def held(self) -> bool:
        """Whether this process holds the lock through this object (and the file still says so)."""
        holder = self.holder()
        return self._is_ours(holder)

    def holder(self) -> dict[str, Any] | None:
        """What the lock file says (pid, host, started, command, ...), ``None`` without one or if unreadable."""
        try:
            holder = json.loads(self.path.read_text())
        except (OSError, ValueError):
            return None
        return holder if isinstance(holder, dict) else None

    def acquire(self, take_stale: bool | None = None) -> RunLock:
        """Hold the directory, or raise.

        Args:
            take_stale: take over the lock of a run that no longer runs (default: the constructor's).

        Raises:
            RunDirBusy: another live run holds the directory, or one on another host (which cannot be checked).
            StaleRunLock: a stopped run's lock is there and ``take_stale`` is false.
        """
        take_stale = self.take_stale if take_stale is None else take_stale
        if self._is_ours(self.holder()):
            return self
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if self._create():
            return self
        holder = self.holder()
        stale = self._check_holder(holder)
        if not take_stale:
            raise StaleRunLock(
                f"{self.run_dir} holds a stale lock, of a run that no longer runs ({stale}); {self.take_over_hint}"
            )
        with self._takeover_guard():
            if self.holder() != holder:  # another job took it (or freed it) meanwhile: start over
                return self.acquire(take_stale=take_stale)
            self.path.unlink(missing_ok=True)
            if not self._create():
                raise RunDirBusy(f"{self.run_dir} was taken by another run while this one took over its stale lock")
        print(f"{self.run_dir}: took over the stale lock of a run that no longer runs ({stale})")
        return self

    def check(self, take_stale: bool | None = None) -> None:
        """Raise what :meth:`acquire` would raise, without writing anything: a job checks the directory this way
        before its other refusals, so that a refused command leaves the directory as it found it.

        Raises:
            RunDirBusy: another live run holds the directory, or one on another host.
            StaleRunLock: a stopped run's lock is there and ``take_stale`` is false.
        """
        take_stale = self.take_stale if take_stale is None else take_stale
        if not self.path.exists() or self._is_ours(self.holder()):
            return
        stale = self._check_holder(self.holder())
        if not take_stale:
            raise StaleRunLock(
                f"{self.run_dir} holds a stale lock, of a run that no longer runs ({stale}); {self.take_over_hint}"
            )

    def release(self) -> None:
        """Remove the lock file, only if it is still this object's (a lock taken over by another run stays)."""
        if self._is_ours(self.holder()):
            self.path.unlink(missing_ok=True)
        self._token = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()

    def _is_ours(self, holder: dict[str, Any] | None) -> bool:
        # A forked child shares the object but not the lock: only the acquiring process releases it.
        return (
            self._token is not None and holder is not None and holder.get("token") == self._token
            and os.getpid() == self._pid
        )  # fmt: skip

    def _check_holder(self, holder: dict[str, Any] | None) -> str:
        """The stale holder's description; raise :class:`RunDirBusy` for one that runs or cannot be checked."""
        if holder is None:
            age = _age(self.path)
            if age is not None and age < UNREADABLE_GRACE_S:
                raise RunDirBusy(f"{self.run_dir} is being locked by another run right now ({self.path} is new)")
            return f"an unreadable {LOCK_FILE}"
        state = holder_state(holder)
        if state == "live":
            raise RunDirBusy(
                f"{self.run_dir} is in use by another run: {_describe(holder)}. Wait for it to end or stop it, "
                "or give this run another directory"
            )
        if state == "elsewhere":
            raise RunDirBusy(
                f"{self.run_dir} is locked by a run on another host ({_describe(holder)}); whether it still runs "
                f"cannot be checked from {socket.gethostname()}. Once it has stopped, delete {self.path} by hand"
            )
        return _describe(holder)

    def _record(self) -> dict[str, Any]:
        stat = _proc_stat(os.getpid())
        return {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
            "command": self.command,
            "proc_start": None if stat is None else stat[1],
            "boot_id": _boot_id(),
            "token": uuid.uuid4().hex,
        }

    def _create(self) -> bool:
        """Create the lock file holding a fresh record; ``False`` if one is already there."""
        record = self._record()
        fd, tmp = tempfile.mkstemp(prefix=f".{LOCK_FILE}.", suffix=".tmp", dir=self.run_dir)
        try:
            with os.fdopen(fd, "w") as f:
                json.dump(record, f, indent=1)
                f.flush()
                os.fsync(f.fileno())
            try:
                os.link(tmp, self.path)  # atomic, complete, and refused if a lock is there
            except FileExistsError:
                return False
            except OSError:  # no hard links here: exclusive create, then write
                if not _create_exclusive(self.path, record):
                    return False
        finally:
            Path(tmp).unlink(missing_ok=True)
        self._token, self._pid = record["token"], record["pid"]
        return True

    @contextlib.contextmanager
    def _takeover_guard(self) -> Iterator[None]:
        if fcntl is None:
            yield
            return
        fd = os.open(self.run_dir, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # closing releases the flock


def _create_exclusive(path: Path, record: dict[str, Any]) -> bool:
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as f:
        json.dump(record, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    return True


def _age(path: Path) -> float | None:
    try:
        return time.time() - path.stat().st_mtime
    except OSError:
        return None
