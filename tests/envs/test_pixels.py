"""Image observations (env.from_pixels=true): frames as flat uint8 observations, the convolutional RSSM, the
open-loop prediction figure and the diagnostic in pixel and latent space, a debug-size run end to end."""

import ctypes.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from torchrl.envs.utils import check_env_specs

import rssm_mpc.jobs  # noqa: F401  (registers the schemas and the env resolvers)
from rssm_mpc import keys
from rssm_mpc.data import collect_episodes, load_dataset, make_env, make_sequence_buffer, sample_windows, save_dataset
from rssm_mpc.data.pixels import frames, resize_frames
from rssm_mpc.diagnostics import diagnose_compound_error, open_loop_prediction
from rssm_mpc.jobs.checks import check_train_config
from rssm_mpc.models import RSSM, load_checkpoint, save_checkpoint
from rssm_mpc.plotting import plot_open_loop_prediction
from rssm_mpc.training import ELBOLoss, data_statistics

ROOT = Path(__file__).resolve().parents[2]
FRAME = 3 * 64 * 64


def cfg_with(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def tiny_image_model(channels=3):
    return RSSM(channels * 64 * 64, 1, det_size=16, num_categoricals=4, num_classes=4, hidden_size=16,
                image_shape=(channels, 64, 64), cnn_depth=2)  # fmt: skip


@pytest.fixture(scope="module")
def pendulum_frames():
    """Two short Pendulum episodes from their rendered frames."""
    env = make_env("Pendulum-v1", seed=0, from_pixels=True, max_episode_steps=25)
    data = collect_episodes(env, 2, frames_per_batch=50)
    env.close()
    return data


@pytest.mark.parametrize("channels", [3, 1])
def test_the_convolutions_take_64_by_64_frames_with_any_batch_shape(channels):
    model = tiny_image_model(channels)
    obs = torch.randint(0, 256, (2, 5, channels * 64 * 64), dtype=torch.uint8)
    assert model.embed(obs).shape == (2, 5, 64)  # 32 x cnn_depth features
    h, s = model.initial_state((2, 5))
    assert model.decode(h, s).shape == (2, 5, channels * 64 * 64)
    post = model.observe(obs, torch.zeros(2, 5, 1))
    assert post["det_states"].shape == (2, 5, 16)
    out = model.imagine(post["det_states"][:, -1], post["stoch_states"][:, -1], torch.zeros(2, 3, 1))
    assert out["obs_preds"].shape == (2, 3, channels * 64 * 64)
    # Planning never decodes: the imagined rewards come without the frames.
    assert "obs_preds" not in model.imagine(h[:, 0], s[:, 0], torch.zeros(2, 3, 1), states=False)


@pytest.mark.parametrize(
    "shape, message",
    [
        ((3, 32, 32), r"image_shape=\[3, 32, 32\] is not supported; the convolutional encoder takes \[1, 64, 64\] "
                      r"or \[3, 64, 64\]"),
        ((4, 64, 64), r"image_shape=\[4, 64, 64\] is not supported"),
        ((64, 64, 3), r"image_shape=\[64, 64, 3\] is not supported"),
        ((3, 64), r"image_shape=\[3, 64\] is not supported"),
    ],
)  # fmt: skip
def test_image_sizes_and_channels_the_encoder_does_not_take_are_clear_errors(shape, message):
    with pytest.raises(ValueError, match=message):
        RSSM(12288, 1, image_shape=shape)


def test_obs_dim_must_be_the_frame_size():
    with pytest.raises(ValueError, match=r"obs_dim=100 is not the size of image_shape=\[3, 64, 64\]"):
        RSSM(100, 1, image_shape=(3, 64, 64))


def test_resizing_keeps_uint8_and_a_constant_frame_constant():
    frame = torch.full((2, 500, 400, 3), 77, dtype=torch.uint8)
    out = resize_frames(frame, 64)
    assert out.dtype == torch.uint8 and out.shape == (2, 3, 64, 64) and bool((out == 77).all())
    small = torch.randint(0, 256, (64, 64, 3), dtype=torch.uint8)
    assert torch.equal(resize_frames(small, 64), small.permute(2, 0, 1))  # already the size: only the layout


def test_a_gymnasium_task_renders_flat_uint8_frames_that_match_its_specs(pendulum_frames):
    env = make_env("Pendulum-v1", seed=0, from_pixels=True)
    spec = env.observation_spec[keys.OBSERVATION]
    assert spec.shape == (FRAME,) and spec.dtype == torch.uint8 and "pixels" not in env.observation_spec.keys()
    check_env_specs(env)
    env.close()
    obs = pendulum_frames[keys.OBSERVATION]
    assert obs.dtype == torch.uint8 and obs.shape == (50, FRAME)
    assert int(obs.float().std()) > 0  # a drawing, not a blank frame
    assert frames(obs[:2], (3, 64, 64)).shape == (2, 3, 64, 64)


def test_frames_are_stored_and_sampled_as_uint8_and_saved_and_loaded_unchanged(pendulum_frames, tmp_path):
    data = pendulum_frames
    buffer = make_sequence_buffer(data, batch_size=3, seq_len=10)
    storage = buffer.storage[: len(buffer)]
    assert storage.get(keys.OBSERVATION).dtype == torch.uint8
    assert torch.equal(storage.get(keys.OBSERVATION), data.get(keys.OBSERVATION))
    windows = sample_windows(buffer)
    assert windows.get(keys.OBSERVATION).dtype == torch.uint8 and windows.shape == (3, 10)
    loaded, _ = load_dataset(save_dataset(data, tmp_path / "frames", {"env_id": "Pendulum-v1"}))
    assert loaded.get(keys.OBSERVATION).dtype == torch.uint8
    assert torch.equal(loaded.get(keys.OBSERVATION), data.get(keys.OBSERVATION))
    stats = data_statistics(data)  # the images' fixed scaling, not per-pixel statistics
    assert float(stats["obs_loc"].unique()) == 127.5 and float(stats["obs_scale"].unique()) == 255.0


def test_the_image_model_trains_on_uint8_windows_and_keeps_its_scaling(pendulum_frames, tmp_path):
    model = tiny_image_model()
    model.set_normalization(torch.zeros(FRAME), torch.ones(FRAME), -5.0, 2.0)  # frames keep 0..255 -> [-0.5, 0.5]
    assert float(model.obs_scale.unique()) == 255.0 and float(model.reward_scale) == 2.0
    windows = sample_windows(make_sequence_buffer(pendulum_frames, batch_size=2, seq_len=8))
    out = ELBOLoss(model)(windows)
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    assert model.encoder.net[0].weight.grad.abs().sum() > 0 and model.decoder.project.weight.grad.abs().sum() > 0
    save_checkpoint(tmp_path / "m.pt", model)
    loaded, _ = load_checkpoint(tmp_path / "m.pt")
    assert loaded.image_shape == (3, 64, 64) and loaded.config["cnn_depth"] == 2


def test_the_diagnostic_and_the_open_loop_figure_on_a_tiny_image_model(pendulum_frames, tmp_path):
    from rssm_mpc.data import split_episodes

    model = tiny_image_model()
    episodes = split_episodes(pendulum_frames)
    profile = diagnose_compound_error(model, episodes, max_horizon=5, warmup=2, stride=4, scale=model.obs_scale)
    assert set(profile["mean_errors"]) == set(range(1, 6)) and profile["normalisation_scale"]["dims"] == FRAME
    latent = profile["latent"]  # prior against posterior, in nats
    assert set(latent["kl"]) == set(range(1, 6)) and all(torch.isfinite(torch.tensor(v)) for v in latent["kl"].values())
    assert {"growth_rate", "recommended_max_horizon"} <= set(latent)
    prediction = open_loop_prediction(model, episodes, steps=(1, 5, 10), start=3)
    assert prediction["true"].shape == prediction["predicted"].shape == (2, 3, 64, 64, 3)
    assert prediction["true"].dtype == torch.uint8 and set(prediction["rmse"]) == {1, 5, 10}
    path = plot_open_loop_prediction(prediction, tmp_path / "open_loop_prediction.png")
    assert path.is_file() and path.stat().st_size > 1000
    with pytest.raises(ValueError, match="reads state vectors"):
        open_loop_prediction(RSSM(3, 1), episodes)


@pytest.mark.skipif(ctypes.util.find_library("EGL") is None, reason="no libEGL: DeepMind Control cannot render here")
def test_a_deepmind_control_task_renders_one_frame_per_agent_step():
    env = make_env("dmc/cartpole-swingup", seed=0, from_pixels=True, action_repeat=8, max_episode_steps=4)
    rollout = env.rollout(10)
    env.close()
    obs = rollout[keys.NEXT, keys.OBSERVATION]
    assert obs.shape == (4, FRAME) and obs.dtype == torch.uint8
    assert rollout[keys.NEXT, keys.REWARD].dtype == torch.float32


def test_pixel_settings_that_cannot_work_are_refused_before_any_work():
    with pytest.raises(ValueError, match=r"env.from_pixels=true: PendulumOracle reads the state, not frames"):
        check_train_config(cfg_with("preset=debug", "env.from_pixels=true", "model=oracle"))
    with pytest.raises(ValueError, match=r"image_shape=\[3, 32, 32\] is not supported"):
        check_train_config(cfg_with("preset=debug", "env.from_pixels=true", "env.image_size=32"))
    with pytest.raises(ValueError, match=r"constraint.index=1: with env.from_pixels=true the observation is a frame"):
        check_train_config(cfg_with("preset=debug", "env.from_pixels=true", "constraint.index=1", "constraint.limit=6"))


def test_a_debug_run_from_pixels_end_to_end(tmp_path, run_script):
    run_dir = tmp_path / "run"
    proc = run_script("train.py", "preset=debug", "env.from_pixels=true", "model.cnn_depth=4", "threads=1",
                      "eval.episodes=1", "eval.random_baseline=false", f"hydra.run.dir={run_dir}")  # fmt: skip
    assert "open-loop prediction (per-pixel RMSE, 0..255)" in proc.stdout
    for name in ("checkpoint.pt", "value.pt", "open_loop_prediction.png", "compound_error.png", "results.json"):
        assert (run_dir / name).is_file(), name
    results = json.loads((run_dir / "results.json").read_text())
    assert results["resolved"]["obs_dim"] == FRAME and results["error_profile"]["latent"]["kl"]
    assert len(results["planned_returns"]) == 1
    model, _ = load_checkpoint(run_dir / "checkpoint.pt")
    assert model.image_shape == (3, 64, 64)


PIXEL_ONLINE = ["preset=debug", "schedule=online", "schedule.env_steps=600", "eval.every=400", "env.from_pixels=true",
                "model.cnn_depth=4", "threads=1", "eval.episodes=1", "eval.random_baseline=false",
                "logger.backend=none", "progress=false"]  # fmt: skip


@pytest.fixture(scope="module")
def pixel_online_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("pixels_online") / "run"
    subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), *PIXEL_ONLINE, f"hydra.run.dir={run_dir}"],
                   cwd=ROOT, capture_output=True, text=True, timeout=1800, check=True)  # fmt: skip
    return run_dir


