"""Multi-resolution grid features (as Instant-NGP's encoding): learned tables over the unit box
[-1/2, 1/2]^dof, read by multilinear interpolation, one table per resolution, with q-tangents.

Fourier features are global: every weight moves the field everywhere, so lowering T in one
dead-end branch of a maze disturbs all the others. A grid cell's entries move the field only
within that cell. Measured in the mazes, that freedom went the wrong way: the loss fell fastest
while the error rose, with more spurious minima than any other model. With loss.viscosity
1e-3 they were better than the default on the braided maze_c and worse on maze_a
(docs/RESULTS.md 3l), so ``model.grid_levels`` is off by default. Levels whose dense table would exceed ``table_size``
entries are hashed into that many, as Instant-NGP does (dof >= 3 at fine resolutions).
"""
from __future__ import annotations

import itertools
import math

import torch
from torch import Tensor, nn

# Instant-NGP's spatial-hash primes, one per axis (the first is 1)
HASH_PRIMES = (1, 2654435761, 805459861, 3674653429, 2097192037, 1434869437, 2165219737)


class GridFeatures(nn.Module):
    """q: (B, dof) unit coordinates -> (B, levels * features); outside the box, the border cells."""

    def __init__(self, dof: int, levels: int = 8, features: int = 2, min_res: int = 16, max_res: int = 256,
                 table_size: int = 2 ** 18, init_scale: float = 1e-4, seed: int = 0) -> None:
        super().__init__()
        if dof > len(HASH_PRIMES):
            raise ValueError(f"grid features support up to {len(HASH_PRIMES)} dimensions, got {dof}")
        if levels < 1 or features < 1 or min_res < 1 or max_res < min_res:
            raise ValueError("grid features need levels, features >= 1 and 1 <= min_res <= max_res")
        self.dof, self.levels, self.features = dof, levels, features
        growth = (max_res / min_res) ** (1 / max(levels - 1, 1))
        self.res = [int(math.floor(min_res * growth ** i + 1e-9)) for i in range(levels)]
        self.sizes = [min((r + 1) ** dof, table_size) for r in self.res]
        self.hashed = [(r + 1) ** dof > table_size for r in self.res]
        g = torch.Generator().manual_seed(seed)
        # near zero at first, so the trunk starts from the Fourier features alone
        self.tables = nn.ParameterList(
            nn.Parameter((torch.rand(n, features, generator=g) * 2 - 1) * init_scale) for n in self.sizes)
        corners = torch.tensor(list(itertools.product((0, 1), repeat=dof)), dtype=torch.long)  # (2^dof, dof)
        self.register_buffer("corners", corners, persistent=False)
        self.out_dim = levels * features

    def _index(self, cell: Tensor, level: int) -> Tensor:
        """cell: (..., dof) integer corners -> (...) table rows."""
        r1 = self.res[level] + 1
        if not self.hashed[level]:
            idx = cell[..., 0]
            for d in range(1, self.dof):
                idx = idx * r1 + cell[..., d]
            return idx
        h = cell[..., 0] * HASH_PRIMES[0]
        for d in range(1, self.dof):
            h = h ^ (cell[..., d] * HASH_PRIMES[d])
        return h % self.sizes[level]

    def _level(self, q: Tensor, level: int, tangent: bool) -> tuple[Tensor, Tensor | None]:
        r = self.res[level]
        pos = ((q + 0.5) * r).clamp(0.0, float(r))  # (B, dof) in cell units
        base = pos.detach().floor().clamp_max(r - 1)
        w = pos - base  # (B, dof) in [0, 1]; its q-derivative is r inside the box
        cell = base.long()[:, None, :] + self.corners[None]  # (B, 2^dof, dof)
        vals = self.tables[level][self._index(cell, level)]  # (B, 2^dof, F)
        c = self.corners.to(q.dtype)[None]  # (1, 2^dof, dof)
        fac = c * w[:, None, :] + (1 - c) * (1 - w[:, None, :])  # per-axis weights (B, 2^dof, dof)
        weight = fac.prod(-1)  # (B, 2^dof)
        out = (weight[..., None] * vals).sum(1)  # (B, F)
        if not tangent:
            return out, None
        inside = ((q + 0.5) * r > 0) & ((q + 0.5) * r < r)  # clamped axes have no slope
        dfac = (2 * c - 1) * (r * inside.to(q.dtype))[:, None, :]  # d fac / d q_d (B, 2^dof, dof)
        dws = []
        for d in range(self.dof):
            others = torch.cat([fac[..., :d], fac[..., d + 1:]], dim=-1).prod(-1)
            dws.append(dfac[..., d] * others)  # (B, 2^dof)
        dw = torch.stack(dws, dim=1)  # (B, dof, 2^dof)
        return out, torch.einsum("bdc,bcf->bdf", dw, vals)

    def forward(self, q: Tensor) -> Tensor:
        return torch.cat([self._level(q, i, False)[0] for i in range(self.levels)], dim=-1)

    def forward_tangent(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """q: (B, dof) -> (features (B, F_all), d features / d q (B, dof, F_all))."""
        outs, tans = zip(*(self._level(q, i, True) for i in range(self.levels)), strict=True)
        return torch.cat(outs, dim=-1), torch.cat(tans, dim=-1)
