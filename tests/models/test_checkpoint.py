from pathlib import Path

import pytest
import torch

from rssm_mpc import RSSM, load_checkpoint, save_checkpoint


def test_round_trip_gives_the_same_predictions(tmp_path):
    m = RSSM(3, 1, det_size=16, num_categoricals=4, num_classes=4, hidden_size=16)
    m.set_normalization(torch.tensor([0.1, 0.2, 0.3]), torch.tensor([1.0, 2.0, 3.0]), -4.0, 2.0)
    path = save_checkpoint(tmp_path / "ckpt.pt", m, metadata={"env": "Pendulum-v1"})
    loaded, meta = load_checkpoint(path)
    assert meta == {"env": "Pendulum-v1"}
    assert loaded.config == m.config
    h, s = m.initial_state(6)
    s = m.posterior(h, torch.randn(6, 3), sample=False).sample
    actions = torch.randn(6, 5, 1)
    a = m.imagine(h, s, actions, sample=False)
    b = loaded.imagine(h, s, actions, sample=False)
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_checkpoint_is_never_overwritten(tmp_path):
    m = RSSM(3, 1, det_size=4, num_categoricals=2, num_classes=2, hidden_size=4)
    save_checkpoint(tmp_path / "ckpt.pt", m)
    with pytest.raises(FileExistsError):
        save_checkpoint(tmp_path / "ckpt.pt", m)
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")


