"""The speed field S*(q) = clip(d_obs(q) / d_max, d_min / d_max, 1) and its normal direction."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .robot import Robot

#: Demo margins in unit coordinates, per scene kind: (d_min, d_max, reshape a or None).
DEFAULT_MARGINS: dict[str, tuple[float, float]] = {
    "maze": (0.0025, 0.025),
    "indoor": (0.0033, 0.0333),
    "c3d": (0.005, 0.05),
    "generic": (0.005, 0.05),
    "arm": (0.005, 0.05),
}


@dataclass
class SpeedConfig:
    d_min: float | None = None  # None: the default of the scene kind
    d_max: float | None = None
    #: the demo's reshaping S = a s^2 (2 - s)^2 + 1 - a; None keeps the plain clip
    reshape_a: float | None = None
    #: subtracted from the clearance before the clip (arms use 0.01)
    safety_margin: float = 0.0

    def resolved(self, kind: str) -> SpeedConfig:
        d_min, d_max = DEFAULT_MARGINS.get(kind, DEFAULT_MARGINS["generic"])
        return SpeedConfig(
            d_min=self.d_min if self.d_min is not None else d_min,
            d_max=self.d_max if self.d_max is not None else d_max,
            reshape_a=self.reshape_a,
            safety_margin=self.safety_margin,
        )


class SpeedField:
    """S*(q) for a robot. All in unit coordinates; q: (B, dof)."""

    def __init__(self, robot: Robot, cfg: SpeedConfig, kind: str = "generic") -> None:
        self.robot = robot
        self.cfg = cfg.resolved(kind)
        if not (0 < self.cfg.d_min < self.cfg.d_max):
            raise ValueError(f"need 0 < d_min < d_max, got {self.cfg.d_min}, {self.cfg.d_max}")
        if not self.s_min > 0:
            # the reshaping a s^2 (2 - s)^2 + 1 - a dips below zero for small s when a > 1
            raise ValueError(f"speed at d_min is {self.s_min:.3g}, not positive: raise d_min / d_max "
                             f"(now {self.cfg.d_min / self.cfg.d_max:.3g}) or lower reshape_a")

    @property
    def s_min(self) -> float:
        return self.from_distance_scalar(self.cfg.d_min)

    def from_distance(self, d: Tensor) -> Tensor:
        """Clearance (B,) -> speed (B,)."""
        c = self.cfg
        s = torch.clamp((d - c.safety_margin) / c.d_max, c.d_min / c.d_max, 1.0)
        if c.reshape_a is not None:
            a = c.reshape_a
            s = a * s**2 * (2 - s) ** 2 + 1 - a
        return s

    def from_distance_scalar(self, d: float) -> float:
        return float(self.from_distance(torch.tensor([d], dtype=torch.float64))[0])

    def __call__(self, q: Tensor) -> Tensor:
        """q: (B, dof) -> S*(q): (B,)."""
        with torch.no_grad():
            return self.from_distance(self.robot.clearance(q))

    def speed_and_normal(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """q: (B, dof) -> (S* (B,), unit normal of the clearance (B, dof)), both detached.

        The normal is grad d_obs / |grad d_obs|: the direction of grad S* wherever S* is not
        clipped, and still defined where it is (the normal loss weights it by 1 - S* anyway).
        """
        with torch.enable_grad():
            qq = q.detach().requires_grad_(True)
            d = self.robot.clearance(qq)
            (g,) = torch.autograd.grad(d.sum(), qq)
        n = g / g.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return self.from_distance(d.detach()), n.detach()
