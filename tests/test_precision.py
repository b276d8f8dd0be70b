"""``planner.dtype=auto``: bfloat16 only on hardware with bfloat16 matrix units, and only where the ranking holds."""

import pytest
import torch
from torchrl.data import Bounded, OneHot

from rssm_mpc import RSSM
from rssm_mpc.jobs import precision
from rssm_mpc.jobs.build import planning_precision
from rssm_mpc.models import CartPoleOracle


def small_model(action_dim=1):
    return RSSM(3, action_dim, det_size=16, num_categoricals=2, num_classes=4, hidden_size=16)


@pytest.mark.parametrize(
    "flags, expected",
    [({"avx2", "fma"}, False), ({"avx512f", "avx512_bf16"}, True), ({"amx_tile", "amx_bf16"}, True), (set(), False)],
)
def test_bf16_matrix_units_are_read_from_the_cpu_flags(monkeypatch, flags, expected):
    monkeypatch.setattr(precision, "_cpu_flags", lambda: frozenset(flags))
    assert precision.has_bf16_matrix_units("cpu") is expected


def test_auto_is_float32_without_bf16_units_whatever_the_ranking(monkeypatch):
    monkeypatch.setattr(precision, "_cpu_flags", lambda: frozenset({"avx2"}))
    dtype, reason = precision.resolve_planner_dtype("auto", small_model(), Bounded(-2.0, 2.0, shape=(1,)))
    assert dtype == "float32" and "no bfloat16 matrix units" in reason


@pytest.mark.parametrize("agreement, expected", [((0.999, 0.97), "bfloat16"), ((0.9, 0.97), "float32"),
                                                 ((0.999, 0.5), "float32")])  # fmt: skip
def test_auto_takes_bf16_only_when_the_ranking_holds(monkeypatch, agreement, expected):
    monkeypatch.setattr(precision, "_cpu_flags", lambda: frozenset({"amx_bf16"}))
    monkeypatch.setattr(precision, "ranking_agreement", lambda *a, **k: agreement)
    dtype, reason = precision.resolve_planner_dtype("auto", small_model(), Bounded(-2.0, 2.0, shape=(1,)))
    assert dtype == expected and f"rank correlation {agreement[0]:.3f}" in reason


def test_explicit_settings_and_models_without_a_fast_path_are_left_alone():
    assert precision.resolve_planner_dtype("bfloat16", small_model(), Bounded(-2.0, 2.0, shape=(1,)))[0] == "bfloat16"
    spec = OneHot(2, dtype=torch.int64)
    assert precision.resolve_planner_dtype("auto", CartPoleOracle(), spec)[0] == "float32"


@pytest.mark.parametrize("spec", [Bounded(-2.0, 2.0, shape=(1,)), OneHot(2, dtype=torch.int64)])
def test_the_ranking_check_compares_with_float32_and_leaves_the_callers_draws_alone(spec):
    model = small_model(1 if spec.domain == "continuous" else 2)
    torch.manual_seed(5)
    expected = torch.rand(3)
    torch.manual_seed(5)
    rho, overlap = precision.ranking_agreement(model, spec, torch.float32, candidates=32, top_k=4, starts=2)
    assert torch.equal(torch.rand(3), expected)
    assert rho == pytest.approx(1.0) and overlap == 1.0
    rho, overlap = precision.ranking_agreement(model, spec, torch.bfloat16, candidates=32, top_k=4, starts=2)
    assert -1.0 <= rho <= 1.0 and 0.0 <= overlap <= 1.0
    assert model.fast_path.matmul_dtype is None  # restored


def test_auto_while_planning_only(monkeypatch):
    monkeypatch.setattr(precision, "_cpu_flags", lambda: frozenset({"amx_bf16"}))
    monkeypatch.setattr(precision, "ranking_agreement", lambda *a, **k: (1.0, 1.0))
    model = small_model()
    with planning_precision(model, "auto", Bounded(-2.0, 2.0, shape=(1,)), report=False):
        assert model.fast_path.matmul_dtype is torch.bfloat16
    assert model.fast_path.matmul_dtype is None
