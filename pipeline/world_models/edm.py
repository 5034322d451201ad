"""EDM formulation (Karras et al. 2022): noise levels, preconditioning, training loss."""

from __future__ import annotations

import math

import torch


def karras_sigmas(steps: int, sigma_min: float, sigma_max: float, rho: float) -> torch.Tensor:
    """``steps`` noise levels from sigma_max down to sigma_min (rho spacing), then 0."""
    if steps < 1:
        raise ValueError("sampling steps must be >= 1")
    i = torch.arange(steps, dtype=torch.float64)
    if steps == 1:
        s = torch.tensor([sigma_max], dtype=torch.float64)
    else:
        a, b = sigma_max ** (1 / rho), sigma_min ** (1 / rho)
        s = (a + i / (steps - 1) * (b - a)) ** rho
    return torch.cat([s, torch.zeros(1, dtype=torch.float64)]).float()


def preconditioning(sigma: torch.Tensor, sigma_data: float):
    """``c_skip, c_out, c_in, c_noise`` of EDM for per-sample ``sigma (B,)``."""
    s2, d2 = sigma**2, sigma_data**2
    c_skip = d2 / (s2 + d2)
    c_out = sigma * sigma_data / (s2 + d2).sqrt()
    c_in = 1 / (s2 + d2).sqrt()
    c_noise = sigma.log() / 4
    return c_skip, c_out, c_in, c_noise


def loss_weight(sigma: torch.Tensor, sigma_data: float) -> torch.Tensor:
    return (sigma**2 + sigma_data**2) / (sigma * sigma_data) ** 2


def sample_training_sigmas(n: int, generator: torch.Generator, p_mean: float = -1.2, p_std: float = 1.2) -> torch.Tensor:
    """Log-normal training noise levels (EDM's P_mean, P_std)."""
    return (torch.randn(n, generator=generator) * p_std + p_mean).exp()


def timestep_embedding(c_noise: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of the scalar noise conditioning ``(B,) -> (B, dim)``."""
    half = dim // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, device=c_noise.device) / half)
    ang = c_noise.float()[:, None] * 100.0 * freqs[None]
    return torch.cat([ang.sin(), ang.cos()], dim=1)
