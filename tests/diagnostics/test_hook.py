"""The compound-error hook on a real torchrl Trainer, logging to a CSV logger."""

import torch
from torchrl.collectors import Collector
from torchrl.record.loggers import CSVLogger
from torchrl.trainers import Trainer

from rssm_mpc import RSSM, ELBOLoss
from rssm_mpc.data import make_env, make_sequence_buffer, split_episodes
from rssm_mpc.diagnostics import CompoundErrorHook


def test_hook_scalars_reach_the_trainer_logger(tmp_path, pendulum_episodes):
    model = RSSM(3, 1, det_size=16, num_categoricals=4, num_classes=4, hidden_size=16)
    seq_len = 20
    buffer = make_sequence_buffer(None, batch_size=4, seq_len=seq_len, capacity=2000)
    loss = ELBOLoss(model)

    def sequence_loss(flat_batch):
        return loss(flat_batch.reshape(-1, seq_len))

    logger = CSVLogger(exp_name="hook", log_dir=str(tmp_path))
    collector = Collector(make_env("Pendulum-v1", seed=0), policy=None, frames_per_batch=200, total_frames=600)
    trainer = Trainer(
        collector=collector,
        total_frames=600,
        frame_skip=1,
        optim_steps_per_batch=2,
        loss_module=sequence_loss,
        optimizer=torch.optim.Adam(model.parameters(), lr=1e-3),
        replay_buffer=buffer,
        logger=logger,
        log_interval=1,
        progress_bar=False,
    )
    hook = CompoundErrorHook(model, split_episodes(pendulum_episodes)[:2], interval=1, max_horizon=4, stride=20)
    hook.register(trainer)
    trainer.train()
    assert hook.calls == 3
    scalars = tmp_path / "hook" / "scalars"
    logged = {str(p.relative_to(scalars).with_suffix("")) for p in scalars.rglob("*.csv")}
    expected = {f"compound_error/rmse_h{k}" for k in range(1, 5)} | {
        "compound_error/growth_rate",
        "compound_error/recommended_max_horizon",
        "compound_error/single_step_rmse",
    }
    assert expected <= logged
    rows = (scalars / "compound_error" / "rmse_h4.csv").read_text().strip().splitlines()
    assert len(rows) >= 2  # one row per logged call (the first one or two may fall under log_interval)
    assert all(float(row.split(",")[-1]) > 0 for row in rows)
    assert float(rows[-1].split(",")[-1]) == hook.last_profile["mean_errors"][4]
