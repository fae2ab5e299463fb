"""Robots: anything with a dof, joint bounds and a differentiable clearance over configurations.

The model, losses and planners see only this interface, in *unit* configuration coordinates
(see scene/base.py); arms (URDF) will implement the same protocol later.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
from torch import Tensor

from .scene.base import Scene


@runtime_checkable
class Robot(Protocol):
    dof: int
    joint_names: list[str]
    #: Bound on |d clearance / d q| (unit coords): lets a path check certify whole segments.
    lipschitz: float

    @property
    def lower(self) -> np.ndarray:
        """(dof,) lower joint bounds, unit coordinates."""
        ...

    @property
    def upper(self) -> np.ndarray:
        """(dof,) upper joint bounds, unit coordinates."""
        ...

    @property
    def scale(self) -> float:
        """Native units (metres, radians) per unit coordinate."""
        ...

    def to_unit(self, q): ...

    def from_unit(self, u): ...

    def clearance(self, q: Tensor) -> Tensor:
        """q: (B, dof) unit coords -> (B,) signed workspace clearance, unit lengths; differentiable."""
        ...

    def exact_clearance(self, q: np.ndarray) -> np.ndarray:
        """q: (N, dof) -> (N,) exact signed clearance (validation)."""
        ...

    # Optional: ``exact_is_cheap: bool`` (default False): exact_clearance costs no more than
    # clearance on small batches, so the planners' segment certificates call it directly.
    # Optional: ``exact_segments: bool`` (default False) and ``segments_free(a, b,
    # min_clearance) -> (N,) bool``: whole segments decided exactly, without sphere tracing.


def lipschitz_bound(robot: Robot) -> float:
    """The robot's clearance Lipschitz bound, kept off zero: certificates divide by it."""
    return max(float(robot.lipschitz), 1e-12)


class PointRobot:
    """A point moving in a 2D or 3D scene: configuration = position."""

    def __init__(self, scene: Scene, radius: float = 0.0) -> None:
        self.scene = scene
        self.dof = scene.dim
        self.joint_names = ["x", "y", "z"][: scene.dim]
        self.lipschitz = 1.0
        #: robot radius in scene units, subtracted from the clearance
        self.radius = float(radius)

    @property
    def lower(self) -> np.ndarray:
        return self.scene.unit_lower

    @property
    def upper(self) -> np.ndarray:
        return self.scene.unit_upper

    @property
    def scale(self) -> float:
        return self.scene.scale

    def to_unit(self, q):
        return self.scene.to_unit(q)

    def from_unit(self, u):
        return self.scene.from_unit(u)

    def clearance(self, q: Tensor) -> Tensor:
        return self.scene.clearance(q) - self.radius / self.scene.scale

    def exact_clearance(self, q: np.ndarray) -> np.ndarray:
        return self.scene.exact_clearance(q) - self.radius / self.scene.scale

    @property
    def exact_is_cheap(self) -> bool:
        """exact_clearance is no dearer than clearance on a few dozen points (true when every
        obstacle's torch distance is exact anyway)."""
        return self.scene.torch_exact

    @property
    def exact_segments(self) -> bool:
        """segments_free decides segments exactly (every obstacle kind of the scene can)."""
        return self.scene.exact_segments

    def segments_free(self, a: np.ndarray, b: np.ndarray, min_clearance: float) -> np.ndarray:
        """Whether each segment a -> b (N, dof) keeps exact_clearance above min_clearance all
        along, decided exactly where exact_segments holds -> (N,) bool."""
        return self.scene.segments_free(a, b, min_clearance + self.radius / self.scene.scale)

    def with_obstacles(self, points: np.ndarray, radius: float | None = None) -> PointRobot:
        """The same robot in its scene plus obstacle points (N, dof), scene units, each a ball of
        ``radius`` (None: half the median spacing). Bounds and unit coordinates are unchanged, so
        a field trained on the scene still applies; the planners then avoid the points too."""
        from .scene.cloud import PointCloud

        s = self.scene
        live = Scene(s.dim, s.lower, s.upper, obstacles=[*s.obstacles, PointCloud(points, radius)],
                     kind=s.kind, name=s.name)
        return PointRobot(live, self.radius)

    def is_free(self, q: np.ndarray) -> np.ndarray:
        """(N, dof) -> (N,) bool, exact; the sampling planners' fast validity check."""
        if self.radius == 0:
            return self.scene.is_free(q)
        return self.exact_clearance(q) > 0
