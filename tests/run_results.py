"""What two runs' results.json must share to count as the same run, and killing a run in its online loop (shared
by the kill-and-resume tests)."""

import signal
import subprocess
import time

#: Keys that measure time or name the moment of a run: everything else must be equal.
MOMENT_KEYS = frozenset({"wall_times", "wall_s", "run_name", "resumed", "reproduce", "epoch_time_s", "elapsed_s",
                         "seconds_per_step", "saved_at", "resume", "changed_on_resume"})  # fmt: skip


def comparable(results):
    """results.json without what measures time or names the moment of the run."""
    if isinstance(results, dict):
        return {k: comparable(v) for k, v in results.items() if k not in MOMENT_KEYS}
    if isinstance(results, list):
        return [comparable(v) for v in results]
    return results


def kill_in_online_loop(command, run_dir, cwd, timeout=1800):
    """Start ``command`` (a training run in ``run_dir``) and SIGKILL it once it has saved its first online
    iteration; returns the iteration it was killed after (``None``: it ended first, or ``timeout`` passed)."""
    import torch

    proc = subprocess.Popen(command, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline, killed = time.monotonic() + timeout, None
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            try:
                partial = torch.load(run_dir / "training_state.pt", weights_only=True).get("partial")
            except (OSError, RuntimeError, EOFError):
                partial = None
            if partial and partial["phase"] == "online" and partial["point"] >= 1:
                proc.send_signal(signal.SIGKILL)
                killed = partial["point"]
                break
            time.sleep(0.002)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    return killed
