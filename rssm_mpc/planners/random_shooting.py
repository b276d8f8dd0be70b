"""Random shooting: one round of sampled action sequences, the best one executed."""

from __future__ import annotations

from rssm_mpc.planners.sampling import SamplingPlanner


class RandomShootingPlanner(SamplingPlanner):
    """Sample ``num_candidates`` sequences once, score them in imagination, execute the best one's first action.

    No refinement and no warm start: the baseline every iterative planner must beat. Continuous actions are
    drawn from a Gaussian around the action range's centre (std ``init_std``, default 1) and clamped to the
    bounds; discrete actions uniformly. It is the sampling loop with one iteration, ``top_k=1``,
    ``return_best=True`` and no warm start: draw for draw the samples of one
    :class:`~rssm_mpc.planners.CEMPlanner` iteration with those settings.

    Args:
        env: a batch-unlocked torchrl env to imagine in.
        planning_horizon: length of each sequence.
        num_candidates: sequences sampled.
        init_std: std of the continuous sampling Gaussian (action units).
        options: the shared options (:class:`~rssm_mpc.planners.options.PlannerOptions`; ``warm_start`` is
            always off).

    Examples:
        >>> from torchrl.envs import PendulumEnv
        >>> env = PendulumEnv()
        >>> planner = RandomShootingPlanner(env, planning_horizon=5, num_candidates=50)
        >>> planner(env.reset(env.gen_params(batch_size=[2])))["action"].shape
        torch.Size([2, 1])
    """

    defaults = {"optim_steps": 1, "momentum": 0.0, "return_best": True}
    sweepable = ("num_candidates", "init_std", "policy_samples")
    fixed = ("optim_steps", "top_k", "momentum", "return_best", "warm_start", "min_std", "min_prob")

    def __init__(self, env, planning_horizon: int, num_candidates: int, *, init_std: float | None = None, **options):
        super().__init__(env, planning_horizon, 1, num_candidates, 1, init_std=init_std, warm_start=False, **options)
