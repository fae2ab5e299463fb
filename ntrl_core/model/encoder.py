"""The paper's generalising model: a point-cloud encoder (a small PointNet++-style set
abstraction standing in for PointNeXt) producing tokens z, and cross attention with the
Fourier features gamma(q) as query and z as keys and values.

Attention also carries forward-mode tangents, so the conditioned time field keeps its
one-pass input gradient.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def farthest_point_sample(points: Tensor, m: int, generator: torch.Generator | None = None) -> Tensor:
    """points: (N, dim) -> indices (m,) spread over the cloud (greedy farthest point)."""
    n = points.shape[0]
    if n <= m:
        return torch.arange(n, device=points.device).repeat(math.ceil(m / max(n, 1)))[:m]
    idx = torch.empty(m, dtype=torch.long, device=points.device)
    first = torch.randint(n, (1,), generator=generator).item() if generator is not None else 0
    idx[0] = first
    d = (points - points[first]).pow(2).sum(-1)
    for i in range(1, m):
        idx[i] = torch.argmax(d)
        d = torch.minimum(d, (points - points[idx[i]]).pow(2).sum(-1))
    return idx


class PointCloudEncoder(nn.Module):
    """cloud: (N, dim) unit coordinates -> tokens (M, token_dim).

    Each token is a local region (k nearest points around a farthest-point centre) encoded by a
    shared MLP over relative positions and max-pooled, plus its centre's position and a global
    context vector (max over all tokens), mixed by a final MLP.
    """

    def __init__(self, dim: int, tokens: int = 64, k: int = 16, token_dim: int = 128) -> None:
        super().__init__()
        self.m, self.k = tokens, k
        self.local = nn.Sequential(nn.Linear(dim, 64), nn.GELU(), nn.Linear(64, token_dim))
        self.pos = nn.Linear(dim, token_dim)
        self.mix = nn.Sequential(nn.Linear(2 * token_dim, token_dim), nn.GELU(), nn.Linear(token_dim, token_dim))
        self.token_dim = token_dim

    def forward(self, cloud: Tensor) -> Tensor:
        with torch.no_grad():
            centres_idx = farthest_point_sample(cloud, self.m)
            centres = cloud[centres_idx]
            k = min(self.k, cloud.shape[0])
            nn_idx = torch.cdist(centres, cloud).topk(k, largest=False).indices  # (M, k)
        rel = cloud[nn_idx] - centres[:, None, :]  # (M, k, dim)
        feat = self.local(rel * 10.0).amax(dim=1) + self.pos(centres)
        glob = feat.amax(dim=0, keepdim=True).expand_as(feat)
        return self.mix(torch.cat([feat, glob], dim=-1))


class CrossAttention(nn.Module):
    """query gamma(q): (B, F) attends over tokens z: (M, C); returns gamma + attention (B, F)."""

    def __init__(self, query_dim: int, token_dim: int, heads: int = 4, head_dim: int = 32) -> None:
        super().__init__()
        self.h, self.dh = heads, head_dim
        self.wq = nn.Linear(query_dim, heads * head_dim, bias=False)
        self.wk = nn.Linear(token_dim, heads * head_dim, bias=False)
        self.wv = nn.Linear(token_dim, heads * head_dim, bias=False)
        self.wo = nn.Linear(heads * head_dim, query_dim, bias=False)
        nn.init.zeros_(self.wo.weight)  # start as the plain (unconditioned) field

    def _kv(self, z: Tensor) -> tuple[Tensor, Tensor]:
        m = z.shape[0]
        return (self.wk(z).reshape(m, self.h, self.dh).transpose(0, 1),
                self.wv(z).reshape(m, self.h, self.dh).transpose(0, 1))  # (h, M, dh)

    def forward(self, x: Tensor, z: Tensor) -> Tensor:
        b = x.shape[0]
        k, v = self._kv(z)
        q = self.wq(x).reshape(b, self.h, self.dh).transpose(0, 1)  # (h, B, dh)
        p = F.softmax(q @ k.transpose(1, 2) / math.sqrt(self.dh), dim=-1)  # (h, B, M)
        out = (p @ v).transpose(0, 1).reshape(b, -1)
        return x + self.wo(out)

    def forward_tangent(self, x: Tensor, tx: Tensor, z: Tensor) -> tuple[Tensor, Tensor]:
        """x: (B, F), tx: (B, dof, F) -> (out, d out / dq)."""
        b, dof = x.shape[0], tx.shape[1]
        k, v = self._kv(z)
        scale = 1.0 / math.sqrt(self.dh)
        q = self.wq(x).reshape(b, self.h, self.dh).transpose(0, 1)  # (h, B, dh)
        tq = (tx @ self.wq.weight.T).reshape(b, dof, self.h, self.dh).permute(2, 0, 1, 3)  # (h, B, dof, dh)
        p = F.softmax(q @ k.transpose(1, 2) * scale, dim=-1)  # (h, B, M)
        ts = (tq @ k.transpose(1, 2).unsqueeze(1)) * scale  # (h, B, dof, M)
        tp = p.unsqueeze(2) * (ts - (p.unsqueeze(2) * ts).sum(-1, keepdim=True))
        out = (p @ v).transpose(0, 1).reshape(b, -1)
        tout = (tp @ v.unsqueeze(1)).permute(1, 2, 0, 3).reshape(b, dof, -1)  # (B, dof, h*dh)
        return x + self.wo(out), tx + tout @ self.wo.weight.T
