"""A run as a list of phases on one runner.

A phase (collect, fit, planner-collected rounds, calibrate and checkpoint, diagnose, value,
evaluate) is an object with a ``name``, a ``run(step)`` that does its work and returns its outputs
as plain data, and a ``restore(outputs)`` that puts those outputs back when a resumed run skips
the phase. The :class:`Runner` alone saves the resumable state (:mod:`rssm_mpc.jobs.resume`),
restores the random streams, keeps the wall times and writes the failure record, so a phase holds
only its own work. A phase that is long saves its progress mid-way with :meth:`PhaseStep.save`
and, when the run resumes there, continues from :attr:`PhaseStep.partial` after calling
:meth:`PhaseStep.resume_random_streams` at the point where it saved them.

Why random streams need care: a resumed run must draw exactly what the uninterrupted one drew.
A phase's end is saved with the streams as they were then, and they are restored before the next
phase starts (before its set-up draws anything); a mid-phase save is restored by the phase itself,
after its set-up (whose draws, such as a network's initial weights, the saved weights replace).
"""

from __future__ import annotations

import copy
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, Sequence

from rssm_mpc.files import write_json
from rssm_mpc.jobs.resume import STATE, load_state, rng_state, save_state, set_rng_state
from rssm_mpc.jobs.rundir import FAILURE


class Phase(Protocol):
    """One part of a run. ``remedies``: the settings a resume may change after this phase diverged, each with the
    value to try (``{"train.lr": "<lower>", "train.nonfinite": "skip"}``)."""

    name: str
    remedies: dict[str, str]

    def run(self, step: PhaseStep) -> dict[str, Any]:
        """Do the phase's work (continuing from ``step.partial`` when resumed mid-way); return its outputs."""

    def restore(self, outputs: dict[str, Any]) -> None:
        """A resumed run got past this phase: take its saved outputs back."""


@dataclass
class PhaseStep:
    """What the runner gives the phase it runs."""

    runner: Runner
    phase: str
    #: What the phase saved mid-way before the run stopped (``None``: the phase starts from its beginning).
    partial: dict[str, Any] | None = None

    def save(self, point: int, **progress) -> None:
        """Save the phase's progress: ``point`` counts its steps (epochs, updates, episode batches, ...)."""
        self.runner.save_partial(self.phase, point, progress)

    def resume_random_streams(self) -> None:
        """Restore the random streams saved with :attr:`partial` (once; nothing when the phase started afresh)."""
        if self.partial is not None:
            self.runner.restore_random_streams()


