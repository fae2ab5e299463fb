"""A PirateNet-style trunk of gated sine layers, with hand-written forward-mode tangents.

Each block: three dense sine layers whose first two are gated between the embedding's two
"gates" U and V (x -> U sin(y) + V (1 - sin(y))), and an adaptive residual mixed by
alpha = sigmoid(0.1 g), g starting at 0. ``forward_tangent`` carries d(.)/dq alongside the
values, so grad_q of the output costs one pass and training needs no double backward.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn


def _linear(x: Tensor, w: nn.Linear) -> Tensor:
    return w(x)


def _linear_t(t: Tensor, w: nn.Linear) -> Tensor:
    """Tangent of a linear layer: no bias. t: (B, dof, in) -> (B, dof, out)."""
    return t @ w.weight.T


def _gate(f: Tensor, tf: Tensor, u: Tensor, tu: Tensor, v: Tensor, tv: Tensor) -> tuple[Tensor, Tensor]:
    """z = u f + v (1 - f) = v + f (u - v), and its tangent."""
    d = u - v
    z = v + f * d
    tz = tv + tf * d.unsqueeze(1) + f.unsqueeze(1) * (tu - tv)
    return z, tz


class PirateTrunk(nn.Module):
    """x: (B, in_dim) -> (B, out_dim)."""

    def __init__(self, in_dim: int, width: int = 256, blocks: int = 2, out_dim: int = 256) -> None:
        super().__init__()
        self.inp = nn.Linear(in_dim, width) if in_dim != width else nn.Identity()
        self.gate_u = nn.Linear(in_dim, width)
        self.gate_v = nn.Linear(in_dim, width)
        self.layers = nn.ModuleList(
            nn.ModuleList([nn.Linear(width, width) for _ in range(3)]) for _ in range(blocks)
        )
        self.alpha_logit = nn.Parameter(torch.zeros(blocks))
        self.out = nn.Linear(width, out_dim)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                # Glorot keeps sine pre-activations O(1) for O(1) inputs
                nn.init.xavier_normal_(m.weight, gain=1.0)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.out.weight, std=1.0 / math.sqrt(width))

    def _alpha(self) -> Tensor:
        return torch.sigmoid(0.1 * self.alpha_logit)

    def forward(self, x: Tensor) -> Tensor:
        # fused element-wise ops (addcmul, lerp): planners call this on small batches, where
        # each op's dispatch costs as much as its arithmetic
        u = torch.sin(self.gate_u(x))
        v = torch.sin(self.gate_v(x))
        d = u - v
        h = self.inp(x)
        alpha = self._alpha()
        for i, (l1, l2, l3) in enumerate(self.layers):
            z = torch.addcmul(v, torch.sin(l1(h)), d)
            z = torch.addcmul(v, torch.sin(l2(z)), d)
            h = torch.lerp(h, torch.sin(l3(z)), alpha[i])
        return self.out(h)

    def forward_tangent(self, x: Tensor, tx: Tensor) -> tuple[Tensor, Tensor]:
        """x: (B, in), tx: (B, dof, in) -> (out (B, out_dim), tangent (B, dof, out_dim))."""
        yu, yv = self.gate_u(x), self.gate_v(x)
        u, v = torch.sin(yu), torch.sin(yv)
        tu = torch.cos(yu).unsqueeze(1) * _linear_t(tx, self.gate_u)
        tv = torch.cos(yv).unsqueeze(1) * _linear_t(tx, self.gate_v)
        if isinstance(self.inp, nn.Identity):
            h, th = x, tx
        else:
            h, th = self.inp(x), _linear_t(tx, self.inp)
        alpha = self._alpha()
        for i, (l1, l2, l3) in enumerate(self.layers):
            y1 = l1(h)
            f, tf = torch.sin(y1), torch.cos(y1).unsqueeze(1) * _linear_t(th, l1)
            z, tz = _gate(f, tf, u, tu, v, tv)
            y2 = l2(z)
            g, tg = torch.sin(y2), torch.cos(y2).unsqueeze(1) * _linear_t(tz, l2)
            z, tz = _gate(g, tg, u, tu, v, tv)
            y3 = l3(z)
            y, ty = torch.sin(y3), torch.cos(y3).unsqueeze(1) * _linear_t(tz, l3)
            h = alpha[i] * y + (1 - alpha[i]) * h
            th = alpha[i] * ty + (1 - alpha[i]) * th
        return self.out(h), _linear_t(th, self.out)
