"""The planner contracts, run on every planner found in ``configs/planner/*.yaml``: a planner added as one module
and one yaml file is tested here with no other edit (the last test adds one in a fixture and checks that)."""

import shutil
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import open_dict
from tensordict import TensorDict
from torchrl.data import Bounded, OneHot
from torchrl.envs import PendulumEnv

from rssm_mpc import RSSM, keys
from rssm_mpc.jobs.build import build_planner, planner_class, planner_kwargs
from rssm_mpc.models import CartPoleOracle
from rssm_mpc.planners import PlannerBase

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
#: Small settings for a fast test, applied where the planner has the setting.
SMALL = {"num_candidates": 16, "iterations": 2, "top_k": 3, "policy_samples": 2}


def planner_names(configs: Path = CONFIGS) -> list[str]:
    return sorted(p.stem for p in (configs / "planner").glob("*.yaml"))


def planner_config(name: str, configs: Path = CONFIGS):
    """The planner group ``name`` as a run composes it, shrunk to :data:`SMALL` where it has those settings."""
    with initialize_config_dir(config_dir=str(configs), version_base="1.3"):
        node = compose(config_name="config", overrides=[f"planner={name}"]).planner
    with open_dict(node):
        for setting, value in SMALL.items():
            if setting in node and node[setting] is not None:
                node[setting] = value
    return node


def constant_actor(value: float):
    from tensordict.nn import TensorDictModule

    return TensorDictModule(lambda h: torch.full((*h.shape[:-1], 1), value), in_keys=[keys.DET_STATE],
                            out_keys=[keys.ACTION])  # fmt: skip


def build(node, env_kind: str = "continuous") -> tuple[PlannerBase, object]:
    torch.manual_seed(0)
    if env_kind == "discrete":
        model, spec = CartPoleOracle(), OneHot(2, dtype=torch.int64)
        if "policy_prior" in node and planner_class(node).supports_discrete:
            node.policy_prior = False  # the prior proposes continuous actions
    else:
        model = RSSM(3, 1, det_size=8, num_categoricals=2, num_classes=3, hidden_size=8)
        spec = Bounded(-2.0, 2.0, shape=(1,))
    prior = constant_actor(1.5)
    planner = build_planner(node, model, spec, horizon=4, policy_module=prior)
    return planner, model


def start(planner, model, batch: int) -> TensorDict:
    if isinstance(model, CartPoleOracle):
        return planner.env.reset(TensorDict({keys.OBSERVATION: torch.zeros(batch, 4)}, [batch]))
    h = torch.randn(batch, model.det_size)
    return TensorDict({keys.DET_STATE: h, keys.STOCH_STATE: model.prior(h).sample.detach()}, [batch])


def count_imagined_steps(planner) -> list[int]:
    """Wrap the planner's env so every imagined step (fast path or rollout) is counted per batch element."""
    env, counted = planner.env, [0]
    imagine, rollout = getattr(env, "imagine", None), env.rollout

    def counting_imagine(tensordict, actions, *args, **kwargs):
        out = imagine(tensordict, actions, *args, **kwargs)
        counted[0] += out.batch_size[tensordict.ndim - 1 :].numel()  # candidates x horizon, per batch element
        return out

    def counting_rollout(*args, **kwargs):
        out = rollout(*args, **kwargs)
        counted[0] += out.batch_size[1:].numel()  # [B, N, H]: the prior's candidates x horizon
        return out

    if imagine is not None:
        env.imagine = counting_imagine
    env.rollout = counting_rollout
    return counted


