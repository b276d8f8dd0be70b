"""World models."""

from rssm_mpc.models.base import LatentDynamicsModel
from rssm_mpc.models.checkpoint import load_checkpoint, save_checkpoint
from rssm_mpc.models.oracle import CartPoleOracle, PendulumOracle
from rssm_mpc.models.rssm import RSSM, Latent, sample_one_hot

__all__ = ["LatentDynamicsModel", "CartPoleOracle", "PendulumOracle", "RSSM", "Latent", "sample_one_hot", "save_checkpoint", "load_checkpoint"]
