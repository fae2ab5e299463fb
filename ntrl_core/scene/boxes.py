"""Boxes: M axis-aligned or rotated boxes with an exact, vectorised signed distance."""
from __future__ import annotations

import itertools

import numpy as np
import torch
from torch import Tensor

from .base import SceneError, all_columns
from .segments import segments_clear_of_boxes

#: (points x boxes) elements per chunk of exact_distance
_CHUNK_ELEMS = 1 << 16
#: exact_distance uses the candidate grid from this many (points x boxes) pairs and boxes on
_GRID_MIN_PAIRS = 3000
_GRID_MIN_BOXES = 8
#: cells of the candidate grid along the longest axis of the boxes' extent
_GRID_CELLS = 24
#: exact_distance of at most this many points takes one (points, dim, boxes) array: 0.5-0.8x the
#: time of the per-axis loop for 1-36 points among 10-37 boxes, level at 64 (docs/RESULTS.md 2q)
_SMALL_POINTS = 48


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternions [x, y, z, w] (M, 4) -> rotation matrices (M, 3, 3) (box frame -> world)."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    x, y, z, w = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def _safe_norm(v: Tensor) -> Tensor:
    """|v| over the last axis with a zero (not NaN) gradient at v = 0."""
    return torch.sqrt((v * v).sum(-1).clamp_min(torch.finfo(v.dtype).tiny))