class _RunsCode:
    """Unpickling this object would call ``Path.touch`` on a marker file: code from the file."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        from pathlib import Path

        return (Path.touch, (Path(self.marker),))


def small_model():
    return RSSM(3, 1, det_size=4, num_categoricals=2, num_classes=2, hidden_size=4)


def test_a_checkpoint_whose_unpickling_would_run_code_is_refused_without_running_it(tmp_path):
    from rssm_mpc.models import CheckpointError

    marker = tmp_path / "ran"
    path = save_checkpoint(tmp_path / "ckpt.pt", small_model())
    payload = torch.load(path, weights_only=True)
    payload["metadata"] = {"note": _RunsCode(marker)}
    torch.save(payload, tmp_path / "evil.pt")
    with pytest.raises(CheckpointError, match="refused: it holds Python objects that would run code when loaded"):
        load_checkpoint(tmp_path / "evil.pt")
    assert not marker.exists()


def test_the_model_class_comes_from_the_registry_never_from_the_file(tmp_path):
    from rssm_mpc.models import CheckpointError

    path = save_checkpoint(tmp_path / "ckpt.pt", small_model())
    payload = torch.load(path, weights_only=True)
    for name in ("subprocess.Popen", "rssm_mpc.models.rssm.os.system", "Popen"):
        payload["class"] = name
        torch.save(payload, tmp_path / "foreign.pt")
        with pytest.raises(CheckpointError, match="is not one this package loads"):
            load_checkpoint(tmp_path / "foreign.pt")


@pytest.mark.parametrize("damage", ["truncated", "random bytes", "empty", "newer format", "wrong weights"])
def test_damaged_or_foreign_files_each_give_their_own_clear_error(tmp_path, damage):
    from rssm_mpc.models import CheckpointError

    path = save_checkpoint(tmp_path / "ckpt.pt", small_model())
    data = path.read_bytes()
    if damage == "truncated":
        path.write_bytes(data[: len(data) // 2])
        message = "not a checkpoint \\(damaged, truncated or another kind of file"
    elif damage == "random bytes":
        path.write_bytes(torch.randint(0, 256, (len(data),), dtype=torch.uint8).numpy().tobytes())
        message = "not a checkpoint \\(damaged, truncated or another kind of file"
    elif damage == "empty":
        path.write_bytes(b"")
        message = "not a checkpoint: the file is empty"
    else:
        payload = torch.load(path, weights_only=True)
        if damage == "newer format":
            payload["version"] = 99
            message = "format version 99 is newer than this rssm_mpc reads"
        else:
            payload["config"]["det_size"] = 8
            message = "settings or weights do not fit the class"
        torch.save(payload, path)
    with pytest.raises(CheckpointError, match=message) as err:
        load_checkpoint(path)
    assert str(path) in str(err.value)


def test_files_of_the_previous_format_still_load(tmp_path):
    """Version 0 files (no format tag, the class as an import path of the package) load as before."""
    model = small_model()
    torch.save(
        {"class": "rssm_mpc.models.rssm.RSSM", "config": dict(model.config), "state_dict": model.state_dict(),
         "metadata": {"env": {"id": "Pendulum-v1"}}},
        tmp_path / "old.pt",
    )  # fmt: skip
    loaded, meta = load_checkpoint(tmp_path / "old.pt")
    assert type(loaded) is RSSM and meta == {"env": {"id": "Pendulum-v1"}}


def test_writes_are_atomic(tmp_path, monkeypatch):
    """A write that fails half-way leaves the previous checkpoint as it was, and no partial file."""
    path = save_checkpoint(tmp_path / "ckpt.pt", small_model())
    before = path.read_bytes()

    def broken_save(obj, f, *args, **kwargs):
        Path(f).write_bytes(b"partial")
        raise KeyboardInterrupt  # a kill in the middle of the write

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, small_model(), overwrite=True)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt.pt"]


class _Prints:
    """Unpickling this object would call ``print``: a code-carrying global."""

    def __reduce__(self):
        return (print, ("x",))


def _assert_complete_without_unsafe_advice(message: str) -> None:
    assert "weights_only" not in message and "add_safe_globals" not in message and "trusted source" not in message
    assert message.endswith(".") and message.count("(") == message.count(")")  # nothing cut off


@pytest.mark.parametrize("writer", ["torch.save", "pickle.dump"])
def test_a_pickle_that_carries_code_is_refused_in_full_naming_the_global(tmp_path, capsys, writer):
    import pickle

    from rssm_mpc.models import CheckpointError

    path = tmp_path / "evil.pt"
    if writer == "torch.save":
        torch.save({"class": "RSSM", "config": {}, "state_dict": {}, "metadata": _Prints()}, path)
    else:  # a plain pickle: torch's own message would call it an unsupported operand
        path.write_bytes(pickle.dumps({"metadata": _Prints()}, protocol=4))
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path)
    message = str(err.value)
    assert message.startswith(f"{path}: refused: it holds Python objects that would run code when loaded (")
    assert "print'" in message  # the global torch refused, by name
    assert "loads checkpoints only as plain data" in message and "or it was altered." in message
    _assert_complete_without_unsafe_advice(message)
    assert capsys.readouterr().out == ""  # print was never called


@pytest.mark.parametrize("damage", ["random bytes", "truncated"])
def test_a_file_that_is_not_a_checkpoint_says_so_in_full(tmp_path, damage):
    from rssm_mpc.models import CheckpointError

    path = tmp_path / "ckpt.pt"
    if damage == "random bytes":
        path.write_bytes(bytes(torch.randint(0, 256, (4096,), dtype=torch.uint8).tolist()))
    else:
        data = save_checkpoint(tmp_path / "whole.pt", small_model()).read_bytes()
        path.write_bytes(data[: len(data) // 3])
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path)
    message = str(err.value)
    assert message.startswith(f"{path}: not a checkpoint (damaged, truncated or another kind of file, ")
    _assert_complete_without_unsafe_advice(message)


def test_a_training_state_that_carries_code_or_is_damaged_is_refused_in_full(tmp_path):
    from rssm_mpc.jobs.resume import STATE, ResumeError, load_state

    (tmp_path / STATE).write_bytes(b"\x80\x02not a pickle at all")
    with pytest.raises(ResumeError) as err:
        load_state(tmp_path)
    assert str(err.value).startswith(f"{tmp_path / STATE}: not a training state (damaged, truncated")
    _assert_complete_without_unsafe_advice(str(err.value))
    torch.save({"format": "rssm_mpc.training_state", "rng": _Prints()}, tmp_path / STATE)
    with pytest.raises(ResumeError) as err:
        load_state(tmp_path)
    assert "refused: it holds Python objects that would run code when loaded ('print')" in str(err.value)
    assert "rssm_mpc's save_state" in str(err.value)
    _assert_complete_without_unsafe_advice(str(err.value))
