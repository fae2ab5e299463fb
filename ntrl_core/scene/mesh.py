"""TriangleMesh: 3D triangle-mesh obstacles (trimesh for loading; distances in numpy / torch).

exact_distance (numpy, float64) is exact: a KD-tree over triangle centroids proposes the k nearest
triangles, the exact point-triangle distance (Ericson's closest-point regions) is taken to each,
and the result is certified (any triangle not proposed is at least d_k - rho_max away, rho = the
largest centroid-to-vertex radius), else k grows; no rtree/embree/fcl needed.

Sign: negative inside for watertight meshes, from the generalised winding number (solid angles,
numpy, O(N F), chunked); |w| > 1/2 = inside, so a globally inverted orientation is harmless.
Meshes that are not watertight get the unsigned distance.

distance (torch): the nearest of ~n_samples surface points laid on a barycentric grid in every
triangle (the nearest found without grad, |x - p| in torch). Every surface point is within
``sample_spacing`` (the longest grid sub-edge) of a sample, so the unsigned error is in
[0, sample_spacing]: it never under-estimates the clearance (before the sign).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from .base import SceneError, query_workers

_K0 = 16


def closest_point_on_triangles(
    p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Closest points on triangles (a, b, c) to points p; all (..., 3), broadcast.

    -> (closest points (..., 3), feature (...) int: 0 face, 1 edge AB, 2 edge BC, 3 edge CA,
    4 vertex A, 5 vertex B, 6 vertex C) -- Ericson's Voronoi-region tests.
    """
    ab, ac = b - a, c - a
    ap, bp, cp = p - a, p - b, p - c

    def dot(u, v):
        return (u * v).sum(-1)

    d1, d2 = dot(ab, ap), dot(ac, ap)
    d3, d4 = dot(ab, bp), dot(ac, bp)
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    shape = np.broadcast_shapes(p.shape, a.shape, b.shape, c.shape)
    feat = np.zeros(shape[:-1], dtype=np.int8)
    with np.errstate(divide="ignore", invalid="ignore"):
        den = va + vb + vc
        v = np.where(den != 0, vb / den, 0.0)
        w = np.where(den != 0, vc / den, 0.0)
        out = np.broadcast_to(a + ab * v[..., None] + ac * w[..., None], shape)  # face interior
        # lowest priority first, so the earlier of Ericson's tests win
        cases = [
            ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), 2, b, c - b, (d4 - d3) / ((d4 - d3) + (d5 - d6))),
            ((vb <= 0) & (d2 >= 0) & (d6 <= 0), 3, a, ac, d2 / (d2 - d6)),
            ((d6 >= 0) & (d5 <= d6), 6, c, 0 * ab, 0 * d1),
            ((vc <= 0) & (d1 >= 0) & (d3 <= 0), 1, a, ab, d1 / (d1 - d3)),
            ((d3 >= 0) & (d4 <= d3), 5, b, 0 * ab, 0 * d1),
            ((d1 <= 0) & (d2 <= 0), 4, a, 0 * ab, 0 * d1),
        ]
        for m, code, base, direc, t in cases:
            out = np.where(m[..., None], base + direc * np.nan_to_num(t)[..., None], out)
            feat = np.where(m, np.int8(code), feat)
    return out, feat


