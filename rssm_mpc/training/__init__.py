"""Losses and the world-model training loop."""

from rssm_mpc.training.actor_critic import lambda_returns, posterior_states, train_actor_critic
from rssm_mpc.training.elbo import ELBOLoss, balanced_kl, categorical_kl
from rssm_mpc.training.train import data_statistics, train_world_model, updates_per_epoch

__all__ = [
    "ELBOLoss",
    "balanced_kl",
    "categorical_kl",
    "data_statistics",
    "lambda_returns",
    "posterior_states",
    "train_actor_critic",
    "train_world_model",
    "updates_per_epoch",
]
