"""Colored (power-law) noise along the planning horizon, for iCEM's samples."""

from __future__ import annotations

import math

import torch


def colored_noise(beta: float, *shape: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Gaussian noise ``[*shape]`` whose power spectrum along the last dimension falls as ``1 / f ** beta``.

    ``beta=0`` is white noise, ``beta=1`` pink, ``beta=2`` red (Brownian-like): the larger ``beta``,
    the smoother each sampled action sequence. Spectral synthesis (Timmer & Koenig 1995): Gaussian
    Fourier coefficients scaled by ``f ** (-beta / 2)``, the lowest frequency floored at ``1 / T``,
    transformed back and divided by the series' exact standard deviation, so every entry has unit
    variance whatever ``beta`` and ``T``.

    Args:
        beta: the spectrum's exponent (``>= 0``).
        shape: the output's shape; the last dimension is time.
    """
    if beta < 0:
        raise ValueError(f"colored_noise: beta must be >= 0, got {beta!r}")
    steps = shape[-1]
    if beta == 0 or steps < 2:
        return torch.randn(*shape, device=device, dtype=dtype)
    freqs = torch.fft.rfftfreq(steps, device=device, dtype=torch.float64).clamp_min(1.0 / steps)
    scale = freqs ** (-beta / 2.0)
    # The exact std of the synthesised series: irfft weighs the zero (and, for even T, the Nyquist) coefficient
    # once and every other one twice; each coefficient's real and imaginary parts have variance scale ** 2.
    twice = torch.full_like(scale, 4.0)
    twice[0] = 2.0
    if steps % 2 == 0:
        twice[-1] = 2.0
    sigma = torch.sqrt((twice * scale**2).sum()) / steps
    real = torch.randn(*shape[:-1], freqs.numel(), device=device, dtype=torch.float64) * scale
    imag = torch.randn(*shape[:-1], freqs.numel(), device=device, dtype=torch.float64) * scale
    imag[..., 0] = 0.0
    real[..., 0] *= math.sqrt(2.0)
    if steps % 2 == 0:
        # The Nyquist coefficient of a real signal is real.
        imag[..., -1] = 0.0
        real[..., -1] *= math.sqrt(2.0)
    series = torch.fft.irfft(torch.complex(real, imag), n=steps) / sigma
    return series.to(dtype)
