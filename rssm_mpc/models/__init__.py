"""World models behind one declared interface (:class:`LatentDynamicsModel`)."""

from rssm_mpc.models.base import Latent, LatentDynamicsModel
from rssm_mpc.models.checkpoint import CheckpointError, load_checkpoint, register_model, save_checkpoint
from rssm_mpc.models.ensemble import PROPAGATIONS, RSSMEnsemble, categorical_entropy
from rssm_mpc.models.fused import FusedImagination, FusedLayers
from rssm_mpc.models.oracle import CartPoleOracle, PendulumOracle
from rssm_mpc.models.rollout import latent_rollout
from rssm_mpc.models.rssm import RSSM, sample_one_hot
from rssm_mpc.models.torchrl_world_models import DreamerV3Parts, DreamerV3SequenceView, dreamer_v3_world_model
from rssm_mpc.models.value import LatentActorCritic, MemberActorCritics

__all__ = [
    "CartPoleOracle",
    "CheckpointError",
    "DreamerV3Parts",
    "DreamerV3SequenceView",
    "FusedImagination",
    "FusedLayers",
    "Latent",
    "LatentActorCritic",
    "MemberActorCritics",
    "LatentDynamicsModel",
    "PendulumOracle",
    "PROPAGATIONS",
    "RSSM",
    "RSSMEnsemble",
    "categorical_entropy",
    "dreamer_v3_world_model",
    "latent_rollout",
    "load_checkpoint",
    "register_model",
    "sample_one_hot",
    "save_checkpoint",
]
