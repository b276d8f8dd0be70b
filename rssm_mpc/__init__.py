"""rssm_mpc: TorchRL components for planning with a learned world model."""

from rssm_mpc.models import RSSM, load_checkpoint, save_checkpoint
from rssm_mpc.training import ELBOLoss

__version__ = "0.1.0"
__all__ = ["RSSM", "ELBOLoss", "load_checkpoint", "save_checkpoint", "__version__"]
