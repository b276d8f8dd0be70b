"""Faults a user meets, each tried as a user would: kills, damaged files, divergence, late errors, sweeps.

Every subprocess here has a safety timeout far above a correct run's time on a loaded
machine; no assertion depends on how long anything takes.
"""

import json
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from run_results import comparable

from rssm_mpc.data import DatasetError, load_dataset, save_dataset
from rssm_mpc.files import json_ready, write_json

ROOT = Path(__file__).resolve().parents[1]
SAFETY_TIMEOUT = 1800
#: A small run that reaches every phase: data, world model, a planner-collected round, value, evaluation.
#: Its episodes are cut to 50 steps (Pendulum's own limit: 200): the same phases and save points, in a quarter of
#: the planning time, which is most of a run's.
SMALL = [
    "preset=debug",
    "env.max_episode_steps=50",
    "logger.backend=csv",
    "train.epochs=4",
    "train.checkpoint_every=1",
    "collect.planner_rounds=1",
    "collect.planner_epochs=2",
    "collect.planner_episodes=1",
    "diagnose.interval=3",
    "value.updates=100",
    "eval.batch_episodes=1",
    "threads=1",
]
PHASES = ("collect", "fit", "planner_rounds", "checkpoint", "diagnose", "value", "evaluate")
#: The states a run saves, in order: (phases done, the phase in progress, its step).
SAVE_POINTS = (
    [(0, None, 0), (0, "collect", 1), (0, "collect", 2), (1, None, 0)]
    + [(1, "fit", e) for e in range(1, 5)]
    + [(2, None, 0)] + [(2, "planner_rounds", p) for p in (1, 2, 3)]
    + [(3, None, 0), (4, None, 0), (5, None, 0), (5, "value", 50), (5, "value", 100), (6, None, 0)]
    + [(6, "evaluate", 1), (7, None, 0)]
)


def train(*overrides, check=True):
    return subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "train.py"), *overrides],
        cwd=ROOT, capture_output=True, text=True, timeout=SAFETY_TIMEOUT, check=check,
    )  # fmt: skip


def saved_point(run_dir):
    try:
        state = torch.load(run_dir / "training_state.pt", weights_only=True)
    except (OSError, RuntimeError, EOFError):
        return None
    partial = state.get("partial")
    return len(state["done"]), partial and partial["phase"], partial["point"] if partial else 0


def state_stamp(folder):
    """What tells one saved state file from the next (each is written anew and renamed into place), or ``None``."""
    try:
        stat = os.stat(folder / "training_state.pt")
    except (OSError, TypeError):  # none yet, or no folder yet
        return None
    return stat.st_ino, stat.st_mtime_ns, stat.st_size


def kill_at(run_dir, target, *overrides, watch=None):
    """Start a run and SIGKILL it as soon as it has saved ``target`` (or any later point); returns the point.

    Each new state file is read with the run held (SIGSTOP, then SIGCONT unless it is killed): reading one takes
    longer than the run takes past its last point, after which it deletes the file. Between two new files nothing
    is read, so the watcher takes next to no CPU from the run.

    ``watch``: a function giving the directory to watch (a sweep's cell), instead of ``run_dir``."""
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "scripts" / "train.py"), *overrides, f"hydra.run.dir={run_dir}"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    watch = watch or (lambda: run_dir)
    order = {point: i for i, point in enumerate(SAVE_POINTS)}
    deadline = time.monotonic() + SAFETY_TIMEOUT
    seen = None
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            folder = watch()
            stamp = state_stamp(folder)
            if stamp is not None and stamp != seen:
                proc.send_signal(signal.SIGSTOP)
                point = saved_point(folder)
                if point is not None and order.get(point, -1) >= order[target]:
                    proc.send_signal(signal.SIGKILL)
                    break
                if point is not None:
                    seen = stamp
                proc.send_signal(signal.SIGCONT)
            time.sleep(0.002)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    folder = watch()
    return None if folder is None else saved_point(folder)


def weights(path):
    return torch.load(path, weights_only=True)["state_dict"]


SAME_COMMAND_TWICE = "test_two_runs_of_the_same_command_give_the_same_results"


