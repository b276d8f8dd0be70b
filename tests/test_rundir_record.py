"""What a run directory records about its run: Hydra's record (written by the job, once the directory is
its own, single runs and sweep cells alike) and what reproducing the run's numbers takes."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
import yaml
from omegaconf import OmegaConf

from rssm_mpc.jobs.hydra_job import RECORD_FILES, HydraJob
from rssm_mpc.jobs.rundir import SPEED_FLAGS, reproducibility

ROOT = Path(__file__).resolve().parents[1]
# A job as the scripts run one: hydra.output_subdir null, the record written after the job's own refusal.
# The job loads the two modules of the package it uses, hydra_job.py and files.py, without the package's own
# imports (torchrl, tensordict: most of a run's start-up, in each run and each parallel cell's worker): empty package
# modules stand in for rssm_mpc and rssm_mpc.jobs, as tests/test_lock.py's holder loads lock.py on its own.
APP = '''
import sys
import types

import hydra
from hydra.core.hydra_config import HydraConfig


def without_the_package_imports():
    for name, folder in (("rssm_mpc", PACKAGE), ("rssm_mpc.jobs", PACKAGE + "/jobs")):
        if name not in sys.modules:
            sys.modules[name] = types.ModuleType(name)
            sys.modules[name].__path__ = [folder]


@hydra.main(config_path=".", config_name="app", version_base="1.3")
def main(cfg):
    without_the_package_imports()
    from rssm_mpc.jobs.hydra_job import hydra_job

    job = hydra_job(cfg)
    cfg.x = "changed by the job"  # after hydra_job: the record keeps the config as composed
    if (job.run_dir / "result.txt").exists():
        raise SystemExit(f"{job.run_dir} already holds result.txt")
    if HydraConfig.get().output_subdir is None:  # else Hydra wrote its own (the comparison)
        job.write_record(job.run_dir)
    (job.run_dir / "result.txt").write_text("done")


if __name__ == "__main__":
    main()
'''
CONFIG = """
defaults:
  - _self_
  - override hydra/sweeper: checked
x: 1
name: run-${x}
hydra:
  output_subdir: null
  job:
    chdir: false
