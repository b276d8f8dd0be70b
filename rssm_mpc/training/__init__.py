"""Losses and the world-model training loop."""

from rssm_mpc.training.elbo import ELBOLoss, balanced_kl, categorical_kl
from rssm_mpc.training.train import data_statistics, train_world_model, updates_per_epoch

__all__ = ["ELBOLoss", "balanced_kl", "categorical_kl", "data_statistics", "train_world_model", "updates_per_epoch"]