@pytest.fixture(scope="module")
def second_run(request, tmp_path_factory):
    """The run of the same command that the uninterrupted one is compared with, started (where that comparison is
    among the tests to run) just before it: two single-threaded jobs at once, one per core of a two-core machine.
    Its own process and directory; ``(process, run directory, log file)``, or ``None``."""
    if not any(getattr(item, "originalname", None) == SAME_COMMAND_TWICE for item in request.session.items):
        yield None
        return
    folder = tmp_path_factory.mktemp("second")
    with open(folder / "output.txt", "w") as log:
        proc = subprocess.Popen(
            [sys.executable, str(ROOT / "scripts" / "train.py"), *SMALL, f"hydra.run.dir={folder / 'run'}"],
            cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        try:
            yield proc, folder / "run", folder / "output.txt"
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, second_run):
    run_dir = tmp_path_factory.mktemp("uninterrupted")
    train(*SMALL, f"hydra.run.dir={run_dir}")
    return run_dir


def test_two_runs_of_the_same_command_give_the_same_results(uninterrupted, second_run):
    proc, other, output = second_run
    assert proc.wait(timeout=SAFETY_TIMEOUT) == 0, output.read_text()[-3000:]
    a = json.loads((uninterrupted / "results.json").read_text())
    b = json.loads((other / "results.json").read_text())
    assert comparable(a) == comparable(b)
    wa, wb = weights(uninterrupted / "checkpoint.pt"), weights(other / "checkpoint.pt")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    # What reproducing it takes is recorded.
    reproduce = a["reproduce"]
    assert reproduce["seed"] == 0 and reproduce["versions"]["torch"] and "command" in reproduce
    assert set(reproduce["git"] or {}) <= {"commit", "uncommitted_changes"}
    assert a["config"]["train"]["epochs"] == 4 and not (uninterrupted / "training_state.pt").exists()


def test_a_run_killed_at_a_random_point_and_resumed_matches_the_uninterrupted_run(uninterrupted, tmp_path):
    # Two random save points per test run (printed, so a failure can be replayed), and always one mid-epoch.
    rng = random.Random(int(os.environ.get("RSSM_MPC_KILL_SEED", time.time_ns())))
    targets = rng.sample(SAVE_POINTS, 2)
    print("kill points:", targets)
    for i, target in enumerate(targets):
        run_dir = tmp_path / f"run{i}"
        killed = kill_at(run_dir, target, *SMALL)
        assert killed is not None, f"the run saved no state before {target}"
        assert not (run_dir / "results.json").exists() or killed == SAVE_POINTS[-1]
        proc = train(*SMALL, f"hydra.run.dir={tmp_path / f'log{i}'}", f"resume={run_dir}")
        assert "resuming" in proc.stdout or "finished run" in proc.stdout
        a = json.loads((uninterrupted / "results.json").read_text())
        b = json.loads((run_dir / "results.json").read_text())
        assert comparable(a) == comparable(b), f"killed at {killed}"
        wa, wb = weights(uninterrupted / "checkpoint.pt"), weights(run_dir / "checkpoint.pt")
        assert all(torch.equal(wa[k], wb[k]) for k in wa), f"killed at {killed}"
        assert not (run_dir / "training_state.pt").exists() and not (run_dir / "failure.json").exists()


