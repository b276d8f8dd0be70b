"""Diagnostics of a trained world model."""

from rssm_mpc.diagnostics.compound_error import (
    TRUST_FACTOR,
    diagnose_compound_error,
    growth_rate,
    recommended_horizon,
    summarize_profile,
)

__all__ = ["TRUST_FACTOR", "diagnose_compound_error", "growth_rate", "recommended_horizon", "summarize_profile"]
