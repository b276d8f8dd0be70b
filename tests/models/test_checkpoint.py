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
