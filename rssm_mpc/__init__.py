"""rssm_mpc: TorchRL components for planning with a learned world model.

The names a user imports, in one place: world models behind one interface,
planners on one base, the imagination env, the MPC agent, the losses and the
diagnostics. Every one is an ordinary torch / torchrl / tensordict object.
"""

from rssm_mpc.agent import MPCAgent, SafeMPCAgent
from rssm_mpc.data import collect_episodes, make_env, make_sequence_buffer, sample_windows, split_episodes
from rssm_mpc.diagnostics import CompoundErrorHook, diagnose_compound_error
from rssm_mpc.envs import ImaginationEnv
from rssm_mpc.evaluation import evaluate_policy
from rssm_mpc.models import (
    RSSM,
    CartPoleOracle,
    LatentActorCritic,
    LatentDynamicsModel,
    MemberActorCritics,
    PendulumOracle,
    RSSMEnsemble,
    latent_rollout,
    load_checkpoint,
    save_checkpoint,
)
from rssm_mpc.planners import (
    CEMGradientPlanner,
    CEMPlanner,
    GradientPlanner,
    ICEMPlanner,
    MPPIPlanner,
    PlannerBase,
    RandomShootingPlanner,
    imagined_return,
)
from rssm_mpc.training import ELBOLoss, train_actor_critic, train_world_model

__version__ = "0.1.0"
__all__ = [
    "RSSM",
    "RSSMEnsemble",
    "CEMGradientPlanner",
    "CEMPlanner",
    "CartPoleOracle",
    "CompoundErrorHook",
    "ELBOLoss",
    "GradientPlanner",
    "ICEMPlanner",
    "ImaginationEnv",
    "LatentActorCritic",
    "MemberActorCritics",
    "LatentDynamicsModel",
    "MPCAgent",
    "SafeMPCAgent",
    "MPPIPlanner",
    "PendulumOracle",
    "PlannerBase",
    "RandomShootingPlanner",
    "__version__",
    "collect_episodes",
    "diagnose_compound_error",
    "evaluate_policy",
    "imagined_return",
    "latent_rollout",
    "load_checkpoint",
    "make_env",
    "make_sequence_buffer",
    "sample_windows",
    "save_checkpoint",
    "split_episodes",
    "train_actor_critic",
    "train_world_model",
]
