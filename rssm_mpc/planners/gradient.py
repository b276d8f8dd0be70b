"""Planning by gradient ascent on the action sequence through the world model, alone or inside CEM.

The imagined return (:func:`~rssm_mpc.planners.imagined_return`) is differentiable in the actions:
the imagination env's fast path runs the model's generic rollout when gradients are on. Through the
RSSM's categorical latent the gradient is the straight-through estimator of its samples
(:func:`rssm_mpc.models.sample_one_hot`: the one-hot sample forward, the prior's probabilities'
gradient backward). Only the actions are differentiated (``torch.autograd.grad``), never the model's
or the value's parameters.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from rssm_mpc.planners.base import PlannerBase, check_positive_int
from rssm_mpc.planners.cem import CEMPlanner

OPTIMIZERS = {"adam": torch.optim.Adam, "rmsprop": torch.optim.RMSprop, "sgd": torch.optim.SGD}


def _check_gradient_settings(owner: str, lr, optimizer: str) -> None:
    if not (isinstance(lr, (int, float)) and not isinstance(lr, bool) and lr > 0):
        raise ValueError(f"{owner}: lr must be > 0, got {lr!r}")
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"{owner}: optimizer={optimizer!r}; allowed: {', '.join(OPTIMIZERS)}")


def gradient_ascent(
    planner: PlannerBase, start: TensorDictBase, actions: torch.Tensor, steps: int, lr: float, optimizer: str = "adam"
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """``steps`` projected gradient-ascent steps on every candidate sequence ``actions [*B, N, H, dim]``.

    Each step evaluates the candidates' imagined returns with gradients on, takes the gradient of
    their sum with respect to the actions, steps ``optimizer`` (on the negated return) and clamps the
    actions to the bounds. A candidate whose return or gradient is not finite gets no update (its
    gradient is zeroed), so one diverged rollout never poisons the others.

    Returns:
        ``(best [*B, N, H, dim], best_returns [*B, N], bad)``: each candidate's best sequence over the
        steps (its start included) and that sequence's return (``-inf`` if none was finite), and the
        number of candidate-steps whose return or gradient was not finite.
    """
    with torch.enable_grad():
        params = actions.detach().clone().requires_grad_(True)
        opt = OPTIMIZERS[optimizer]([params], lr=lr)
        best = params.detach().clone()
        best_returns = torch.full(actions.shape[:-2], -torch.inf, device=actions.device)
        bad = 0
        for step in range(steps + 1):
            returns = planner.evaluate(start, planner.space.as_actions(params))
            value = returns.detach()
            finite = torch.isfinite(value)
            improved = finite & (value > best_returns)
            best = torch.where(improved[..., None, None], params.detach(), best)
            best_returns = torch.where(improved, value, best_returns)
            if step == steps:
                break
            (grad,) = torch.autograd.grad(torch.where(finite, returns, torch.zeros_like(returns)).sum(), params)
            usable = finite & torch.isfinite(grad).flatten(-2).all(-1)
            bad += int((~usable).sum())
            params.grad = torch.where(usable[..., None, None], -grad, torch.zeros_like(grad))
            opt.step()
            with torch.no_grad():
                params.copy_(planner.feasible(params))
    return best, best_returns, bad


class GradientPlanner(PlannerBase):
    """Gradient-based MPC: ``num_candidates`` sequences ascend the imagined return for ``optim_steps`` steps.

    The first sequence starts from the warm-start plan (the previous plan, shifted), the others from
    it plus Gaussian noise of std ``init_std`` (restarts against local optima). Every step is an
    ``optimizer`` step (Adam by default) on each sequence, projected to the action bounds; the first
    action of the best sequence found is executed. Where no sequence of a batch element ever had a
    finite return, the base's guard executes the warm-start plan instead (:attr:`fallbacks`).
    Continuous actions only.

    Pure gradient ascent gets stuck on tasks that must first move away from the reward (the Pendulum
    swing-up from hanging still) and is unstable through long horizons; :class:`CEMGradientPlanner`
    combines it with CEM's sampling.

    Args:
        env: a batch-unlocked torchrl env whose imagination is differentiable (our ``ImaginationEnv``).
        planning_horizon: length of each sequence.
        optim_steps: gradient steps per call.
        num_candidates: sequences optimised in parallel.
        lr: the optimizer's learning rate (action units).
        optimizer: ``"adam"``, ``"rmsprop"`` or ``"sgd"``.
        init_std: std of the restarts around the warm-start plan (default 1).
        options: the shared options (:class:`~rssm_mpc.planners.options.PlannerOptions`; no policy prior).
    """

    supports_discrete = False
    sweepable = ("num_candidates", "iterations", "lr", "optimizer", "init_std", "warm_start")
    fixed = ("policy_samples",)  # no candidates from a prior

    def __init__(self, env, planning_horizon: int, optim_steps: int = 10, num_candidates: int = 8, *, lr: float = 0.1,
                 optimizer: str = "adam", init_std: float | None = None, **options):  # fmt: skip
        check_positive_int("GradientPlanner", optim_steps=optim_steps, num_candidates=num_candidates)
        _check_gradient_settings("GradientPlanner", lr, optimizer)
        init_std = 1.0 if init_std is None else init_std
        if not (isinstance(init_std, (int, float)) and init_std > 0):
            raise ValueError(f"GradientPlanner: init_std must be > 0, got {init_std!r}")
        if options.get("policy_samples"):
            raise ValueError("GradientPlanner: policy_samples does not apply (it draws no candidates from a prior)")
        super().__init__(env, planning_horizon, **options)
        self.optim_steps, self.num_candidates, self.lr, self.optimizer = optim_steps, num_candidates, lr, optimizer
        self.init_std = init_std

    @property
    def imagined_steps(self) -> int:
        # Forward imagined steps; each gradient step also runs one backward pass through them.
        return self.num_candidates * self.planning_horizon * (self.optim_steps + 1)

    def plan(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        batch = tensordict.batch_size
        n = self.num_candidates
        mean = self.initial_plan(tensordict)  # [*B, H, dim]
        with torch.no_grad():
            noise = torch.randn(*batch, n, *mean.shape[-2:], device=mean.device, dtype=mean.dtype)
            noise[..., 0, :, :] = 0.0  # the warm-start plan itself is one of the starts
            candidates = self.feasible(mean.unsqueeze(-3) + self.init_std * noise)
        start = self.start_state(tensordict, n)
        best, returns, _ = gradient_ascent(self, start, candidates, self.optim_steps, self.lr, self.optimizer)
        with torch.no_grad():
            index = returns.argmax(-1)
            chosen = best.gather(-3, index[..., None, None, None].expand(*batch, 1, *best.shape[-2:]))[..., 0, :, :]
        return chosen[..., 0, :].reshape(*batch, *self.space.shape), self.shifted(chosen)


class CEMGradientPlanner(CEMPlanner):
    """CEM whose every sample takes ``grad_steps`` gradient-ascent steps before it is ranked (GradCEM).

    Bharadhwaj et al. 2020: sampling finds the basin, the gradient climbs it. Everything else is
    :class:`~rssm_mpc.planners.CEMPlanner` (elites, momentum, warm start, bounds, policy prior); each
    sample is ranked by the best return it reached. Continuous actions only.

    Args:
        grad_steps: gradient steps per sample and iteration.
        lr, optimizer: as for :class:`GradientPlanner`.
        Other arguments: as for :class:`~rssm_mpc.planners.CEMPlanner`.
    """

    supports_discrete = False
    sweepable = (*CEMPlanner.sweepable, "grad_steps", "lr", "optimizer", "policy_samples")
    fixed = ("min_prob",)  # discrete actions only

    def __init__(self, *args, grad_steps: int = 1, lr: float = 0.05, optimizer: str = "adam", **settings):
        check_positive_int("CEMGradientPlanner", grad_steps=grad_steps)
        _check_gradient_settings("CEMGradientPlanner", lr, optimizer)
        super().__init__(*args, **settings)
        self.grad_steps, self.lr, self.optimizer = grad_steps, lr, optimizer

    @property
    def imagined_steps(self) -> int:
        return super().imagined_steps * (self.grad_steps + 1)

    def score(self, start: TensorDictBase, candidates: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        best, returns, _ = gradient_ascent(self, start, candidates, self.grad_steps, self.lr, self.optimizer)
        return best, returns
