import ctypes.util
import logging
import os
import runpy
import subprocess
import sys
import traceback
import warnings
from pathlib import Path

import pytest
import torch

warnings.filterwarnings("ignore", category=UserWarning, module="torchrl")
# dm_control picks its renderer when first imported: the headless one where the machine has libEGL, so the pixel
# tests can render whichever DeepMind Control test imports it first (without libEGL they are skipped).
HAS_EGL = ctypes.util.find_library("EGL") is not None
if HAS_EGL:
    os.environ.setdefault("MUJOCO_GL", "egl")
# absl (under dm_control) calls logging.basicConfig() on any message while the root logger has no handler, binding
# a handler to the sys.stderr of that moment: under pytest a test's captured stream, closed after that test, which
# breaks every later log record (and pytest's own output). A handler on the root logger keeps basicConfig a no-op.
logging.getLogger().addHandler(logging.NullHandler())

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


@pytest.fixture(autouse=True)
def _seed_and_threads():
    torch.manual_seed(0)
    torch.set_num_threads(1)
    yield


@pytest.fixture(autouse=True, scope="session")
def _configuring_logging_closes_only_log_files():
    """Hydra run in this process (``run_script`` below, test_sweep's in-process sweeps) configures each job's logging
    with ``logging.config.dictConfig``, which closes every handler made so far (``logging.shutdown``). Some close
    the stream they write to: absl's, made when dm_control is imported (at collection: the stream is then one of
    pytest's capture), and closing that one ends the session ("lost sys.stderr"). Here it flushes them all and
    closes only the log files."""
    shutdown = logging.shutdown

    def close_log_files(handlerList=logging._handlerList):
        for ref in reversed(handlerList[:]):
            handler = ref()
            try:
                if handler is not None:
                    handler.flush()
                    if isinstance(handler, logging.FileHandler):
                        handler.close()
            except (OSError, ValueError):
                pass

    logging.shutdown = close_log_files
    yield
    logging.shutdown = shutdown


@pytest.fixture(scope="session")
def pendulum_episodes():
    """Five random Pendulum episodes (1000 frames), collected once per test session."""
    from rssm_mpc.data import collect_episodes, make_env

    torch.manual_seed(0)
    return collect_episodes(make_env("Pendulum-v1", seed=0), 5, frames_per_batch=500)


@pytest.fixture
def run_script(monkeypatch, capsys):
    """``run_script("evaluate.py", *overrides)``: ``scripts/<name>`` run in this process as its command line runs it
    (``sys.argv``, Hydra's ``main``), without a new interpreter's start-up. Returns a ``CompletedProcess``: what the
    script printed and its exit status (Hydra prints a job's error to stderr and exits with 1)."""
    from hydra.core.global_hydra import GlobalHydra

    def run(script, *overrides, check=True):
        argv = [script, *overrides]
        monkeypatch.setattr(sys, "argv", argv)
        monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
        before = capsys.readouterr()  # what the test printed before: not this run's, given back below
        root = logging.getLogger()
        handlers, level = root.handlers[:], root.level
        code = 0
        try:
            runpy.run_path(str(SCRIPTS / script), run_name="__main__")
        except SystemExit as stop:
            code = stop.code if isinstance(stop.code, int) else 0 if stop.code is None else 1
        except Exception:  # Hydra re-raises under a debugger: report it as the command line would
            traceback.print_exc()
            code = 1
        finally:
            GlobalHydra.instance().clear()
            # Hydra configured logging for the job (handlers on this capture's streams and the job's log file).
            for handler in root.handlers:
                if handler not in handlers:
                    handler.close()
            root.handlers[:] = handlers
            root.setLevel(level)
        out = capsys.readouterr()
        sys.stdout.write(before.out + out.out)  # all of it in the test's captured output, as a subprocess's is not
        sys.stderr.write(before.err + out.err)
        proc = subprocess.CompletedProcess(argv, code, out.out, out.err)
        if check and code != 0:
            raise AssertionError(f"{script} {' '.join(overrides)} exited with {code}:\n{out.err[-3000:]}")
        return proc

    return run
