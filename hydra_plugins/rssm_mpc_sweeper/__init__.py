"""Hydra sweeper plugin of rssm_mpc: the basic sweeper, with every cell checked before the first one runs."""
