"""Random Fourier features gamma(q) = [sin(2 pi q B), cos(2 pi q B)] with their q-tangents."""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class FourierFeatures(nn.Module):
    """Fixed random features. q: (B, dof) -> (B, 2 n_freq).

    B ~ N(0, sigma^2), truncated to [-truncate, truncate] * sigma (the demo: sigma 1, truncation 2
    for point robots; sigma 0.2 for arms), drawn from ``seed`` so checkpoints need not store it
    (they do anyway, as a buffer). ``sigma_high`` > 0: the last ``high_share`` of the frequencies
    are drawn at that scale instead (multi-scale features, for fields with steep walls).
    """

    def __init__(self, dof: int, n_freq: int = 128, sigma: float = 1.0, truncate: float | None = 2.0,
                 seed: int = 0, sigma_high: float = 0.0, high_share: float = 0.25) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        b = torch.randn(dof, n_freq, generator=g)
        if truncate is not None:
            # resample the tail instead of clipping it so no mass piles up at the bounds
            for _ in range(100):
                bad = b.abs() > truncate
                if not bad.any():
                    break
                b[bad] = torch.randn(int(bad.sum()), generator=g)
        scale = torch.full((n_freq,), float(sigma))
        if sigma_high > 0:
            scale[n_freq - int(round(high_share * n_freq)):] = float(sigma_high)
        self.register_buffer("B", 2 * math.pi * scale * b)
        self.out_dim = 2 * n_freq

    def forward(self, q: Tensor) -> Tensor:
        z = q @ self.B
        return torch.cat([torch.sin(z), torch.cos(z)], dim=-1)

    def forward_tangent(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """q: (B, dof) -> (gamma (B, F), d gamma / d q as (B, dof, F))."""
        z = q @ self.B
        s, c = torch.sin(z), torch.cos(z)
        Bq = self.B.unsqueeze(0)  # (1, dof, n)
        t = torch.cat([c.unsqueeze(1) * Bq, -s.unsqueeze(1) * Bq], dim=-1)
        return torch.cat([s, c], dim=-1), t
