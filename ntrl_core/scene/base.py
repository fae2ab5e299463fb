"""The obstacle protocol and the Scene: bounds (which are walls), obstacles, and normalisation.

Every computation in ntrl_core happens in *unit* coordinates: u = (x - center) / scale with
scale = the longest edge of the bounds, so the scene fits in [-0.5, 0.5]^dim along its longest
axis. Distances and travel times in unit coordinates are multiplied by ``scale`` to report them
in scene units. Obstacles themselves keep their geometry in scene units.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

#: no-grad CPU clearance queries up to this many points go through exact_clearance (numpy)
EXACT_NUMPY_MAX = 2048


def min_columns(a: np.ndarray) -> np.ndarray:
    """(N, k) -> (N,) row minimum of an array with a few columns. numpy's reductions along a short
    last axis cost several times more than k - 1 whole-column minimums (5 against 1 us for 100
    points in 3D), and the planners' clearance calls make many small ones."""
    out = a[:, 0].copy()
    for j in range(1, a.shape[1]):
        np.minimum(out, a[:, j], out=out)
    return out


def all_columns(a: np.ndarray) -> np.ndarray:
    """(N, k) bool -> (N,) row-wise all, as min_columns."""
    out = a[:, 0].copy()
    for j in range(1, a.shape[1]):
        out &= a[:, j]
    return out


def query_workers(n: int) -> int:
    """KD-tree ``workers`` for a query of n points: threads only where they pay. Starting them
    costs about 0.2 ms per call, more than a planner's queries of a few dozen points take
    (cloud queries of 2-300 points: 0.24-0.36 ms threaded, 0.01-0.12 ms on one thread); they
    win from about 4000 points (docs/RESULTS.md 2g)."""
    return -1 if n >= 4000 else 1


class SceneError(ValueError):
    """A scene file or scene description is malformed (message is meant for the user)."""


def sample_free_uniform(lower: np.ndarray, upper: np.ndarray, clearance: Callable[[np.ndarray], np.ndarray], n: int,
                        rng: np.random.Generator, margin: float = 0.0, oversample: int = 4, min_batch: int = 64,
                        tries: int = 1000) -> np.ndarray:
    """n points drawn uniformly in the box [lower, upper] where clearance(q (m, dim)) -> (m,) is
    above margin: (n, dim). Each round draws oversample times the points still missing (at least
    min_batch); SceneError after ``tries`` rounds (a space that looks fully occupied)."""
    out: list[np.ndarray] = []
    have = 0
    for _ in range(tries):
        u = rng.uniform(lower, upper, size=(max(oversample * (n - have), min_batch), len(lower)))
        u = u[clearance(u) > margin]
        out.append(u)
        have += len(u)
        if have >= n:
            return np.concatenate(out)[:n]
    raise SceneError(f"could not sample {n} free points ({have} found): the space looks fully occupied")


