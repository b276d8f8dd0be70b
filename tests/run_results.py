"""What two runs' results.json must share to count as the same run (shared by the kill-and-resume tests)."""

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
