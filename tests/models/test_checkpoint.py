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
    with pytest.raises(CheckpointError, match="refused: it holds objects other than tensors and plain data"):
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
        message = "damaged, truncated or not a torch file"
    elif damage == "random bytes":
        path.write_bytes(torch.randint(0, 256, (len(data),), dtype=torch.uint8).numpy().tobytes())
        message = "damaged, truncated or not a torch file|damaged or not a checkpoint"
    elif damage == "empty":
        path.write_bytes(b"")
        message = "damaged, truncated or not a torch file"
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