@runtime_checkable
class Obstacle(Protocol):
    """One obstacle kind. Geometry in scene units; all inputs are batches of points."""

    dim: int
    #: (optional, default False) distance() gives exact_distance's values, so that Scene may
    #: answer small no-grad queries with exact_distance instead
    #: (optional) segments_free(a, b, margin) -> (N,) bool: whether each segment a -> b (N, dim)
    #: keeps more than margin from the obstacle, decided exactly (Boxes, OccupancyImage);
    #: Scene.segments_free needs it of every obstacle

    def distance(self, x: Tensor) -> Tensor:
        """Signed distance to the obstacle, negative inside. x: (B, dim) -> (B,). Differentiable in x."""
        ...

    def exact_distance(self, x: np.ndarray) -> np.ndarray:
        """Exact signed distance (validation-grade). x: (N, dim) -> (N,), float64."""
        ...

    def surface_samples(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Points on the obstacle surface, (n, dim), scene units (for point-cloud encoders, plots)."""
        ...

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box (lower (dim,), upper (dim,)) in scene units."""
        ...


@dataclass
class Scene:
    """Bounds (walls) plus obstacles, with conversion to and from unit coordinates.

    kind selects default speed margins and training settings ("maze", "c3d", "indoor", "generic").
    """

    dim: int
    lower: np.ndarray
    upper: np.ndarray
    obstacles: list = field(default_factory=list)
    kind: str = "generic"
    name: str = "scene"

    def __post_init__(self) -> None:
        self.lower = np.asarray(self.lower, dtype=np.float64).reshape(-1)
        self.upper = np.asarray(self.upper, dtype=np.float64).reshape(-1)
        if self.dim not in (2, 3):
            raise SceneError(f"dim must be 2 or 3, got {self.dim}")
        if self.lower.shape != (self.dim,) or self.upper.shape != (self.dim,):
            raise SceneError(f"bounds must be two corners of length {self.dim}")
        if not np.all(np.isfinite(self.lower)) or not np.all(np.isfinite(self.upper)):
            raise SceneError("bounds must be finite numbers")
        if np.any(self.upper <= self.lower):
            raise SceneError("upper bound must exceed lower bound on every axis")
        for ob in self.obstacles:
            if ob.dim != self.dim:
                raise SceneError(f"obstacle of dim {ob.dim} in a scene of dim {self.dim}")
        # derived once: clearance() sits in planners' inner loops
        self._center = 0.5 * (self.lower + self.upper)
        self._scale = float(np.max(self.upper - self.lower))
        self._ulo = (self.lower - self._center) / self._scale
        self._uhi = (self.upper - self._center) / self._scale
        self._torch: dict = {}

    # --- normalisation -------------------------------------------------------------------
    @property
    def center(self) -> np.ndarray:
        return self._center

    @property
    def scale(self) -> float:
        """Scene units per unit coordinate (the longest edge of the bounds)."""
        return self._scale

    @property
    def unit_lower(self) -> np.ndarray:
        return self._ulo

    @property
    def unit_upper(self) -> np.ndarray:
        return self._uhi

    def _consts(self, like: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(center, unit lower, unit upper) as tensors of like's dtype and device, cached."""
        key = (like.dtype, like.device)
        c = self._torch.get(key)
        if c is None:
            c = tuple(torch.as_tensor(a, dtype=like.dtype, device=like.device)
                      for a in (self._center, self._ulo, self._uhi))
            self._torch[key] = c
        return c

    def to_unit(self, x):
        """Scene units -> unit coordinates; numpy or torch, (..., dim)."""
        if isinstance(x, Tensor):
            return (x - self._consts(x)[0]) / self._scale
        return (np.asarray(x, dtype=np.float64) - self.center) / self.scale

    def from_unit(self, u):
        """Unit coordinates -> scene units; numpy or torch, (..., dim)."""
        if isinstance(u, Tensor):
            return u * self._scale + self._consts(u)[0]
        return np.asarray(u, dtype=np.float64) * self.scale + self.center

    # --- clearance -----------------------------------------------------------------------
    @property
    def torch_exact(self) -> bool:
        """Every obstacle's torch distance is its exact distance (see the Obstacle protocol)."""
        return all(getattr(ob, "torch_exact", False) for ob in self.obstacles)

    def clearance(self, u: Tensor) -> Tensor:
        """Signed clearance to walls and obstacles in unit coordinates. u: (B, dim) -> (B,).

        Differentiable in u (the obstacle kinds' torch distances); negative in collision.
        """
        if (len(u) <= EXACT_NUMPY_MAX and u.device.type == "cpu" and not (u.requires_grad and torch.is_grad_enabled())
                and self.torch_exact):
            # the planners' certificates: a few dozen points per call, where each torch op's
            # dispatch costs more than its arithmetic; numpy gives the same exact values 2-4x
            # sooner (docs/RESULTS.md 2g)
            return torch.from_numpy(self.exact_clearance(u.detach().numpy())).to(u.dtype)
        _, lo, hi = self._consts(u)
        d = torch.minimum(u - lo, hi - u).amin(dim=-1)
        if self.obstacles:
            x = self.from_unit(u)
            for ob in self.obstacles:
                d = torch.minimum(d, ob.distance(x) / self.scale)
        return d

    def exact_clearance(self, u: np.ndarray) -> np.ndarray:
        """Exact signed clearance in unit coordinates (validation). u: (N, dim) -> (N,) float64."""
        u = np.asarray(u, dtype=np.float64).reshape(-1, self.dim)
        d = min_columns(np.minimum(u - self.unit_lower, self.unit_upper - u))
        if self.obstacles:
            x = self.from_unit(u)
            for ob in self.obstacles:
                d = np.minimum(d, ob.exact_distance(x) / self.scale)
        return d

    @property
    def exact_segments(self) -> bool:
        """segments_free can answer: every obstacle kind has an exact segment test."""
        return all(hasattr(ob, "segments_free") for ob in self.obstacles)

    def segments_free(self, a: np.ndarray, b: np.ndarray, margin: float) -> np.ndarray:
        """Whether the whole segment a -> b keeps a clearance above margin, decided exactly
        (no sampling) where exact_segments holds. a, b: (N, dim) unit coords -> (N,) bool."""
        if not self.exact_segments:
            raise NotImplementedError("an obstacle kind of this scene has no exact segment test")
        a = np.asarray(a, dtype=np.float64).reshape(-1, self.dim)
        b = np.asarray(b, dtype=np.float64).reshape(-1, self.dim)
        # the walls bound a box, which is convex: the segment keeps off them if its ends do
        free = all_columns((np.minimum(a, b) > self._ulo + margin) & (np.maximum(a, b) < self._uhi - margin))
        if self.obstacles:
            idx = None if free.all() else np.nonzero(free)[0]
            ua, ub = (a, b) if idx is None else (a[idx], b[idx])
            xa, xb = ua * self._scale + self._center, ub * self._scale + self._center
            ok = self.obstacles[0].segments_free(xa, xb, margin * self._scale)
            for ob in self.obstacles[1:]:
                ok &= ob.segments_free(xa, xb, margin * self._scale)
            if idx is None:
                return ok
            free[idx] = ok
        return free

    def is_free(self, u: np.ndarray) -> np.ndarray:
        """Exact occupancy test, cheaper than the clearance where the obstacle kind allows
        (pixel lookup for images). u: (N, dim) unit coords -> (N,) bool (strictly inside the
        bounds and in no obstacle)."""
        u = np.asarray(u, dtype=np.float64).reshape(-1, self.dim)
        free = np.all((u > self._ulo) & (u < self._uhi), axis=1)
        if self.obstacles and free.any():
            x = self.from_unit(u)
            for ob in self.obstacles:
                inside = getattr(ob, "inside", None)
                free &= ~inside(x) if inside is not None else ob.exact_distance(x) > 0
        return free

    def surface_samples(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """About n obstacle-surface points in unit coordinates, shared among obstacles by count."""
        if not self.obstacles:
            return np.zeros((0, self.dim))
        per = max(1, n // len(self.obstacles))
        pts = [ob.surface_samples(per, rng) for ob in self.obstacles]
        return self.to_unit(np.concatenate(pts, axis=0))

    def sample_free(self, n: int, rng: np.random.Generator, margin: float = 0.0) -> np.ndarray:
        """n uniform collision-free points (exact clearance > margin), unit coordinates."""
        return sample_free_uniform(self.unit_lower, self.unit_upper, self.exact_clearance, n, rng, margin)
