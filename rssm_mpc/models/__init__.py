"""World models."""

from rssm_mpc.models.checkpoint import load_checkpoint, save_checkpoint
from rssm_mpc.models.rssm import RSSM, Latent, sample_one_hot

__all__ = ["RSSM", "Latent", "sample_one_hot", "save_checkpoint", "load_checkpoint"]