class Boxes:
    """M boxes in scene units. center: (M, dim), size: full edge lengths (M, dim).

    Rotation (optional): 3D ``quaternion`` (M, 4) as [x, y, z, w]; 2D ``angle`` (M,) radians or a
    ``quaternion`` about z ([0, 0, z, w]). The signed distance is the exact box SDF in each box's
    frame, min over boxes: exact both in torch (``distance``) and in numpy (``exact_distance``).
    """

    #: distance() equals exact_distance() (see the Obstacle protocol)
    torch_exact = True

    def __init__(
        self,
        center,
        size,
        quaternion=None,
        angle=None,
    ) -> None:
        c = np.asarray(center, dtype=np.float64)
        s = np.asarray(size, dtype=np.float64)
        if c.ndim == 1:
            c, s = c[None], s.reshape(1, -1)
        if c.ndim != 2 or c.shape[1] not in (2, 3) or s.shape != c.shape:
            raise SceneError(
                f"boxes: center and size must both be (M, 2) or (M, 3), got {c.shape}, {s.shape}"
            )
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(s))):
            raise SceneError("boxes: center and size must be finite numbers")
        if np.any(s <= 0):
            raise SceneError("boxes: every size entry must be positive")
        self.dim = int(c.shape[1])
        m = len(c)
        self.center = c
        self.size = s
        rot = np.broadcast_to(np.eye(self.dim), (m, self.dim, self.dim)).copy()
        if quaternion is not None and angle is not None:
            raise SceneError("boxes: give either quaternion or angle, not both")
        if quaternion is not None:
            q = np.asarray(quaternion, dtype=np.float64).reshape(-1, 4)
            if len(q) != m:
                raise SceneError(f"boxes: {len(q)} quaternions for {m} boxes")
            n = np.linalg.norm(q, axis=1)
            if not np.all(np.isfinite(q)) or np.any(np.abs(n - 1) > 1e-3):
                raise SceneError("boxes: quaternions must be unit length [x, y, z, w]")
            q = q / n[:, None]
            r3 = quaternion_to_matrix(q)
            if self.dim == 2:
                if np.any(np.abs(q[:, :2]) > 1e-6):
                    raise SceneError("boxes: a 2D box quaternion must be a rotation about z ([0, 0, z, w])")
                rot = r3[:, :2, :2]
            else:
                rot = r3
        elif angle is not None:
            if self.dim != 2:
                raise SceneError("boxes: angle is for 2D boxes; use a quaternion in 3D")
            a = np.asarray(angle, dtype=np.float64).reshape(-1)
            if len(a) != m or not np.all(np.isfinite(a)):
                raise SceneError(f"boxes: need {m} finite angles")
            ca, sa = np.cos(a), np.sin(a)
            rot = np.stack([np.stack([ca, -sa], -1), np.stack([sa, ca], -1)], axis=1)
        #: (M, dim, dim), columns = box axes in world coordinates
        self.rotation = rot
        self.rotated = not np.allclose(rot, np.eye(self.dim))
        #: (B, M, dim) elements per no-grad chunk: cache-sized chunks are fastest on an idle CPU,
        #: few large ones are safer on a loaded one (each op is a parallel region)
        self.chunk_elems = 1 << 22
        self._cache: dict = {}

    def __len__(self) -> int:
        return len(self.center)

    def quaternions(self) -> np.ndarray:
        """(M, 4) [x, y, z, w] of each box's rotation (about z in 2D)."""
        r = self.rotation
        if self.dim == 2:
            half = 0.5 * np.arctan2(r[:, 1, 0], r[:, 0, 0])
            z = np.zeros_like(half)
            return np.stack([z, z, np.sin(half), np.cos(half)], -1)
        out = np.empty((len(r), 4))
        for i, m in enumerate(r):  # Shepperd's method, branch on the largest diagonal term
            t = np.trace(m)
            if t > 0:
                s = 2 * np.sqrt(1 + t)
                out[i] = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
            else:
                k = int(np.argmax(np.diag(m)))
                j, l_ = (k + 1) % 3, (k + 2) % 3
                s = 2 * np.sqrt(1 + m[k, k] - m[j, j] - m[l_, l_])
                v = np.empty(4)
                v[k] = s / 4
                v[j] = (m[j, k] + m[k, j]) / s
                v[l_] = (m[l_, k] + m[k, l_]) / s
                v[3] = (m[l_, j] - m[j, l_]) / s
                out[i] = v
        return out * np.where(out[:, 3:4] < 0, -1.0, 1.0)

    def _tensors(self, dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
        key = (dtype, device)
        if key not in self._cache:
            self._cache[key] = tuple(
                torch.as_tensor(a, dtype=dtype, device=device)
                for a in (self.center, 0.5 * self.size, self.rotation)
            )
        return self._cache[key]

    def distance_per_box(self, x: Tensor) -> Tensor:
        """Signed distance to each box. x: (B, dim) -> (B, M). Differentiable in x."""
        c, h, r = self._tensors(x.dtype, x.device)
        q = self._local(x, c, r).abs() - h
        return _safe_norm(q.clamp_min(0)) + q.amax(-1).clamp_max(0)

    def distance(self, x: Tensor) -> Tensor:
        """Signed distance, min over boxes. x: (B, dim) -> (B,). Exact, differentiable in x.

        The nearest box is picked without grad (chunked, in place: cache friendly), then only its
        SDF is evaluated with grad, so the backward pass is (B, dim), not (B, M, dim).
        """
        c, h, r = self._tensors(x.dtype, x.device)
        with torch.no_grad():
            xd = x.detach()
            best = torch.empty(len(x), dtype=torch.long, device=x.device)
            step = max(1, self.chunk_elems // (len(self) * self.dim))
            for i in range(0, len(x), step):
                q = self._local(xd[i : i + step], c, r).abs_().sub_(h)
                inside = q.amax(-1).clamp_max_(0)
                best[i : i + step] = q.clamp_min_(0).square_().sum(-1).sqrt_().add_(inside).argmin(-1)
        local = x - c[best]
        if self.rotated:
            local = (local[:, :, None] * r[best]).sum(1)
        q = local.abs() - h[best]
        return _safe_norm(q.clamp_min(0)) + q.amax(-1).clamp_max(0)

    def _local(self, x: Tensor, c: Tensor, r: Tensor) -> Tensor:
        """Box-frame coordinates R^T (x - c). x: (B, dim) -> (B, M, dim)."""
        m, d = c.shape
        if self.rotated:  # x R - c R: one (B, dim) x (dim, M dim) matmul
            off = torch.einsum("md,mde->me", c, r)
            return (x @ r.permute(1, 0, 2).reshape(d, m * d)).view(-1, m, d) - off
        return x[:, None, :] - c[None]

    def exact_distance(self, x: np.ndarray) -> np.ndarray:
        """Exact signed distance in float64. x: (N, dim) -> (N,).

        Batches of many points against many boxes go through a grid of candidate boxes
        (``_CandidateGrid``): each point meets only the boxes that can be nearest to its cell.
        """
        x = np.asarray(x, dtype=np.float64).reshape(-1, self.dim)
        if len(x) * len(self) >= _GRID_MIN_PAIRS and len(self) >= _GRID_MIN_BOXES:
            grid = self._cache.get("grid")
            if grid is None:
                grid = self._cache["grid"] = _CandidateGrid(self)
            inside = grid.covers(x)
            if inside.all():
                return grid.distance(x)
            out = np.empty(len(x))
            out[inside] = grid.distance(x[inside])
            out[~inside] = self._all_boxes(x[~inside])
            return out
        return self._all_boxes(x)

    def _all_boxes(self, x: np.ndarray) -> np.ndarray:
        """exact_distance against every box. x: (N, dim) float64 -> (N,)."""
        if len(x) <= _SMALL_POINTS:
            return self._few_points(x)
        out = np.empty(len(x))
        axes, off, half = self._axis_frames()
        # one contiguous (n, M) array per box axis, not an (n, M, dim) one: its last-axis slices
        # and reductions are strided and 1.4-3.6x slower (docs/RESULTS.md 2g)
        step = max(1, _CHUNK_ELEMS // len(self))
        for i in range(0, len(x), step):
            xs = x[i : i + step]
            for k in range(self.dim):
                q = xs @ axes[k]  # box-frame coordinate k of every point, (n, M)
                q -= off[k]
                np.abs(q, out=q)
                q -= half[k]
                if k == 0:
                    top = q.copy()
                    sq = np.square(np.maximum(q, 0, out=q), out=q)
                else:
                    np.maximum(top, q, out=top)
                    np.maximum(q, 0, out=q)
                    q *= q
                    sq += q
            np.sqrt(sq, out=sq)
            sq += np.minimum(top, 0, out=top)
            out[i : i + step] = sq.min(-1)
        return out

    def _few_points(self, x: np.ndarray) -> np.ndarray:
        """_all_boxes for a few points: one (n, dim, M) array of box-frame coordinates, since at
        a few points the per-axis loop's fixed cost of ~30 numpy calls is most of its time."""
        f = self._cache.get("few")
        if f is None:  # (dim, dim M) axes, (dim, M) offsets and half sizes
            axes, off, half = self._axis_frames()
            f = self._cache["few"] = (np.ascontiguousarray(np.concatenate(axes, axis=1)), np.stack(off),
                                      np.stack(half), np.ascontiguousarray(self.center.T))
        ax, off, half, ct = f
        if self.rotated:
            q = (x @ ax).reshape(len(x), self.dim, len(self))
            q -= off
        else:
            q = x[:, :, None] - ct
        np.abs(q, out=q)
        q -= half
        top = q.max(axis=1)  # (n, M)
        np.maximum(q, 0, out=q)
        q *= q
        d = q.sum(axis=1)
        np.sqrt(d, out=d)
        d += np.minimum(top, 0, out=top)
        return d.min(axis=1)

    def segments_free(self, a: np.ndarray, b: np.ndarray, margin: float) -> np.ndarray:
        """Whether each segment a -> b stays farther than margin from every box, decided exactly
        (no sampling; scene/segments.py). a, b: (N, dim) scene units -> (N,) bool."""
        a = np.asarray(a, dtype=np.float64).reshape(-1, self.dim)
        b = np.asarray(b, dtype=np.float64).reshape(-1, self.dim)
        out = np.empty(len(a), dtype=bool)
        axes, off, half = self._axis_frames()
        slab = self._cache.get("slab")
        if slab is None:  # (dim, 1, M) half sizes and offsets
            slab = self._cache["slab"] = (np.stack(half)[:, None, :], np.stack(off)[:, None, :])
        step = max(1, _CHUNK_ELEMS // len(self))
        for i in range(0, len(a), step):
            pa, pb = a[i : i + step], b[i : i + step]
            # box-frame coordinates of a (dim, n, M) and of b - a (dim, n, M or 1)
            if self.rotated:
                ca = np.stack([pa @ axes[k] - off[k] for k in range(self.dim)])
                d = np.stack([(pb - pa) @ axes[k] for k in range(self.dim)])
            else:
                ca = pa.T[:, :, None] - slab[1]
                d = (pb - pa).T[:, :, None]
            out[i : i + step] = segments_clear_of_boxes(ca, d, slab[0], margin, np.arange(len(pa))[:, None], len(pa))
        return out

    def _all_boxes_one(self, i: int, x: np.ndarray) -> np.ndarray:
        """Exact signed distance to box i alone. x: (N, dim) -> (N,)."""
        q = np.abs((x - self.center[i]) @ self.rotation[i]) - 0.5 * self.size[i]
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)

    def _axis_frames(self) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
        """Per box axis k: (dim, M) directions, (M,) offsets and (M,) half sizes, so that the
        box-frame coordinate k of points x (N, dim) is x @ axes[k] - off[k]."""
        f = self._cache.get("frames")
        if f is None:
            r = self.rotation
            off = np.einsum("md,mde->me", self.center, r)
            f = ([np.ascontiguousarray(r[:, :, k].T) for k in range(self.dim)],
                 [np.ascontiguousarray(off[:, k]) for k in range(self.dim)],
                 [np.ascontiguousarray(0.5 * self.size[:, k]) for k in range(self.dim)])
            self._cache["frames"] = f
        return f

    def inside(self, x: np.ndarray) -> np.ndarray:
        """Whether each point lies inside some box (closed boxes). x: (N, dim) -> (N,) bool."""
        return self.exact_distance(x) <= 0

    def corners(self) -> np.ndarray:
        """World coordinates of every box corner: (M, 2**dim, dim)."""
        signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * self.dim, indexing="ij")).reshape(self.dim, -1).T
        local = signs[None] * (0.5 * self.size)[:, None, :]
        return self.center[:, None, :] + np.einsum("mke,mde->mkd", local, self.rotation)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        k = self.corners().reshape(-1, self.dim)
        return k.min(0), k.max(0)

    def surface_samples(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n points uniform (by area / length) on the box surfaces: (n, dim)."""
        d = self.dim
        # faces: (box, axis, side); area of a face normal to axis a = prod of the other sizes
        area = np.stack([np.prod(np.delete(self.size, a, axis=1), axis=1) for a in range(d)], 1)
        w = np.repeat(area[:, :, None], 2, axis=2).reshape(-1)
        pick = rng.choice(len(w), size=n, p=w / w.sum())
        box, rest = np.divmod(pick, 2 * d)
        axis, side = np.divmod(rest, 2)
        u = rng.uniform(-0.5, 0.5, size=(n, d))
        u[np.arange(n), axis] = np.where(side == 1, 0.5, -0.5)
        local = u * self.size[box]
        return self.center[box] + np.einsum("ne,nde->nd", local, self.rotation[box])


class _CandidateGrid:
    """For each cell of a grid over the boxes (and a margin around them), the boxes that can be
    the nearest one to some point of the cell; exact_distance then evaluates each point only
    against its cell's boxes (indoors 2-3 of 26-37 on average).

    Exact: a box b with lower bound lb(C, b) (the distance from cell C to b's bounding box, or
    -inf if they touch) above U(C) = min over boxes of the largest SDF on C (the max over C's
    corners: a box's SDF is convex) cannot be nearest anywhere in C, since there every point has
    a box at distance <= U(C).
    """

    def __init__(self, boxes: Boxes) -> None:
        d = boxes.dim
        k = boxes.corners()
        blo, bhi = k.min(axis=1), k.max(axis=1)  # (M, dim) bounding boxes
        lo, hi = blo.min(axis=0), bhi.max(axis=0)
        pad = 0.25 * (hi - lo).max()
        lo, hi = lo - pad, hi + pad
        size = (hi - lo).max() / _GRID_CELLS
        n = np.maximum(1, np.ceil((hi - lo) / size - 1e-9).astype(np.intp))
        self.lo, self.inv, self.n = lo, 1.0 / size, n
        self.hi = lo + n * size
        self.strides = np.array([int(np.prod(n[j + 1:])) for j in range(d)], dtype=np.intp)
        nodes = np.stack(np.meshgrid(*[lo[j] + size * np.arange(n[j] + 1) for j in range(d)], indexing="ij"),
                         -1).reshape(-1, d)
        corners = list(itertools.product((0, 1), repeat=d))
        U = np.full(tuple(n), np.inf)
        for i in range(len(boxes)):  # box by box: memory stays at a few grid-sized arrays
            sd = boxes._all_boxes_one(i, nodes).reshape(tuple(n + 1))
            ub = sd[tuple(slice(0, n[j]) for j in range(d))]
            for corner in corners[1:]:
                ub = np.maximum(ub, sd[tuple(slice(c, c + n[j]) for j, c in enumerate(corner))])
            np.minimum(U, ub, out=U)
        clo = np.stack(np.meshgrid(*[lo[j] + size * np.arange(n[j]) for j in range(d)], indexing="ij"), -1)
        cand = np.empty((U.size, len(boxes)), dtype=bool)
        for i in range(len(boxes)):
            gap = np.maximum(0.0, np.maximum(blo[i] - (clo + size), clo - bhi[i]))
            lb = np.sqrt(np.square(gap).sum(-1))
            lb[(gap == 0).all(-1)] = -np.inf  # the cell meets the box's bounding box
            cand[:, i] = (lb <= U).reshape(-1)
        self.count = cand.sum(axis=1).astype(np.intp)
        self.start = np.concatenate([[0], np.cumsum(self.count)[:-1]]).astype(np.intp)
        self.boxes = np.nonzero(cand)[1].astype(np.intp)  # row-major: each cell's boxes in turn
        self.center_t = [np.ascontiguousarray(boxes.center[:, j]) for j in range(d)]
        self.half_t = [np.ascontiguousarray(0.5 * boxes.size[:, j]) for j in range(d)]
        #: rotation_t[j][k]: (M,) entries R[j, k] of every box (None: axis-aligned)
        self.rotation_t = ([[np.ascontiguousarray(boxes.rotation[:, j, k]) for k in range(d)] for j in range(d)]
                           if boxes.rotated else None)

    def covers(self, x: np.ndarray) -> np.ndarray:
        """(N,) bool: the points lie in the grid."""
        return all_columns((x >= self.lo) & (x < self.hi))

    def distance(self, x: np.ndarray) -> np.ndarray:
        """Exact signed distance of points inside the grid. x: (N, dim) -> (N,)."""
        cell = (np.minimum(((x - self.lo) * self.inv).astype(np.intp), self.n - 1)) @ self.strides
        cnt = self.count[cell]
        first = np.cumsum(cnt) - cnt  # each point's first pair
        pt = np.repeat(np.arange(len(x)), cnt)
        box = self.boxes[np.repeat(self.start[cell] - first, cnt) + np.arange(len(pt))]
        # one 1-D array per axis: gathers and reductions over (pairs, dim) arrays are 5-20x slower
        rel = [x[:, j].take(pt) - self.center_t[j].take(box) for j in range(len(self.center_t))]
        d = top = None
        for k in range(len(rel)):
            if self.rotation_t is None:
                q = np.abs(rel[k])
            else:
                q = rel[0] * self.rotation_t[0][k].take(box)
                for j in range(1, len(rel)):
                    q += rel[j] * self.rotation_t[j][k].take(box)
                np.abs(q, out=q)
            q -= self.half_t[k].take(box)
            top = q.copy() if top is None else np.maximum(top, q, out=top)
            np.maximum(q, 0, out=q)
            q *= q
            d = q if d is None else np.add(d, q, out=d)
        np.sqrt(d, out=d)
        d += np.minimum(top, 0, out=top)
        return np.minimum.reduceat(d, first)