def test_the_online_loop_learns_from_pixels(pixel_online_run):
    results = json.loads((pixel_online_run / "results.json").read_text())
    assert results["env_steps"] == 600 and (pixel_online_run / "learning_curve.csv").is_file()
    assert (pixel_online_run / "open_loop_prediction.png").is_file()


def test_a_pixel_run_killed_in_the_online_loop_resumes_to_the_uninterrupted_results(pixel_online_run, tmp_path):
    from run_results import comparable, kill_in_online_loop

    run_dir = tmp_path / "killed"
    command = [sys.executable, str(ROOT / "scripts" / "train.py"), *PIXEL_ONLINE, f"hydra.run.dir={run_dir}"]
    killed = kill_in_online_loop(command, run_dir, ROOT) is not None
    assert killed and not (run_dir / "results.json").exists()
    subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), *PIXEL_ONLINE, f"resume={run_dir}"],
                   cwd=ROOT, capture_output=True, text=True, timeout=1800, check=True)  # fmt: skip
    a = json.loads((pixel_online_run / "results.json").read_text())
    b = json.loads((run_dir / "results.json").read_text())
    assert comparable(a) == comparable(b)
    wa = torch.load(pixel_online_run / "checkpoint.pt", weights_only=True)["state_dict"]
    wb = torch.load(run_dir / "checkpoint.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
