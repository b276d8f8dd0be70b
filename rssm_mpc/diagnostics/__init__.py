"""Diagnostics of a trained world model."""

from rssm_mpc.diagnostics.compound_error import (
    TRUST_FACTOR,
    diagnose_compound_error,
    growth_rate,
    recommended_horizon,
    summarize_profile,
)
from rssm_mpc.diagnostics.hook import CompoundErrorHook, profile_scalars
from rssm_mpc.diagnostics.stability import compare_stability, horizon_returns, tolerated_horizon
from rssm_mpc.diagnostics.termination import diagnose_termination

__all__ = [
    "TRUST_FACTOR",
    "CompoundErrorHook",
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
