"""A run directory belongs to one run: a live holder refuses a second one, a killed holder's lock is stale."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rssm_mpc.jobs.lock import LOCK_FILE, RunDirBusy, RunLock, StaleRunLock

LOCK_MODULE = Path(__file__).resolve().parents[1] / "rssm_mpc" / "jobs" / "lock.py"
# The holder loads lock.py on its own (no package import), so it holds the lock within a fraction of a second.
HOLDER = """
import importlib.util, sys, time
spec = importlib.util.spec_from_file_location("lock", sys.argv[1])
lock = importlib.util.module_from_spec(spec)
spec.loader.exec_module(lock)
lock.RunLock(sys.argv[2], command="holder --sleeps").acquire()
print("held", flush=True)
time.sleep(120)
"""


@pytest.fixture
def holder(tmp_path):
    """A live process holding ``tmp_path / "run"``; killed at the end of the test whatever happens."""
    run_dir = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(LOCK_MODULE), str(run_dir)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "held"
        yield proc, run_dir
    finally:
        proc.kill()
        proc.wait(timeout=30)


def test_a_second_run_is_refused_while_the_holder_lives_and_the_message_names_it(holder):
    proc, run_dir = holder
    for take_stale in (False, True):  # a live holder is never taken over, not even by a resume
        with pytest.raises(RunDirBusy) as err:
            RunLock(run_dir).acquire(take_stale=take_stale)
        message = str(err.value)
        assert not isinstance(err.value, StaleRunLock)
        assert f"process {proc.pid} on {socket.gethostname()}" in message
        assert str(run_dir) in message and "holder --sleeps" in message and "started 20" in message
    assert json.loads((run_dir / LOCK_FILE).read_text())["pid"] == proc.pid


@pytest.mark.parametrize("reaped", [True, False], ids=["reaped", "zombie"])
def test_a_killed_holder_leaves_a_stale_lock_that_only_a_take_over_takes(holder, capsys, reaped):
    proc, run_dir = holder
    proc.send_signal(signal.SIGKILL)
    if reaped:
        proc.wait(timeout=30)
    else:  # killed but not yet waited for by its parent: a zombie, which os.kill(pid, 0) still finds
        stat, deadline = Path(f"/proc/{proc.pid}/stat"), time.monotonic() + 30
        while stat.is_file() and stat.read_text().split()[2] != "Z" and time.monotonic() < deadline:
            time.sleep(0.01)
    assert (run_dir / LOCK_FILE).is_file()  # SIGKILL leaves the file behind
    with pytest.raises(StaleRunLock) as err:
        RunLock(run_dir).acquire(take_stale=False)
    message = str(err.value)
    assert "stale" in message and f"process {proc.pid}" in message and f"resume={run_dir} takes it over" in message

    lock = RunLock(run_dir).acquire(take_stale=True)
    assert "took over the stale lock" in capsys.readouterr().out
    assert lock.held and json.loads((run_dir / LOCK_FILE).read_text())["pid"] == os.getpid()
    lock.release()
    assert not (run_dir / LOCK_FILE).exists()


def test_release_leaves_a_lock_that_is_not_ours(tmp_path):
    run_dir = tmp_path / "run"
    ours = RunLock(run_dir).acquire()
    RunLock(run_dir).release()  # never acquired: not its lock
    assert ours.held
    # Another run took the directory over meanwhile: its lock stays.
    record = json.loads((run_dir / LOCK_FILE).read_text())
    (run_dir / LOCK_FILE).write_text(json.dumps({**record, "token": "another run's"}))
    ours.release()
    assert json.loads((run_dir / LOCK_FILE).read_text())["token"] == "another run's"


def test_the_context_manager_releases_on_an_error_and_a_second_object_in_this_process_is_refused(tmp_path):
    run_dir = tmp_path / "run"
    with pytest.raises(RuntimeError, match="boom"):
        with RunLock(run_dir) as lock:
            assert lock.held
            with pytest.raises(RunDirBusy, match=f"process {os.getpid()} "):
                RunLock(run_dir).acquire()
            raise RuntimeError("boom")
    assert not (run_dir / LOCK_FILE).exists()


def test_a_reused_pid_is_stale_and_a_lock_of_another_host_is_never_taken(tmp_path):
    run_dir = tmp_path / "run"
    lock = RunLock(run_dir).acquire()
    record = json.loads((run_dir / LOCK_FILE).read_text())
    lock.release()
    if record["proc_start"] is None:
        pytest.skip("no /proc here: a reused pid cannot be told from its first process")
    # This process's pid with another start time: the pid of a run that ended, now reused.
    (run_dir / LOCK_FILE).write_text(json.dumps({**record, "proc_start": record["proc_start"] - 1, "token": "old"}))
    with pytest.raises(StaleRunLock):
        RunLock(run_dir).acquire()
    (run_dir / LOCK_FILE).write_text(json.dumps({**record, "host": "elsewhere.example", "token": "far"}))
    with pytest.raises(RunDirBusy, match="on elsewhere.example.*cannot be checked from") as err:
        RunLock(run_dir).acquire(take_stale=True)
    assert not isinstance(err.value, StaleRunLock)
    assert json.loads((run_dir / LOCK_FILE).read_text())["token"] == "far"