@pytest.mark.parametrize("target", [(5, "value", 50), (6, "evaluate", 1)], ids=["value", "evaluation"])
def test_a_run_killed_inside_its_value_or_evaluation_phase_resumes_there(uninterrupted, tmp_path, target):
    run_dir = tmp_path / "run"
    killed = kill_at(run_dir, target, *SMALL)
    assert killed == target, f"killed at {killed}, not inside the phase"
    proc = train(*SMALL, f"hydra.run.dir={tmp_path / 'log'}", f"resume={run_dir}")
    assert f"stopped in its {target[1]} phase, at step {target[2]}" in proc.stdout
    a = json.loads((uninterrupted / "results.json").read_text())
    b = json.loads((run_dir / "results.json").read_text())
    assert comparable(a) == comparable(b)
    wa, wb = weights(uninterrupted / "value.pt"), weights(run_dir / "value.pt")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def tree_bytes(folder):
    """Every file below ``folder`` (hidden ones included) with its bytes."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(Path(folder).rglob("*")) if p.is_file()}


def test_a_refused_resume_leaves_the_run_directory_byte_identical_and_a_partial_run_is_never_overwritten(
    uninterrupted, tmp_path, run_script
):
    # One killed run serves both: the refused resume leaves it byte-identical, so what follows (a fresh run into
    # it refused, then overwrite=true) starts from the killed run as if the refusal had not happened. The commands
    # refused (and the no-op one) run in this process (conftest's run_script), the others each in their own.
    run_dir = tmp_path / "run"
    kill_at(run_dir, (1, "fit", 2), *SMALL)
    before = tree_bytes(run_dir)
    assert ".hydra/config.yaml" in before and "run.lock" in before  # the killed run's record and stale lock
    changed = run_script("train.py", *SMALL, "train.lr=1e-3", f"hydra.run.dir={tmp_path / 'log'}", f"resume={run_dir}",
                         check=False)  # fmt: skip
    assert changed.returncode != 0 and "train.lr: 0.0003 in the run, 0.001 now" in changed.stderr
    assert tree_bytes(run_dir) == before
    again = run_script("train.py", *SMALL, f"hydra.run.dir={run_dir}", check=False)
    assert again.returncode != 0 and "already holds a partial run (stopped in its fit phase" in again.stderr
    assert f"resume={run_dir}" in again.stderr
    # overwrite=true starts afresh and keeps the earlier files aside.
    train(*SMALL, f"hydra.run.dir={run_dir}", "overwrite=true")
    aside = [p for p in run_dir.iterdir() if p.name.startswith("replaced_")]
    assert len(aside) == 1 and (aside[0] / "training_state.pt").is_file() and (aside[0] / "data").is_dir()
    assert (run_dir / "results.json").is_file()
    # resume=auto in a finished run's directory does nothing: a no-op command writes nothing into it either.
    # (In the uninterrupted run's: the one above has its train.log aside, in replaced_*/, with the files it replaced.)
    finished = tree_bytes(uninterrupted)
    done = run_script("train.py", *SMALL, f"hydra.run.dir={uninterrupted}", "resume=auto")
    assert "holds a finished run" in done.stdout
    assert tree_bytes(uninterrupted) == finished


def test_a_second_run_into_a_live_run_directory_is_refused_and_touches_nothing(tmp_path, run_script):
    run_dir = tmp_path / "run"
    endless = [*SMALL, "train.epochs=1000000"]  # still training while the others are refused
    first = subprocess.Popen(
        [sys.executable, str(ROOT / "scripts" / "train.py"), *endless, f"hydra.run.dir={run_dir}"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + SAFETY_TIMEOUT
        while saved_point(run_dir) is None and time.monotonic() < deadline and first.poll() is None:
            time.sleep(0.01)
        for extra in ([], ["overwrite=true"], [f"resume={run_dir}"]):
            where = tmp_path / "log" if extra and extra[0].startswith("resume") else run_dir
            # The second run in this test's own process (another process than the first run's, as any second
            # run is), which spares the start-up of a fresh interpreter for each refused command.
            second = run_script("train.py", *endless, f"hydra.run.dir={where}", *extra, check=False)
            assert second.returncode != 0 and f"is in use by another run: process {first.pid}" in second.stderr
            assert first.poll() is None
        lock = json.loads((run_dir / "run.lock").read_text())
        assert lock["pid"] == first.pid
    finally:
        first.kill()
        first.wait()
    # Nothing of the refused runs is in the directory: no earlier files moved aside, no failure record,
    # and the record of the settings is the first run's.
    assert not [p for p in run_dir.iterdir() if p.name.startswith("replaced_")]
    assert not (run_dir / "failure.json").exists()
    assert "overwrite=true" not in (run_dir / ".hydra" / "overrides.yaml").read_text()
    # The killed first run resumes as any stopped run does (taking its stale lock over).
    state = torch.load(run_dir / "training_state.pt", weights_only=True)
    assert state["done"] == ["collect"] or state["partial"] is not None


def test_a_diverging_run_names_the_last_good_state_and_its_advice_followed_literally_works(uninterrupted, tmp_path):
    run_dir = tmp_path / "run"
    proc = train(*SMALL, "train.lr=1e20", f"hydra.run.dir={run_dir}", check=False)
    assert proc.returncode != 0
    assert "FloatingPointError: training diverged in epoch 1" in proc.stderr and "total_loss" in proc.stderr
    assert "The last good state (after its collect phase) is in" in proc.stderr
    failure = json.loads((run_dir / "failure.json").read_text())
    assert failure["error"] == "FloatingPointError" and failure["last_saved_state"] == "after its collect phase"
    assert not (run_dir / "checkpoint.pt").exists() and not (run_dir / "results.json").exists()
    # The advice, as printed: resume with a lower learning rate (accepted as a change after a divergence) ...
    advice = re.search(r"e\.g\. (resume=\S+) (train\.lr)=<lower>", proc.stderr)
    assert advice and advice.group(1) == f"resume={run_dir}"
    resumed = train(*SMALL, advice.group(1), "train.lr=3e-4", f"hydra.run.dir={tmp_path / 'log'}")
    assert "train.lr=0.0003 (was 1e+20)" in resumed.stdout
    a = json.loads((uninterrupted / "results.json").read_text())
    b = json.loads((run_dir / "results.json").read_text())
    assert b["changed_on_resume"] == [{"train.lr": [1e20, 3e-4]}]
    assert comparable(a) == comparable(b) and not (run_dir / "failure.json").exists()
    # ... or start afresh on the saved data.
    fresh = re.search(r"(collect\.load_from=\S+)", proc.stderr).group(1)
    train(*SMALL, fresh, "train.lr=3e-4", f"hydra.run.dir={tmp_path / 'fresh'}")
    assert (tmp_path / "fresh" / "results.json").is_file()


@pytest.mark.parametrize(
    "overrides, message, collected",
    [
        (["train.seq_len=100"], r"train.seq_len=100 is longer than the longest collected training episode", ["train"]),
        (["diagnose.max_horizon=60"], r"diagnose.warmup \+ diagnose.max_horizon \+ 1 = 63 steps", ["heldout", "train"]),
    ],
)
def test_settings_that_depend_on_the_data_fail_right_after_collecting_it(tmp_path, run_script, overrides, message,
                                                                        collected):  # fmt: skip
    # CartPole's random episodes last about 10-40 steps; its time limit (500) allows both settings.
    proc = run_script("train.py", "preset=debug", "env=cartpole", "logger.backend=none", "threads=1", *overrides,
                      f"hydra.run.dir={tmp_path}", check=False)  # fmt: skip
    assert proc.returncode != 0 and re.search(message, proc.stderr)
    assert sorted(p.name for p in (tmp_path / "data").iterdir()) == collected
    assert not (tmp_path / "checkpoint.pt").exists() and not list(tmp_path.rglob("train/*.csv"))


def test_a_sweep_runs_past_a_failing_cell_and_a_rerun_finishes_the_missing_cells(tmp_path):
    sweep_dir = tmp_path / "sweep"
    common = ["-m", "preset=debug", "logger.backend=none", "threads=1", "env.max_episode_steps=50"]
    cells = [*common, f"hydra.sweep.dir={sweep_dir}"]
    proc = train(*cells, "train.lr=1e20,3e-4", check=False)
    assert proc.returncode != 0  # Hydra reports the failed cell after running all of them
    failed, ok = sorted(sweep_dir.glob("*_*"), key=lambda p: p.name)
    assert (failed / "failure.json").is_file() and not (failed / "results.json").exists()
    assert (ok / "results.json").is_file()
    # A sweep interrupted in its second cell, then run again with resume=auto: the first cell is skipped, the
    # second continues where it stopped.
    second = tmp_path / "second"
    cell = lambda number: next(iter(second.glob(f"{number}_*")), None)  # noqa: E731
    killed = kill_at(tmp_path / "unused", (1, "fit", 1), *common, "seed=0,1", f"hydra.sweep.dir={second}",
                     watch=lambda: cell(1))  # fmt: skip
    assert killed is not None and (cell(0) / "results.json").is_file() and not (cell(1) / "results.json").exists()
    rerun = train(*common, f"hydra.sweep.dir={second}", "seed=0,1", "resume=auto")
    assert "holds a finished run" in rerun.stdout and "resuming" in rerun.stdout
    assert (cell(1) / "results.json").is_file() and sorted(p.name for p in second.glob("*_*")) == [
        cell(0).name,
        cell(1).name,
    ]


# ---------------------------------------------------------------------------------------------- datasets, files


def small_dataset(tmp_path, pendulum_episodes):
    return save_dataset(pendulum_episodes, tmp_path / "data", {"env_id": "Pendulum-v1"})


def file_bytes(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_dataset_records_its_files_and_loading_it_changes_no_byte(tmp_path, pendulum_episodes):
    folder = small_dataset(tmp_path, pendulum_episodes)
    provenance = json.loads((folder / "provenance.json").read_text())
    assert provenance["files"]["observation.memmap"]["bytes"] == pendulum_episodes.shape[0] * 3 * 4
    assert len(provenance["files"]["observation.memmap"]["sha256"]) == 64
    before = file_bytes(folder)
    data, _ = load_dataset(folder)
    data["observation"].add_(1.0)  # the loaded data is a copy in memory
    assert file_bytes(folder) == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary folder left


@pytest.mark.parametrize("damage", ["truncated", "random bytes", "broken meta.json", "no provenance", "bad provenance"])
def test_a_damaged_dataset_is_refused_naming_the_file_and_left_as_it_was(tmp_path, pendulum_episodes, damage):
    folder = small_dataset(tmp_path, pendulum_episodes)
    target = folder / "data" / "observation.memmap"
    if damage == "truncated":
        target.write_bytes(target.read_bytes()[:1000])
        message = "observation.memmap has 1000 bytes, 12000 were saved"
    elif damage == "random bytes":
        target.write_bytes(os.urandom(target.stat().st_size))
        message = "observation.memmap has the saved size but other content"
    elif damage == "broken meta.json":
        (folder / "data" / "meta.json").write_text("{not json")
        message = "meta.json has .* bytes, .* were saved"
    elif damage == "no provenance":
        (folder / "provenance.json").unlink()
        message = "no provenance.json, so neither its env nor its files can be checked"
    else:
        (folder / "provenance.json").write_text("{")
        message = "provenance.json is damaged"
    before = file_bytes(folder)
    with pytest.raises(DatasetError, match=message) as err:
        load_dataset(folder)
    assert str(folder) in str(err.value)
    assert file_bytes(folder) == before


def test_a_truncated_dataset_of_the_previous_format_is_refused_and_not_grown(tmp_path, pendulum_episodes):
    folder = small_dataset(tmp_path, pendulum_episodes)
    info = json.loads((folder / "provenance.json").read_text())
    del info["files"]  # saved before manifests were recorded
    (folder / "provenance.json").write_text(json.dumps(info))
    target = folder / "data" / "observation.memmap"
    target.write_bytes(target.read_bytes()[:1000])
    with pytest.raises(DatasetError, match="observation.memmap"):
        load_dataset(folder)
    assert target.stat().st_size == 1000


def test_a_dataset_folder_appears_complete_or_not_at_all(tmp_path, pendulum_episodes, monkeypatch):
    from tensordict import TensorDict

    def broken(self, prefix, *args, **kwargs):
        Path(prefix).mkdir(parents=True)
        (Path(prefix) / "observation.memmap").write_bytes(b"partial")
        raise KeyboardInterrupt  # killed in the middle of the write

    monkeypatch.setattr(TensorDict, "memmap", broken)
    with pytest.raises(KeyboardInterrupt):
        save_dataset(pendulum_episodes, tmp_path / "data", {"env_id": "Pendulum-v1"})
    assert list(tmp_path.iterdir()) == []


def test_a_kill_during_a_state_write_leaves_the_previous_state_usable(tmp_path):
    """SIGKILL in the middle of writing the training state: the earlier state loads, the partial file is hidden."""
    from rssm_mpc.jobs.resume import load_state, save_state

    save_state(tmp_path, {"done": ["collect"], "rng": None, "epoch": 3})
    script = (
        "import os, signal, torch\n"
        "from rssm_mpc.jobs.resume import save_state\n"
        "def dying(obj, f, *a, **k):\n"
        "    open(f, 'wb').write(b'partial'); os.kill(os.getpid(), signal.SIGKILL)\n"
        "torch.save = dying\n"
        f"save_state({str(tmp_path)!r}, {{'done': ['collect'], 'rng': None, 'epoch': 4}})\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], cwd=ROOT, timeout=SAFETY_TIMEOUT)
    assert proc.returncode == -signal.SIGKILL
    assert load_state(tmp_path)["epoch"] == 3
    assert [p.name for p in tmp_path.iterdir() if not p.name.startswith(".")] == ["training_state.pt"]


def test_non_finite_numbers_are_written_as_named_strings_never_as_null(tmp_path):
    payload = {"nan": float("nan"), "inf": float("inf"), "ninf": -float("inf"), "t": torch.tensor([1.0, float("nan")])}
    assert json_ready(payload) == {"nan": "NaN", "inf": "Infinity", "ninf": "-Infinity", "t": [1.0, "NaN"]}
    path = write_json(tmp_path / "r.json", payload)
    assert json.loads(path.read_text())["nan"] == "NaN"
    with pytest.raises(FileExistsError):
        write_json(path, {})


def test_skipping_non_finite_updates_counts_them():
    from rssm_mpc import RSSM, ELBOLoss, make_sequence_buffer, train_world_model
    from rssm_mpc.data import collect_episodes, make_env

    data = collect_episodes(make_env("Pendulum-v1", seed=0), 2, frames_per_batch=400)
    model = RSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
    buffer = make_sequence_buffer(data, batch_size=2, seq_len=8)
    loss = ELBOLoss(model)
    calls = {"n": 0}
    forward = loss.forward

    def sometimes_nan(batch):
        out = forward(batch)
        calls["n"] += 1
        if calls["n"] % 2 == 0:
            out.set("loss_obs", out.get("loss_obs") * float("nan"))
        return out

    loss.forward = sometimes_nan
    history = train_world_model(loss, buffer, epochs=2, updates=4, progress=False, skip_nonfinite=True)
    assert [r["skipped_updates"] for r in history] == [2, 2]
    assert all(torch.isfinite(p).all() for p in model.parameters())
    with pytest.raises(FloatingPointError, match="training diverged in epoch 1: .*obs_loss"):
        train_world_model(loss, buffer, epochs=1, updates=4, progress=False)


def test_a_value_file_of_another_model_is_refused_naming_both_files(tmp_path):
    from rssm_mpc import RSSM, LatentActorCritic, save_checkpoint
    from rssm_mpc.jobs.rundir import load_trained_run
    from rssm_mpc.models import CheckpointError

    model = RSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
    ckpt = save_checkpoint(
        tmp_path / "checkpoint.pt", model, metadata={"env": {"name": "pendulum", "id": "Pendulum-v1"}}
    )
    other = LatentActorCritic(16, 6, torch.tensor([-2.0]), torch.tensor([2.0]), hidden_size=8)
    value = save_checkpoint(tmp_path / "value.pt", other)
    with pytest.raises(CheckpointError, match=r"learned on latent states of sizes 16\+6, but .* has 8\+6"):
        load_trained_run(ckpt, value)
    with pytest.raises(CheckpointError, match="holds a RSSM, not a terminal value"):
        load_trained_run(ckpt, ckpt)
    # One actor-critic per member: the same joint sizes from other members are refused too.
    from rssm_mpc import MemberActorCritics, RSSMEnsemble

    sizes = dict(num_categoricals=2, num_classes=3, hidden_size=8)
    ensemble = RSSMEnsemble(3, 1, members=2, det_size=8, **sizes)
    env = {"env": {"name": "pendulum", "id": "Pendulum-v1"}}
    ckpt = save_checkpoint(tmp_path / "ensemble.pt", ensemble, metadata=env)
    own = MemberActorCritics(2, 8, 6, [-2.0], [2.0], hidden_size=8)
    assert load_trained_run(ckpt, save_checkpoint(tmp_path / "own.pt", own)).actor_critic.det_size == 16
    wrong = MemberActorCritics(1, 16, 12, [-2.0], [2.0], hidden_size=8)  # 16+12 as the ensemble, one member
    with pytest.raises(CheckpointError, match=r"per member of 1 members of sizes 16\+12, but .* has 2"):
        load_trained_run(ckpt, save_checkpoint(tmp_path / "wrong.pt", wrong))
    # Of the same sizes but learned on another model: value.pt records the checkpoint it was learned on.
    from rssm_mpc.jobs.phases import value_metadata

    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    first = save_checkpoint(tmp_path / "a" / "checkpoint.pt", RSSM(3, 1, det_size=8, num_categoricals=2,
                                                                   num_classes=3, hidden_size=8), metadata=env)
    second = save_checkpoint(tmp_path / "b" / "checkpoint.pt", RSSM(3, 1, det_size=8, num_categoricals=2,
                                                                    num_classes=3, hidden_size=8), metadata=env)
    value = LatentActorCritic(8, 6, torch.tensor([-2.0]), torch.tensor([2.0]), hidden_size=8)
    of_first = save_checkpoint(tmp_path / "a" / "value.pt", value, metadata=value_metadata(0.99, first))
    assert load_trained_run(first, of_first).actor_critic is not None
    with pytest.raises(CheckpointError, match=rf"value_checkpoint={of_first}: learned on another model than {second}"):
        load_trained_run(second, of_first)


def test_planning_with_a_nan_model_gives_finite_actions_and_reports_the_fallbacks(uninterrupted, tmp_path, run_script):
    from rssm_mpc import load_checkpoint, save_checkpoint

    model, meta = load_checkpoint(uninterrupted / "checkpoint.pt")
    with torch.no_grad():
        for p in model.parameters():
            p.fill_(float("nan"))  # what corrupted data does to a model
    save_checkpoint(tmp_path / "nan" / "checkpoint.pt", model, metadata=meta)
    proc = run_script("evaluate.py", f"checkpoint={tmp_path / 'nan'}", "eval.episodes=2", "planner.horizon=3",
                      "planner.num_candidates=16", "logger.backend=none", "progress=false", "threads=1",
                      f"hydra.run.dir={tmp_path / 'eval'}")  # fmt: skip
    results = json.loads((tmp_path / "eval" / "eval_results.json").read_text())
    assert meta["env"]["max_episode_steps"] == 50  # SMALL's episodes
    assert results["planner_fallbacks"] == 2 * 50  # every step of both episodes
    assert "WARNING: the planner fell back to its previous plan in 100 planning calls" in proc.stdout
    assert all(isinstance(r, float) for r in results["planned_returns"])


def test_a_diverging_actor_critic_stops_naming_the_update_and_the_terms():
    from rssm_mpc import RSSM, LatentActorCritic, train_actor_critic

    model = RSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
    with torch.no_grad():
        model.reward_net[-1].bias.fill_(float("nan"))
    actor_critic = LatentActorCritic(8, 6, torch.tensor([-2.0]), torch.tensor([2.0]), hidden_size=8)
    h = torch.zeros(4, 8)
    with pytest.raises(FloatingPointError, match=r"actor-critic training diverged by update 2: .*imagined_return"):
        train_actor_critic(model, actor_critic, h, model.prior(h).sample.detach(), updates=2, horizon=3, batch_size=4,
                           log_every=2, progress=False)  # fmt: skip


def test_a_dataset_of_another_env_is_refused_before_training(uninterrupted, tmp_path, run_script):
    proc = run_script("train.py", "preset=debug", "env=cartpole", "logger.backend=none", "threads=1",
                      f"collect.load_from={uninterrupted / 'data'}", f"hydra.run.dir={tmp_path}",
                      check=False)  # fmt: skip
    assert proc.returncode != 0
    assert "its train data is of Pendulum-v1 but env.id=CartPole-v1" in proc.stderr
    assert not (tmp_path / "checkpoint.pt").exists()
