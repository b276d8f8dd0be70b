"""Diagnostics of a trained world model."""

from rssm_mpc.diagnostics.compound_error import (
    TRUST_FACTOR,
    diagnose_compound_error,
    growth_rate,
    recommended_horizon,
    summarize_profile,
)
from rssm_mpc.diagnostics.hook import CompoundErrorHook, profile_scalars

__all__ = [
    "TRUST_FACTOR",
    "CompoundErrorHook",
    "diagnose_compound_error",
    "growth_rate",
    "profile_scalars",
    "recommended_horizon",
    "summarize_profile",
]