"""


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    folder = tmp_path_factory.mktemp("app")
    (folder / "app.py").write_text(APP.replace("PACKAGE", repr(str(ROOT / "rssm_mpc"))))
    (folder / "app.yaml").write_text(textwrap.dedent(CONFIG))
    return folder


def _run(app: Path, *overrides: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "1"}
    return subprocess.run(
        [sys.executable, str(app / "app.py"), *overrides], capture_output=True, text=True, timeout=600, env=env,
        cwd=ROOT,
    )  # fmt: skip


def test_a_single_run_records_what_hydra_would_and_a_refused_one_leaves_the_record_alone(app, tmp_path):
    ours, hydras = tmp_path / "ours", tmp_path / "hydra"
    proc = _run(app, "x=3", f"hydra.run.dir={ours}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    # Hydra's own record of the same command, for comparison.
    proc = _run(app, "x=3", f"hydra.run.dir={hydras}", "hydra.output_subdir=.hydra")
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in ("config.yaml", "overrides.yaml"):
        assert (ours / ".hydra" / name).read_text() == (hydras / ".hydra" / name).read_text(), name
    assert yaml.safe_load((ours / ".hydra" / "config.yaml").read_text()) == {"x": 3, "name": "run-${x}"}
    mine, theirs = (yaml.safe_load((d / ".hydra" / "hydra.yaml").read_text())["hydra"] for d in (ours, hydras))
    for cfg in (mine, theirs):  # where each was told to write
        for key in ("run", "output_subdir", "runtime", "overrides"):
            cfg.pop(key)
    assert mine == theirs

    # The same directory again: refused by the job, and the record is the first run's still.
    before = {name: (ours / ".hydra" / name).read_text() for name in RECORD_FILES}
    proc = _run(app, "x=4", f"hydra.run.dir={ours}")
    assert proc.returncode != 0 and "already holds result.txt" in proc.stderr
    assert {name: (ours / ".hydra" / name).read_text() for name in RECORD_FILES} == before


def test_each_cell_of_a_parallel_sweep_writes_its_own_record(app, tmp_path):
    sweep = tmp_path / "sweep"
    proc = _run(
        app, "-m", "x=1,2", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", f"hydra.sweep.dir={sweep}",
        "hydra.sweep.subdir=${hydra.job.num}",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (sweep / "multirun.yaml").is_file()  # the sweep's own record, which Hydra still writes
    for num, x in ((0, 1), (1, 2)):
        cell = sweep / str(num)
        assert (cell / "result.txt").is_file()
        assert yaml.safe_load((cell / ".hydra" / "config.yaml").read_text())["x"] == x
        assert yaml.safe_load((cell / ".hydra" / "overrides.yaml").read_text()) == [f"x={x}"]
        hydra_cfg = yaml.safe_load((cell / ".hydra" / "hydra.yaml").read_text())["hydra"]
        assert hydra_cfg["job"]["num"] == num and Path(hydra_cfg["runtime"]["output_dir"]) == cell.resolve()


def test_write_record_replaces_only_its_own_files_and_a_job_made_by_hand_writes_none(tmp_path):
    (tmp_path / ".hydra").mkdir()
    (tmp_path / ".hydra" / "config.yaml").write_text("old: 1\n")
    (tmp_path / ".hydra" / "notes.txt").write_text("kept")
    job = HydraJob(run_dir=tmp_path, record={name: f"{name}: new\n" for name in RECORD_FILES})
    job.write_record(tmp_path)
    assert (tmp_path / ".hydra" / "config.yaml").read_text() == "config.yaml: new\n"
    assert (tmp_path / ".hydra" / "notes.txt").read_text() == "kept"
    assert sorted(p.name for p in (tmp_path / ".hydra").iterdir()) == sorted([*RECORD_FILES, "notes.txt"])
    HydraJob(run_dir=tmp_path / "by_hand").write_record(tmp_path / "by_hand")
    assert not (tmp_path / "by_hand").exists()


def _cpuinfo_model() -> str | None:
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return None
    return next((line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")), None)


def test_reproducibility_names_the_cpu_model_its_speed_features_threads_and_the_torch_build():
    record = reproducibility(OmegaConf.create({"seed": 7}))
    assert record["seed"] == 7
    model = _cpuinfo_model()
    if model is not None:
        assert record["cpu"] == model
    assert record["cpu"] and record["cpu"] not in ("x86_64", "aarch64", "arm64", "i386")
    assert set(record["cpu_flags"]) <= set(SPEED_FLAGS)
    assert record["torch_threads"] == torch.get_num_threads()
    assert record["torch_interop_threads"] == torch.get_num_interop_threads()
    assert record["cpu_count"] == os.cpu_count() and 1 <= record["cpus_usable"] <= os.cpu_count()
    build = record["torch_build"]
    assert build["version"] == torch.__version__ and build["cuda"] == torch.version.cuda
    assert build["mkldnn"] == torch.backends.mkldnn.is_available()
    assert set(build) == {"version", "cuda", "mkldnn", "blas", "cpu_capability"}


def test_without_proc_cpuinfo_the_cpu_model_comes_from_lscpu(monkeypatch):
    import rssm_mpc.jobs.rundir as rundir

    read_text = Path.read_text

    def no_cpuinfo(self, *args, **kwargs):
        if str(self) == "/proc/cpuinfo":
            raise FileNotFoundError(self)
        return read_text(self, *args, **kwargs)

    def fake_run(cmd, *args, **kwargs):
        out = "Architecture: x86_64\nModel name:  Example CPU 9000 @ 3.0GHz\n" if cmd[0] == "lscpu" else ""
        return subprocess.CompletedProcess(cmd, 0, stdout=out, stderr="")

    monkeypatch.setattr(Path, "read_text", no_cpuinfo)
    monkeypatch.setattr(rundir.subprocess, "run", fake_run)
    monkeypatch.setattr(rundir.sys, "platform", "linux")
    assert rundir._cpu_model_and_flags() == ("Example CPU 9000 @ 3.0GHz", [])