def winding_number(x: np.ndarray, tri: np.ndarray, chunk: int = 1 << 22) -> np.ndarray:
    """Generalised winding number of closed triangles tri (F, 3, 3) at points x (N, 3) -> (N,)."""
    out = np.empty(len(x))
    rows = max(1, chunk // max(1, len(tri)))
    for i in range(0, len(x), rows):
        v = tri[None] - x[i : i + rows, None, None, :]  # (n, F, 3, 3)
        la = np.linalg.norm(v, axis=-1)
        a, b, c = v[:, :, 0], v[:, :, 1], v[:, :, 2]
        num = np.einsum("nfk,nfk->nf", a, np.cross(b, c))
        den = (
            la[..., 0] * la[..., 1] * la[..., 2]
            + (a * b).sum(-1) * la[..., 2]
            + (b * c).sum(-1) * la[..., 0]
            + (c * a).sum(-1) * la[..., 1]
        )
        out[i : i + rows] = np.arctan2(num, den).sum(-1) / (2 * np.pi)
    return out


class TriangleMesh:
    """Triangle-mesh obstacle in 3D. vertices: (V, 3), faces: (F, 3) int."""

    dim = 3

    def __init__(self, vertices, faces, n_samples: int = 100_000, torch_mode: str = "samples") -> None:
        import trimesh

        if torch_mode not in ("samples", "exact"):
            raise SceneError(f"mesh: torch_mode must be 'samples' or 'exact', got {torch_mode!r}")
        #: "samples": distance() uses the nearest surface sample; "exact": the exact closest point
        self.torch_mode = torch_mode
        #: KD-tree eps for the sample query in distance(): > 0 is faster far from the surface, at
        #: an extra error of up to eps * d (the clipped speed field rarely needs far accuracy)
        self.query_eps = 0.0

        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
            raise SceneError(f"mesh: vertices must be (V, 3) with V >= 3, got shape {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise SceneError(f"mesh: needs triangle faces (F, 3), got shape {f.shape}")
        if not np.all(np.isfinite(v)):
            raise SceneError("mesh: vertices contain NaN or infinite values")
        if not np.issubdtype(f.dtype, np.integer) or f.min() < 0 or f.max() >= len(v):
            raise SceneError("mesh: face indices must be integers indexing the vertices")
        m = trimesh.Trimesh(v, f.astype(np.int64), process=True)
        m.update_faces(m.nondegenerate_faces())
        m.remove_unreferenced_vertices()
        if len(m.faces) == 0:
            raise SceneError("mesh: all faces are degenerate (zero area)")
        self.watertight = bool(m.is_watertight and m.is_winding_consistent)
        if self.watertight and m.volume < 0:
            m.invert()  # make the normals point outwards
        self.mesh = m
        self.triangles = np.asarray(m.triangles, dtype=np.float64)  # (F, 3, 3)
        self.area = np.asarray(m.area_faces, dtype=np.float64)
        self.source: Path | None = None
        # angle-weighted pseudo-normals (Baerentzen & Aanaes): the sign of (x - q) . n at the
        # closest feature (face, edge or vertex) is exact for a closed, consistently oriented mesh
        fn = np.asarray(m.face_normals, dtype=np.float64)
        vn = np.zeros((len(m.vertices), 3))
        np.add.at(vn, m.faces.reshape(-1), (m.face_angles[:, :, None] * fn[:, None, :]).reshape(-1, 3))
        en = np.zeros((len(m.edges_unique), 3))
        np.add.at(en, m.faces_unique_edges.reshape(-1), np.repeat(fn, 3, axis=0))
        # per face, per feature code (see closest_point_on_triangles): (F, 7, 3)
        fe = m.faces_unique_edges
        self._feat_normal = np.stack(
            [fn, en[fe[:, 0]], en[fe[:, 1]], en[fe[:, 2]]] + [vn[m.faces[:, i]] for i in range(3)],
            axis=1,
        )
        self._cen = self.triangles.mean(1)
        self._rho_t = np.linalg.norm(self.triangles - self._cen[:, None], axis=-1).max(1)
        level = np.floor(np.log2(self._rho_t.max() / np.maximum(self._rho_t, 1e-300))).astype(np.int64)
        level = np.minimum(level, 12)  # the last bucket takes all the tiny triangles
        self._buckets, self._bucket_rho = [], []
        for lv in np.unique(level):
            tids = np.nonzero(level == lv)[0]
            self._buckets.append((cKDTree(self._cen[tids]), tids))
            self._bucket_rho.append(float(self._rho_t[tids].max()))
        self.samples, self._sample_normal, self.sample_spacing = self._grid_samples(n_samples)
        self._sample_tree = cKDTree(self.samples)
        self._cache: dict = {}

    @classmethod
    def from_file(
        cls, path: str | Path, n_samples: int = 100_000, torch_mode: str = "samples"
    ) -> TriangleMesh:
        """Load .obj / .stl / .ply / anything trimesh reads as a triangle mesh."""
        import trimesh

        path = Path(path)
        if not path.is_file():
            raise SceneError(f"mesh file not found: {path}")
        try:
            m = trimesh.load(path, force="mesh", process=True)
        except Exception as e:  # trimesh raises many kinds on a bad file
            raise SceneError(f"cannot load mesh {path}: {e}") from None
        faces = getattr(m, "faces", None)
        if faces is None or len(faces) == 0:
            raise SceneError(f"mesh {path} has no triangle faces")
        ob = cls(m.vertices, m.faces, n_samples=n_samples, torch_mode=torch_mode)
        ob.source = path
        return ob

    # --- samples for the torch distance ------------------------------------------------------
    def _grid_samples(self, n: int) -> tuple[np.ndarray, np.ndarray, float]:
        """Barycentric grid points in every triangle, about n in all.

        -> (points (S, 3), pseudo-normal of the feature each lies on (S, 3), spacing bound).
        """
        tri = self.triangles
        edges = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2]], 1)
        longest = np.linalg.norm(edges, axis=-1).max(1)

        def count(h: float) -> tuple[np.ndarray, int]:
            k = np.maximum(1, np.ceil(longest / h)).astype(np.int64)
            return k, int(((k + 1) * (k + 2) // 2).sum())

        lo, hi = 1e-9 * longest.max(), longest.max()
        for _ in range(60):  # bisect the spacing so the sample count is about n
            mid = np.sqrt(lo * hi)
            lo, hi = (mid, hi) if count(mid)[1] > n else (lo, mid)
        k, _ = count(hi)
        pts, nrm = [], []
        for kk in np.unique(k):
            i, j = np.meshgrid(np.arange(kk + 1), np.arange(kk + 1), indexing="ij")
            sel = (i + j) <= kk
            i, j = i[sel], j[sel]  # weights of vertex B and C
            code = np.zeros(len(i), dtype=np.int64)
            code[j == 0] = 1
            code[i + j == kk] = 2
            code[i == 0] = 3
            code[(i == 0) & (j == 0)] = 4
            code[(i == kk)] = 5
            code[(j == kk)] = 6
            f = np.nonzero(k == kk)[0]
            t = tri[f]
            bi, bj = i / kk, j / kk
            pts.append(
                (t[:, None, 0] + bi[None, :, None] * (t[:, None, 1] - t[:, None, 0])
                 + bj[None, :, None] * (t[:, None, 2] - t[:, None, 0])).reshape(-1, 3)
            )
            nrm.append(self._feat_normal[f][:, code].reshape(-1, 3))
        pts, first = np.unique(np.concatenate(pts), axis=0, return_index=True)
        return pts, np.concatenate(nrm)[first], float((longest / k).max())

    # --- distances -------------------------------------------------------------------------
    def _candidates(self, xs: np.ndarray, radius: np.ndarray, j: int) -> tuple[np.ndarray, np.ndarray]:
        """(point index, triangle index) pairs with |x - c_t| - rho_t <= radius, bucket j."""
        tree, tids = self._buckets[j]
        lists = tree.query_ball_point(xs, radius + self._bucket_rho[j] + 1e-12, workers=query_workers(len(xs)))
        cnt = np.fromiter((len(li) for li in lists), dtype=np.int64, count=len(xs))
        loc = np.fromiter((t for li in lists for t in li), dtype=np.int64, count=int(cnt.sum()))
        pid, tid = np.repeat(np.arange(len(xs)), cnt), tids[loc]
        keep = np.linalg.norm(xs[pid] - self._cen[tid], axis=1) - self._rho_t[tid] <= radius[pid] + 1e-12
        return pid[keep], tid[keep]

    def closest(self, x: np.ndarray, chunk: int = 8192) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact closest surface points. x: (N, 3) -> (distance (N,), point (N, 3), pseudo-normal (N, 3)).

        Triangles are bucketed by their centroid-to-vertex radius rho_t (powers of two), one KD-tree
        of centroids per bucket. U = the exact distance to a few nearest-centroid triangles of each
        bucket bounds the answer from above; then every triangle with |x - c_t| - rho_t <= U (a ball
        query per bucket) is checked exactly, so none that can be closest is skipped.
        """
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        dist = np.empty(len(x))
        point = np.empty((len(x), 3))
        normal = np.empty((len(x), 3))
        for s in range(0, len(x), chunk):
            xs = x[s : s + chunk]
            seeds = []
            for tree, tids in self._buckets:
                _, ii = tree.query(xs, k=min(4, len(tids)), workers=query_workers(len(xs)))
                seeds.append(tids[ii.reshape(len(xs), -1)])
            seeds = np.concatenate(seeds, axis=1)
            t = self.triangles[seeds]
            q, _ = closest_point_on_triangles(xs[:, None], t[..., 0, :], t[..., 1, :], t[..., 2, :])
            u = np.linalg.norm(q - xs[:, None], axis=-1).min(1)
            pairs = [self._candidates(xs, u, j) for j in range(len(self._buckets))]
            pid = np.concatenate([p for p, _ in pairs])
            tid = np.concatenate([t for _, t in pairs])
            t = self.triangles[tid]
            q, feat = closest_point_on_triangles(xs[pid], t[:, 0], t[:, 1], t[:, 2])
            d = np.linalg.norm(xs[pid] - q, axis=1)
            order = np.lexsort((d, pid))  # per point, the nearest candidate first
            pid_o = pid[order]
            first = order[np.r_[True, pid_o[1:] != pid_o[:-1]]]
            dist[s : s + chunk] = d[first]
            point[s : s + chunk] = q[first]
            normal[s : s + chunk] = self._feat_normal[tid[first], feat[first]]
        return dist, point, normal

    def unsigned_distance(self, x: np.ndarray) -> np.ndarray:
        """Exact distance to the surface, float64. x: (N, 3) -> (N,)."""
        return self.closest(x)[0]

    def exact_distance(self, x: np.ndarray) -> np.ndarray:
        """Exact signed distance (unsigned for non-watertight meshes). x: (N, 3) -> (N,)."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        d, q, n = self.closest(x)
        if not self.watertight:
            return d
        return np.where(((x - q) * n).sum(-1) < 0, -d, d)

    def inside(self, x: np.ndarray) -> np.ndarray:
        """Strictly inside (watertight meshes; all False otherwise). x: (N, 3) -> (N,) bool."""
        return self.exact_distance(x) < 0

    @property
    def torch_exact(self) -> bool:
        """distance() equals exact_distance() (see the Obstacle protocol)."""
        return self.torch_mode == "exact"

    def distance(self, x: Tensor) -> Tensor:
        """Approximate signed distance, differentiable. x: (B, 3) -> (B,).

        |x - s| for the nearest surface sample s: in [d, d + sample_spacing] before the sign; the
        sign is that of (x - s) . n_s with n_s the pseudo-normal of the feature s lies on.
        """
        xn = x.detach().to("cpu", torch.float64).numpy()
        if self.torch_mode == "exact":  # exact closest point, detached: exact value and gradient
            _, p, n = self.closest(xn)
            pt = torch.as_tensor(p, dtype=x.dtype, device=x.device)
        else:
            _, i = self._sample_tree.query(xn, k=1, eps=self.query_eps, workers=query_workers(len(xn)))
            p, n = self.samples[i], self._sample_normal[i]
            key = (x.dtype, x.device)
            if key not in self._cache:
                self._cache[key] = torch.as_tensor(self.samples, dtype=x.dtype, device=x.device)
            pt = self._cache[key][torch.as_tensor(i, device=x.device)]
        v = x - pt
        d = torch.sqrt((v * v).sum(-1).clamp_min(torch.finfo(x.dtype).tiny))
        if self.watertight:
            out = ((xn - p) * n).sum(-1) < 0
            d = torch.where(torch.as_tensor(out, device=x.device), -d, d)
        return d

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        t = self.triangles.reshape(-1, 3)
        return t.min(0), t.max(0)

    def surface_samples(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n points uniform by area on the surface: (n, 3)."""
        f = rng.choice(len(self.triangles), size=n, p=self.area / self.area.sum())
        r1, r2 = np.sqrt(rng.uniform(size=(n, 1))), rng.uniform(size=(n, 1))
        t = self.triangles[f]
        return (1 - r1) * t[:, 0] + r1 * (1 - r2) * t[:, 1] + r1 * r2 * t[:, 2]
