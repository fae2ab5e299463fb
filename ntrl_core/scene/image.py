"""OccupancyImage: a 2D occupancy image over the bounds, with the exact signed distance of its pixels.

Geometry: the image covers [lower, upper] as one looks at it (top row at the upper y bound, first
column at the lower x bound); each pixel is a px x py rectangle (px = width / W, py = height / H,
not necessarily square). Obstacles are the union of the dark pixels' rectangles; everything else
in the plane (also outside the image) is free.

Signed distance: outside, the Euclidean distance to the nearest obstacle rectangle; inside, minus
the distance to the nearest free rectangle. The nearest point lies on an edge shared by an obstacle
and a free pixel (around a corner, the four pixels always contain such an edge-sharing pair), so
only *boundary* pixels are candidates. A KD-tree over their centres gives k nearest candidates;
since every rectangle lies within R = half its diagonal of its centre, any rectangle not returned
is at least (k-th centre distance - R) away: if the best rectangle found is closer, the answer is
certified exact, otherwise the query is repeated with a larger k. Exact for any pixel aspect ratio.
"""
from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from .base import SceneError, query_workers
from .segments import segments_clear_of_boxes

_K0 = 8


def _rect_distance(p: np.ndarray, c: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Distance from points p (..., 2) to axis-aligned rectangles centred at c (..., 2)."""
    q = np.maximum(np.abs(p - c) - half, 0.0)
    return np.sqrt((q * q).sum(-1))


class OccupancyImage:
    """Occupancy pixels (H, W) bool (True = obstacle, row 0 at the top) over 2D bounds."""

    #: distance() equals exact_distance() (see the Obstacle protocol)
    torch_exact = True

    dim = 2

    def __init__(self, occupied: np.ndarray, lower, upper) -> None:
        occ = np.asarray(occupied, dtype=bool)
        if occ.ndim != 2 or occ.shape[0] < 1 or occ.shape[1] < 1:
            raise SceneError(f"image: occupancy must be a 2D array, got shape {occ.shape}")
        self.occupied = occ
        self.lower = np.asarray(lower, dtype=np.float64).reshape(-1)
        self.upper = np.asarray(upper, dtype=np.float64).reshape(-1)
        if self.lower.shape != (2,) or self.upper.shape != (2,) or np.any(self.upper <= self.lower):
            raise SceneError("image: needs 2D bounds with upper > lower")
        h, w = occ.shape
        self.pixel = np.array([(self.upper[0] - self.lower[0]) / w, (self.upper[1] - self.lower[1]) / h])
        self.half = 0.5 * self.pixel
        self.radius = float(np.hypot(*self.half))  # every pixel lies within this of its centre
        pad = np.zeros((h + 2, w + 2), dtype=bool)
        pad[1:-1, 1:-1] = occ
        self._pad = pad
        nb_free = np.zeros_like(pad)
        nb_occ = np.zeros_like(pad)
        for sl_a, sl_b in (
            ((slice(1, None), slice(None)), (slice(None, -1), slice(None))),
            ((slice(None, -1), slice(None)), (slice(1, None), slice(None))),
            ((slice(None), slice(1, None)), (slice(None), slice(None, -1))),
            ((slice(None), slice(None, -1)), (slice(None), slice(1, None))),
        ):
            nb_free[sl_a] |= ~pad[sl_b]
            nb_occ[sl_a] |= pad[sl_b]
        self._obs_c = self._centres(np.argwhere(pad & nb_free))
        self._free_c = self._centres(np.argwhere(~pad & nb_occ))
        self._obs_tree = cKDTree(self._obs_c) if len(self._obs_c) else None
        self._free_tree = cKDTree(self._free_c) if len(self._free_c) else None
        #: the file it was loaded from, if any
        self.source: Path | None = None

    # --- construction ----------------------------------------------------------------------
    @classmethod
    def from_array(cls, gray: np.ndarray, lower, upper, threshold: float = 128) -> OccupancyImage:
        """Grayscale (H, W) or RGB(A) (H, W, C) 0..255 -> pixels darker than threshold are obstacles."""
        g = np.asarray(gray, dtype=np.float64)
        if g.ndim == 3:
            g = g[..., :3] @ np.array([0.299, 0.587, 0.114]) if g.shape[2] >= 3 else g[..., 0]
        return cls(g < threshold, lower, upper)

    @classmethod
    def from_file(cls, path: str | Path, lower, upper) -> OccupancyImage:
        """Load a PNG/any Pillow image; converted to grayscale, darker than 128 = obstacle."""
        from PIL import Image, UnidentifiedImageError

        path = Path(path)
        if not path.is_file():
            raise SceneError(f"image file not found: {path}")
        try:
            with Image.open(path) as im:
                if im.mode in ("RGBA", "LA") or "transparency" in im.info:
                    im = im.convert("RGBA")
                    bg = Image.new("RGBA", im.size, (255, 255, 255, 255))
                    im = Image.alpha_composite(bg, im)  # transparent pixels count as free
                g = np.asarray(im.convert("L"))
        except (UnidentifiedImageError, OSError, ValueError) as e:
            raise SceneError(f"cannot read image {path}: {e}") from None
        ob = cls(g < 128, lower, upper)
        ob.source = path
        return ob

    def to_gray(self) -> np.ndarray:
        """(H, W) uint8: 0 for obstacles, 255 for free (round-trips through from_array)."""
        return np.where(self.occupied, 0, 255).astype(np.uint8)

    # --- geometry ---------------------------------------------------------------------------
    def _centres(self, ij: np.ndarray) -> np.ndarray:
        """Padded (row, col) indices -> pixel centres in scene units, (K, 2)."""
        r, c = ij[:, 0] - 1, ij[:, 1] - 1
        x = self.lower[0] + (c + 0.5) * self.pixel[0]
        y = self.upper[1] - (r + 0.5) * self.pixel[1]
        return np.stack([x, y], -1).astype(np.float64)

    def inside(self, x: np.ndarray) -> np.ndarray:
        """Whether each point lies in an obstacle pixel. x: (N, 2) -> (N,) bool."""
        h, w = self.occupied.shape
        col = np.floor((x[:, 0] - self.lower[0]) / self.pixel[0])
        row = np.floor((self.upper[1] - x[:, 1]) / self.pixel[1])
        ok = (col >= 0) & (col < w) & (row >= 0) & (row < h) & np.isfinite(col) & np.isfinite(row)
        out = np.zeros(len(x), dtype=bool)
        out[ok] = self.occupied[row[ok].astype(np.int64), col[ok].astype(np.int64)]
        return out

    def _nearest(self, tree: cKDTree, centres: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Certified nearest rectangle among centres: (index (N,), distance (N,))."""
        n = len(centres)
        idx = np.zeros(len(p), dtype=np.int64)
        dist = np.zeros(len(p))
        todo = np.arange(len(p))
        k = min(_K0, n)
        while len(todo):
            dd, ii = tree.query(p[todo], k=k, workers=query_workers(len(todo)))
            if k == 1:
                dd, ii = dd[:, None], ii[:, None]
            rd = _rect_distance(p[todo, None, :], centres[ii], self.half)
            j = rd.argmin(1)
            rows = np.arange(len(todo))
            idx[todo], dist[todo] = ii[rows, j], rd[rows, j]
            if k == n:
                break
            ok = rd[rows, j] <= dd[:, -1] - self.radius
            todo = todo[~ok]
            k = min(4 * k, n)
        return idx, dist

    def _query(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """-> (inside (N,), nearest candidate centre (N, 2), signed distance (N,), valid (N,))."""
        ins = self.inside(x)
        c = np.zeros_like(x)
        d = np.full(len(x), np.inf)
        for mask, tree, cents, sign in (
            (~ins, self._obs_tree, self._obs_c, 1.0),
            (ins, self._free_tree, self._free_c, -1.0),
        ):
            if tree is None or not mask.any():
                continue
            i, dist = self._nearest(tree, cents, x[mask])
            c[mask] = cents[i]
            d[mask] = sign * dist
        return ins, c, d, np.isfinite(d)

    def exact_distance(self, x: np.ndarray) -> np.ndarray:
        """Exact signed distance in float64. x: (N, 2) -> (N,); +inf for an image with no obstacles."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, 2)
        return self._query(x)[2]

    def segments_free(self, a: np.ndarray, b: np.ndarray, margin: float) -> np.ndarray:
        """Whether each segment a -> b keeps more than margin from every obstacle pixel, decided
        exactly (scene/segments.py). a, b: (N, 2) scene units -> (N,) bool.

        A segment between two free points that comes within margin of the obstacles comes that
        close to a boundary pixel (the nearest obstacle point of a free point lies on one, as for
        the distance), so only the boundary pixels whose centres lie within half the segment's
        length plus margin plus R of its middle are tested.
        """
        a = np.asarray(a, dtype=np.float64).reshape(-1, 2)
        b = np.asarray(b, dtype=np.float64).reshape(-1, 2)
        # the ends, and points at half a pixel's spacing between them, in one pixel lookup: one
        # inside an obstacle blocks its segment (most blocked segments of a maze cross a wall)
        N = len(a)
        n = np.ceil(np.linalg.norm(b - a, axis=1) / (0.5 * self.pixel.min())).astype(np.intp)
        seg = np.repeat(np.arange(N), n)
        t = (np.arange(len(seg)) - np.repeat(np.cumsum(n) - n, n) + 0.5) / np.repeat(n, n)
        ins = self.inside(np.concatenate([a, b, a[seg] + t[:, None] * (b[seg] - a[seg])]))
        out = ~(ins[:N] | ins[N : 2 * N])
        out[seg[ins[2 * N :]]] = False
        if self._obs_tree is None:
            return out
        idx = np.nonzero(out)[0]
        if len(idx) == 0:
            return out
        a, b = a[idx], b[idx]
        r = 0.5 * np.linalg.norm(b - a, axis=1) + (self.radius + margin) * (1 + 1e-9) + 1e-12
        near = self._obs_tree.query_ball_point(0.5 * (a + b), r, workers=query_workers(len(idx)))
        counts = np.fromiter(map(len, near), dtype=np.intp, count=len(near))
        pix = np.fromiter(itertools.chain.from_iterable(near), dtype=np.intp, count=int(counts.sum()))
        seg = np.repeat(np.arange(len(idx)), counts)
        ca = (a[seg] - self._obs_c[pix]).T  # (2, pairs): the segments' starts in the pixels' frames
        out[idx] = segments_clear_of_boxes(ca, (b - a)[seg].T, self.half[:, None], margin, seg, len(idx))
        return out

    def distance(self, x: Tensor) -> Tensor:
        """Signed distance, exact and differentiable. x: (B, 2) -> (B,).

        The nearest pixel is found without grad; the point-to-rectangle formula is in torch, so
        the gradient is the exact one wherever the nearest rectangle is unique.
        """
        with torch.no_grad():
            xn = x.detach().to("cpu", torch.float64).numpy()
        ins, c, d, valid = self._query(xn)
        ct = torch.as_tensor(c, dtype=x.dtype, device=x.device)
        half = torch.as_tensor(self.half, dtype=x.dtype, device=x.device)
        sign = torch.as_tensor(np.where(ins, -1.0, 1.0), dtype=x.dtype, device=x.device)
        q = ((x - ct).abs() - half).clamp_min(0)
        out = sign * torch.sqrt((q * q).sum(-1).clamp_min(torch.finfo(x.dtype).tiny))
        if not valid.all():
            out = torch.where(torch.as_tensor(valid, device=x.device), out, torch.full_like(out, np.inf))
        return out

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounding box of the obstacle pixels (the image bounds if there are none)."""
        ij = np.argwhere(self.occupied)
        if len(ij) == 0:
            return self.lower.copy(), self.upper.copy()
        (r0, c0), (r1, c1) = ij.min(0), ij.max(0)
        px, py = self.pixel
        lo = np.array([self.lower[0] + c0 * px, self.upper[1] - (r1 + 1) * py])
        hi = np.array([self.lower[0] + (c1 + 1) * px, self.upper[1] - r0 * py])
        return lo, hi

    def boundary_segments(self) -> np.ndarray:
        """Edges between obstacle and free pixels: (K, 2, 2) segment end points, scene units."""
        p = self._pad
        x0, y1 = self.lower[0], self.upper[1]
        px, py = self.pixel
        i, j = np.nonzero(p[:-1, :] != p[1:, :])  # horizontal edge below padded row i
        y = y1 - i * py
        xa = x0 + (j - 1) * px
        hseg = np.stack([np.stack([xa, y], -1), np.stack([xa + px, y], -1)], 1)
        i, j = np.nonzero(p[:, :-1] != p[:, 1:])  # vertical edge right of padded col j
        x = x0 + j * px
        ya = y1 - i * py
        vseg = np.stack([np.stack([x, ya], -1), np.stack([x, ya + py], -1)], 1)
        return np.concatenate([hseg, vseg]).astype(np.float64)

    def surface_samples(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n points uniform (by length) on the obstacle boundary: (n, 2)."""
        seg = self.boundary_segments()
        if len(seg) == 0:
            return np.zeros((0, 2))
        length = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)
        k = rng.choice(len(seg), size=n, p=length / length.sum())
        t = rng.uniform(size=(n, 1))
        return seg[k, 0] + t * (seg[k, 1] - seg[k, 0])