@dataclass
class Runner:
    """Runs phases in order, saving the state after each and skipping those a resumed run had finished.

    Args:
        run_dir: where the state and the failure record are written.
        config: the resolved settings (stored with every state: a resume compares them).
        name: the run's name (kept across resumes).
        state: the stopped run's state (``None``: a new run).
    """

    run_dir: Path
    config: dict
    name: str
    state: dict | None = None
    walls: dict[str, float] = field(init=False)
    last_saved: str | None = field(init=False)

    def __post_init__(self):
        self.resumed = self.state is not None
        self.state = dict(self.state or {"done": [], "outputs": {}, "partial": None})
        self.walls = dict(self.state.get("walls", {}))
        self._rng_pending = self.resumed and bool(self.state["done"] or self.state["partial"])
        self.last_saved = describe_point(self.state) if self.resumed else None
        self._phase_start: float | None = None
        self._phase: Phase | None = None

    def start(self) -> None:
        """A new run saves its start (a resume of it then starts from the seed, as this run did)."""
        if not self.resumed:
            self._write(None)

    def run(self, phases: Sequence[Phase]) -> None:
        for phase in phases:
            if phase.name in self.state["done"]:
                phase.restore(self.state["outputs"][phase.name])
                continue
            partial = self.state["partial"]
            partial = partial["progress"] if partial is not None and partial["phase"] == phase.name else None
            if partial is None and self._rng_pending:
                self.restore_random_streams()  # the saved run stopped at this phase's start
            self._phase, self._phase_start = phase, time.perf_counter()
            outputs = phase.run(PhaseStep(self, phase.name, partial))
            # Resumed at the phase's last saved step, it drew nothing since: the streams are those saved there.
            self.restore_random_streams()
            self._add_wall(phase.name)
            self.state["done"] = [*self.state["done"], phase.name]
            self.state["outputs"] = {**self.state["outputs"], phase.name: copy.deepcopy(outputs)}
            self.state["partial"] = None
            self._write(phase.name)
            self._phase = None

    def save_partial(self, phase: str, point: int, progress: dict) -> None:
        self._add_wall(phase)
        self._phase_start = time.perf_counter()
        # A copy: what a phase saves (weights, optimiser moments) goes on changing after the save.
        self.state["partial"] = {"phase": phase, "point": int(point), "progress": copy.deepcopy(progress)}
        self._write(phase)

    def restore_random_streams(self) -> None:
        if self._rng_pending:
            self._rng_pending = False
            set_rng_state(self.state["rng"])

    def _add_wall(self, phase: str) -> None:
        if self._phase_start is not None:
            key = f"{phase}_s"
            self.walls[key] = self.walls.get(key, 0.0) + time.perf_counter() - self._phase_start
            self._phase_start = None

    def _write(self, phase: str | None) -> None:
        self._rng_pending = False  # from here on the streams are this process's own
        self.state.update(config=self.config, run_name=self.name, rng=rng_state(), walls=dict(self.walls))
        save_state(self.run_dir, self.state)
        self.last_saved = describe_point(self.state)

    def failed(self, err: BaseException) -> BaseException:
        """Record what stopped the run (``failure.json``) and return the error to raise: a divergence says
        what can be done about it."""
        phase = self._phase
        remedies = dict(getattr(phase, "remedies", {})) if isinstance(err, FloatingPointError) else {}
        if remedies:
            try:  # the last good state as saved (not the diverged one in memory), marked as diverged
                saved = load_state(self.run_dir)
                if saved is not None:
                    save_state(self.run_dir, {**saved, "diverged": {"phase": phase.name, "remedies": list(remedies)}})
            except (OSError, ValueError):
                pass
        advice = divergence_advice(self.run_dir, self.last_saved, remedies) if remedies else None
        interrupted = isinstance(err, KeyboardInterrupt)
        record = {
            "error": type(err).__name__,
            "message": str(err) or ("interrupted" if interrupted else ""),
            "phase": None if phase is None else phase.name,
            "last_saved_state": self.last_saved,
            "traceback": traceback.format_exception(err)[-6:],
            "hint": advice or (f"continue with resume={self.run_dir}" if self.last_saved else "start again"),
        }
        try:
            write_json(self.run_dir / FAILURE, record, overwrite=True)
        except OSError:
            pass
        return FloatingPointError(f"{err}. {advice}") if advice else err

    def finish(self) -> None:
        """The run is complete (its results are written): its state and an earlier failure record go."""
        (self.run_dir / STATE).unlink(missing_ok=True)
        (self.run_dir / FAILURE).unlink(missing_ok=True)


def describe_point(state: dict) -> str:
    """Where a saved state stands, in words."""
    partial = state.get("partial")
    if partial is not None:
        return f"in its {partial['phase']} phase, at step {partial['point']}"
    done = state.get("done") or []
    return f"after its {done[-1]} phase" if done else "at its start"


def divergence_advice(run_dir: Path, last_saved: str | None, remedies: dict[str, str]) -> str:
    """What can be done after a divergence: resume from the last good state with one of ``remedies`` changed
    (a resume accepts those after a divergence), or start afresh on the saved data."""
    tries = [f"{name}={value}" for name, value in remedies.items()]
    text = (
        f"The last good state ({last_saved}) is in {run_dir}: continue from it with other settings, e.g. "
        f"resume={run_dir} {tries[0]}" + (f" (or {', '.join(tries[1:])})" if tries[1:] else "")
        + f"; after a divergence a resume accepts a new {', '.join(remedies)}"
    )
    if (Path(run_dir) / "data" / "train").is_dir():
        text += f", or start a new run on the saved data with collect.load_from={Path(run_dir) / 'data'}"
    return text
