"""Diagnostics of a trained world model."""

from rssm_mpc.diagnostics.compound_error import (
    ERROR_LEVELS,
    ONE_STEP_ERROR,
    TRUST_FACTOR,
    calibrate_confidence,
    calibrate_errors,
    confidence_values,
    diagnose_compound_error,
    error_bounds,
    filter_residual,
    growth_rate,
    lipschitz_horizon,
    recommended_horizon,
    spearman,
    spearman_interval,
    summarize_profile,
)
from rssm_mpc.diagnostics.forecast import (
    analog_features,
    calibrate_forecast,
    expected_error,
    forecast,
    forecast_coverage,
    spread_skill_reference,
)
from rssm_mpc.diagnostics.hook import CompoundErrorHook, profile_scalars
from rssm_mpc.diagnostics.open_loop import OPEN_LOOP_STEPS, open_loop_prediction
from rssm_mpc.diagnostics.stability import compare_stability, horizon_returns, tolerated_horizon
from rssm_mpc.diagnostics.termination import diagnose_termination

__all__ = [
    "ERROR_LEVELS",
    "calibrate_errors",
    "OPEN_LOOP_STEPS",
    "open_loop_prediction",
    "ONE_STEP_ERROR",
    "TRUST_FACTOR",
    "CompoundErrorHook",
    "calibrate_confidence",
    "confidence_values",
    "error_bounds",
    "analog_features",
    "expected_error",
    "filter_residual",
    "calibrate_forecast",
    "forecast",
    "forecast_coverage",
    "lipschitz_horizon",
    "spearman",
    "spearman_interval",
    "spread_skill_reference",
    "compare_stability",
    "diagnose_compound_error",
    "diagnose_termination",
    "growth_rate",
    "horizon_returns",
    "profile_scalars",
    "recommended_horizon",
    "summarize_profile",
    "tolerated_horizon",
]
