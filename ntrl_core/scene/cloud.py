"""PointCloud: obstacle points, each a ball of radius r; distance = nearest point distance - r."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from .base import SceneError, query_workers


def load_points(path: str | Path) -> np.ndarray:
    """Points (N, dim) from a .npy array or a .ply point cloud / mesh vertices (float64)."""
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"points file not found: {path}")
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            pts = np.load(path, allow_pickle=False)
        elif suffix == ".ply":
            import trimesh

            geom = trimesh.load(path, process=False)
            pts = getattr(geom, "vertices", None)
            if pts is None:
                raise SceneError(f"points file {path} holds no vertices")
        else:
            raise SceneError(f"points file {path}: expected .npy or .ply")
    except SceneError:
        raise
    except Exception as e:  # numpy/trimesh raise many kinds on a corrupt file
        raise SceneError(f"cannot read points file {path}: {e}") from None
    return np.asarray(pts, dtype=np.float64)


class PointCloud:
    """Obstacle points (N, dim), each a ball of radius ``radius`` (scene units).

    radius None: 0.5 x the median nearest-neighbour spacing, so neighbouring balls about touch.
    ``distance`` and ``exact_distance`` are both exact (|x - p_nearest| - r); the nearest point is
    found by a KD-tree without grad and the norm is taken in torch for the gradient.
    """

    #: distance() equals exact_distance() (see the Obstacle protocol)
    torch_exact = True

    def __init__(self, points, radius: float | None = None) -> None:
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] not in (2, 3) or len(p) == 0:
            raise SceneError(f"points must be a non-empty (N, 2) or (N, 3) array, got shape {p.shape}")
        if not np.all(np.isfinite(p)):
            raise SceneError("points contain NaN or infinite values")
        self.dim = int(p.shape[1])
        self.points = p
        self.tree = cKDTree(p)
        if radius is None:
            if len(p) > 1:
                d, _ = self.tree.query(p, k=2, workers=query_workers(len(p)))
                radius = 0.5 * float(np.median(d[:, 1]))
            else:
                radius = 0.0
        radius = float(radius)
        if not np.isfinite(radius) or radius < 0:
            raise SceneError(f"point_radius must be a non-negative number, got {radius}")
        self.radius = radius
        self.source: Path | None = None
        self._cache: dict = {}

    @classmethod
    def from_file(cls, path: str | Path, radius: float | None = None) -> PointCloud:
        ob = cls(load_points(path), radius)
        ob.source = Path(path)
        return ob

    def _points_t(self, dtype: torch.dtype, device: torch.device) -> Tensor:
        key = (dtype, device)
        if key not in self._cache:
            self._cache[key] = torch.as_tensor(self.points, dtype=dtype, device=device)
        return self._cache[key]

    def distance(self, x: Tensor) -> Tensor:
        """x: (B, dim) -> (B,) signed distance |x - p| - r, differentiable in x."""
        with torch.no_grad():
            _, i = self.tree.query(x.detach().to("cpu", torch.float64).numpy(), k=1, workers=query_workers(len(x)))
        p = self._points_t(x.dtype, x.device)[torch.as_tensor(i, device=x.device)]
        v = x - p
        return torch.sqrt((v * v).sum(-1).clamp_min(torch.finfo(x.dtype).tiny)) - self.radius

    def exact_distance(self, x: np.ndarray) -> np.ndarray:
        """x: (N, dim) -> (N,) float64."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, self.dim)
        d, _ = self.tree.query(x, k=1, workers=query_workers(len(x)))
        return d - self.radius

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.points.min(0) - self.radius, self.points.max(0) + self.radius

    def surface_samples(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n points: random cloud points pushed out by r in a random direction. (n, dim)."""
        k = rng.integers(0, len(self.points), size=n)
        u = rng.normal(size=(n, self.dim))
        u /= np.linalg.norm(u, axis=1, keepdims=True).clip(1e-12)
        return self.points[k] + self.radius * u
