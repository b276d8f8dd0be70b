"""Cross-Entropy-Method planner for any batch-unlocked torchrl env."""

from __future__ import annotations

from rssm_mpc.planners.sampling import SamplingPlanner


class CEMPlanner(SamplingPlanner):
    """Cross-Entropy Method MPC planner: a drop-in for torchrl's ``CEMPlanner``.

    Each call samples ``num_candidates`` action sequences of length ``planning_horizon`` per batch element,
    scores them by their discounted imagined return, refits the sampling distribution to the ``top_k`` best
    (with momentum and a floor), ``optim_steps`` times, and returns the first action of the final
    distribution's centre (or of the best sequence seen, ``return_best``).

    The action spec chooses the distribution. Continuous (``Bounded`` / ``Unbounded``): a diagonal Gaussian
    per step, refitted to the elites' mean and std (floored at ``min_std``), returning the mean. Discrete
    (``OneHot`` or ``Categorical``): a categorical per step, initialised uniform, refitted to the elites'
    action frequencies (each probability floored at ``min_prob``), returning its most likely action;
    candidates tied with the ``top_k``-th best are elites too.

    Rewards after a predicted ``done`` (a failure in imagination) do not count; with a world model's
    ``("next", "termination_logit")`` each reward is weighted by the predicted probability that the episode
    is still running (:class:`~rssm_mpc.planners.objective.Objective`). Beyond torchrl's planner it has warm
    starts (the previous plan shifted by one step, written to ``("next", plan_key)``; add :meth:`primer` to an
    env whose rollouts should carry it), momentum, clamping to the action bounds, a discount, a minimum std,
    an optional terminal value, ``top_k=1``, a policy prior, and a fast path (the env's batched ``imagine``,
    :meth:`rssm_mpc.envs.ImaginationEnv.imagine`). Returns that are NaN or infinite never rank as elites. No
    iteration copies the input tensordict: only the start state is expanded (a view) to the candidates.

    Args:
        env: a batch-unlocked torchrl env to imagine in (a model-based env or any stateless env).
        planning_horizon, optim_steps, num_candidates, top_k, momentum, init_std, min_std, min_prob,
            return_best: the sampling settings (:class:`~rssm_mpc.planners.sampling.SamplingPlanner`;
            ``optim_steps`` and ``num_candidates`` are required, ``momentum`` defaults to 0.1).
        options: the shared options (:class:`~rssm_mpc.planners.options.PlannerOptions`: keys, discount, warm
            start, terminal value, fast path, policy prior, uncertainty, constraint).

    Examples:
        >>> from torchrl.envs import PendulumEnv
        >>> env = PendulumEnv()  # stateless and batch-unlocked
        >>> planner = CEMPlanner(env, planning_horizon=5, optim_steps=3, num_candidates=20, top_k=4)
        >>> td = env.reset(env.gen_params(batch_size=[3]))
        >>> planner(td)["action"].shape
        torch.Size([3, 1])
    """

    defaults = {"momentum": 0.1, "return_best": False}
