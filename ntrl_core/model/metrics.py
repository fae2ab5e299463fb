"""Distances D(x, y) between latent embeddings: the paper's L1-of-L-infinity and the
alternatives it compares against (Euclidean, IQE, PQE, MRN, Deep Norm).

All take x, y: (B, F) and return (B,). ``analytic_grad`` (where given) returns dD/dx and dD/dy
in closed form so that the time field's input gradient needs no autograd at all; the others
fall back to autograd on the (cheap) metric alone.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class L1LInf(nn.Module):
    """D(x, y) = c * sum_i max_j |x_ij - y_ij| over a groups of b, smoothed as in the demo:
    |d| ~ sqrt(d^2 + eps), max ~ (logsumexp(k d) - ln b) / k."""

    def __init__(self, groups: int = 16, group_size: int = 16, scale: float = 0.2, sharpness: float = 10.0,
                 eps: float = 1e-6) -> None:
        super().__init__()
        self.a, self.b, self.c, self.k, self.eps = groups, group_size, scale, sharpness, eps
        self.dim = groups * group_size

    def _parts(self, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
        diff = (x - y).reshape(*x.shape[:-1], self.a, self.b)
        return diff, torch.sqrt(diff * diff + self.eps)

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        _, d = self._parts(x, y)
        m = (torch.logsumexp(self.k * d, dim=-1) - math.log(self.b)) / self.k
        return self.c * m.sum(dim=-1)

    def analytic_grad(self, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """-> (D (B,), dD/dx (B, F), dD/dy (B, F))."""
        diff, d = self._parts(x, y)
        kd = self.k * d
        lse = torch.logsumexp(kd, dim=-1, keepdim=True)
        w = torch.exp(kd - lse)  # softmax over each group
        t = self.c * ((lse.squeeze(-1) - math.log(self.b)) / self.k).sum(dim=-1)
        gx = (self.c * w * diff / d).reshape(x.shape)
        return t, gx, -gx


class Euclidean(nn.Module):
    """D(x, y) = c * |x - y|_2 (smoothed at 0)."""

    def __init__(self, dim: int = 256, scale: float = 0.2, eps: float = 1e-6) -> None:
        super().__init__()
        self.dim, self.c, self.eps = dim, scale, eps

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        return self.c * torch.sqrt(((x - y) ** 2).sum(-1) + self.eps)

    def analytic_grad(self, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        diff = x - y
        n = torch.sqrt((diff**2).sum(-1) + self.eps)
        gx = self.c * diff / n.unsqueeze(-1)
        return self.c * n, gx, -gx


class IQE(nn.Module):
    """Interval quasimetric embedding (Wang & Isola): per component, the total length of the
    union of intervals [x_j, max(x_j, y_j)]; components mixed by max-mean reduction."""

    def __init__(self, components: int = 16, comp_dim: int = 16, scale: float = 0.2) -> None:
        super().__init__()
        self.k, self.m, self.c = components, comp_dim, scale
        self.dim = components * comp_dim
        self.mix_logit = nn.Parameter(torch.zeros(()))

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        x = x.reshape(*x.shape[:-1], self.k, self.m)
        y = y.reshape(*y.shape[:-1], self.k, self.m)
        lo, hi = x, torch.maximum(x, y)
        lo_s, order = lo.sort(dim=-1)
        hi_s = hi.gather(-1, order)
        prev = torch.cummax(hi_s, dim=-1).values
        prev = torch.cat([torch.full_like(prev[..., :1], -torch.inf), prev[..., :-1]], dim=-1)
        comp = F.relu(hi_s - torch.maximum(lo_s, prev)).sum(-1)  # (B, k)
        a = torch.sigmoid(self.mix_logit)
        return self.c * (a * comp.amax(-1) + (1 - a) * comp.mean(-1)) * self.k ** 0.5


class PQE(nn.Module):
    """Poisson quasimetric embedding (Lebesgue measure, half-lines):
    D = sum_k w_k (1 - exp(-sum_j relu(y_kj - x_kj)))."""

    def __init__(self, components: int = 16, comp_dim: int = 16, scale: float = 0.2) -> None:
        super().__init__()
        self.k, self.m, self.c = components, comp_dim, scale
        self.dim = components * comp_dim
        self.w_raw = nn.Parameter(torch.zeros(components))

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        x = x.reshape(*x.shape[:-1], self.k, self.m)
        y = y.reshape(*y.shape[:-1], self.k, self.m)
        mass = F.relu(y - x).sum(-1)
        return self.c * (F.softplus(self.w_raw) * 4.0 * (1 - torch.exp(-mass))).sum(-1)


class MRN(nn.Module):
    """Metric residual network: |phi(x) - phi(y)|_2 on one half of the latent plus
    max_j relu(psi_j(x) - psi_j(y)) on the other (an asymmetric residual)."""

    def __init__(self, dim: int = 256, scale: float = 0.2, eps: float = 1e-6) -> None:
        super().__init__()
        self.dim, self.c, self.eps = dim, scale, eps

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        h = self.dim // 2
        sym = torch.sqrt(((x[..., :h] - y[..., :h]) ** 2).sum(-1) + self.eps)
        asym = F.relu(x[..., h:] - y[..., h:]).amax(-1)
        return self.c * (sym + asym)


class DeepNorm(nn.Module):
    """Deep norm (Pitis et al.): D = N(x - y) with N a positively homogeneous, subadditive
    network (non-negative weights after the first layer, ReLU)."""

    def __init__(self, dim: int = 256, hidden: int = 128, scale: float = 0.2) -> None:
        super().__init__()
        self.dim, self.c = dim, scale
        self.u0 = nn.Linear(dim, hidden, bias=False)
        self.u1 = nn.Linear(dim, hidden, bias=False)
        self.w1 = nn.Parameter(torch.randn(hidden, hidden) * 0.01)
        self.w2 = nn.Parameter(torch.zeros(hidden))

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        z = x - y
        h = F.relu(self.u0(z))
        h = F.relu(h @ F.softplus(self.w1) / h.shape[-1] + self.u1(z))
        return self.c * (h * F.softplus(self.w2)).sum(-1) / math.sqrt(h.shape[-1])


METRICS: dict[str, type[nn.Module]] = {
    "l1linf": L1LInf,
    "euclidean": Euclidean,
    "iqe": IQE,
    "pqe": PQE,
    "mrn": MRN,
    "deepnorm": DeepNorm,
}


def make_metric(name: str, latent: int, scale: float, sharpness: float = 10.0,
                groups: int | None = None) -> nn.Module:
    """A metric over a latent of ``latent`` entries (16 x 16 = 256 by default); sharpness: the
    L1-of-L-infinity metric's soft maximum (its k); groups: its number of groups a (None:
    sqrt(latent)), each of latent / a entries. IQE and PQE keep the square split."""
    side = int(round(math.sqrt(latent)))
    if name == "l1linf":
        a = side if groups is None else groups
        if latent % a:
            raise ValueError(f"latent {latent} does not split into {a} equal groups")
        return L1LInf(a, latent // a, scale, sharpness)
    if name in ("iqe", "pqe"):
        return METRICS[name](side, latent // side, scale)
    if name not in METRICS:
        raise ValueError(f"unknown metric {name!r}; choose from {sorted(METRICS)}")
    return METRICS[name](latent, scale=scale)