def check_contracts(name: str, configs: Path = CONFIGS) -> None:
    """What every planner promises, from its yaml to its actions."""
    node = planner_config(name, configs)
    cls = planner_class(node)
    for setting in cls.sweepable:  # the settings a sweep may vary are settings of its config group
        assert setting in node, f"{name}: sweepable {setting!r} is not in configs/planner/{name}.yaml"
    planner, model = build(node)
    for batch in (1, 3):
        td = start(planner, model, batch)
        before = td.clone()
        counted = count_imagined_steps(planner)
        with torch.no_grad():
            out = planner(td)
        action = out[keys.ACTION]
        assert action.shape == (batch, 1) and planner.action_spec.is_in(action) and torch.isfinite(action).all()
        for key in before.keys(True, True):
            assert torch.equal(out[key], before[key]), key
        added = set(out.keys(True, True)) - set(before.keys(True, True))
        assert added == ({keys.ACTION, (keys.NEXT, planner.plan_key)} if planner.warm_start else {keys.ACTION})
        if planner.warm_start:
            assert out[keys.NEXT, planner.plan_key].shape == (batch, *planner._plan_shape)
        # The compute a planner reports is the compute it spends.
        assert counted[0] == planner.imagined_steps, (name, counted[0], planner.imagined_steps)
        del planner.env.rollout
        planner.env.__dict__.pop("imagine", None)
    # Any batch-unlocked torchrl env, not only a world model's (a planner whose policy is the actor reads latents).
    if node.get("policy_prior") is not True:
        kwargs = planner_kwargs(node, 4)[1]
        kwargs.pop("policy_samples", None)
        free = cls(PendulumEnv(), **kwargs)
        with torch.no_grad():
            action = free(free.env.reset(free.env.gen_params(batch_size=[5])))[keys.ACTION]
        assert action.shape == (5, 1) and free.action_spec.is_in(action) and torch.isfinite(action).all()
    # Same seed, same action.
    td = start(planner, model, 2)
    torch.manual_seed(1)
    first = planner(td.clone())[keys.ACTION]
    torch.manual_seed(1)
    assert torch.equal(planner(td.clone())[keys.ACTION], first)
    # Discrete actions: planned over, or refused by name.
    if cls.supports_discrete:
        planner, model = build(node, "discrete")
        out = planner(start(planner, model, 2))
        assert planner.action_spec.is_in(out[keys.ACTION])
    else:
        with pytest.raises(ValueError, match="plans over continuous actions only; this env's actions are discrete"):
            build(node, "discrete")


@pytest.mark.parametrize("name", planner_names())
def test_every_planner_in_the_configs_keeps_the_contracts(name):
    check_contracts(name)


@pytest.mark.parametrize("name", planner_names())
def test_every_planner_executes_the_previous_plan_when_its_model_is_nan(name):
    node = planner_config(name)
    planner, model = build(node)
    with torch.no_grad():
        for p in model.parameters():
            p.fill_(float("nan"))
    td = start(planner, model, 2)
    with torch.no_grad():
        out = planner(td)
    assert torch.isfinite(out[keys.ACTION]).all() and planner.action_spec.is_in(out[keys.ACTION])
    if planner.imagined_steps:  # a planner that imagines sees no finite return, and says so
        assert planner.fallbacks == 2


TOY_PLANNER = '''
"""A toy planner: the centre of the bounds plus a constant offset (for the discovery test)."""

import torch

from rssm_mpc.planners import PlannerBase


class OffsetPlanner(PlannerBase):
    supports_discrete = False
    sweepable = ("offset",)

    def __init__(self, env, planning_horizon, *, offset: float = 0.5, **options):
        super().__init__(env, planning_horizon, **options)
        self.offset = offset

    @property
    def imagined_steps(self) -> int:
        return self.planning_horizon

    def plan(self, tensordict):
        batch = tensordict.batch_size
        start = self.start_state(tensordict, 1)
        plan = self.initial_plan(tensordict) + self.offset  # [*B, H, dim]
        self.evaluate(start, self.space.as_actions(plan.unsqueeze(-3)))
        return self.space.clamp(plan[..., 0, :]).reshape(*batch, *self.space.shape), self.shifted(plan)
'''


def test_a_planner_added_as_one_module_and_one_yaml_is_found_and_tested(tmp_path, monkeypatch):
    configs = tmp_path / "configs"
    shutil.copytree(CONFIGS, configs)
    (tmp_path / "toy_offset_planner.py").write_text(textwrap.dedent(TOY_PLANNER))
    (configs / "planner" / "offset.yaml").write_text(
        "_target_: toy_offset_planner.OffsetPlanner\nname: offset\nhorizon: 5\noffset: 0.5\ngamma: 0.99\n"
        "terminal_value: false\ndtype: float32\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "offset" in planner_names(configs)
    check_contracts("offset", configs)
    node = planner_config("offset", configs)
    planner, model = build(node)
    with torch.no_grad():
        assert torch.equal(planner(start(planner, model, 1))[keys.ACTION], torch.full((1, 1), 0.5))
    sys.modules.pop("toy_offset_planner", None)
