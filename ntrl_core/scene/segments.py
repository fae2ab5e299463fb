"""Exact segment tests against boxes given in their own frames (Boxes, and the pixel rectangles
of OccupancyImage): does a segment keep more than a margin from a box, decided in closed form.

A segment a + t d, t in [0, 1], keeps more than margin from a box of half sizes h (centred at the
origin of its frame) when it misses the box grown by margin along its axes, which holds every
point within margin of the box. It comes within margin when it meets the box grown by
margin / sqrt(dim), every point of which lies within margin of the box. Between the two (past a
grown edge or corner) the exact distance from the segment to the box decides.
"""
from __future__ import annotations

import numpy as np

#: direction components shorter than this count as this long (no division by zero, no
#: overflow); the outer boxes grow and the inner ones shrink by twice as much to cover it
TINY = 1e-12


def slab_hits(ca: np.ndarray, inv: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Whether segments meet centred boxes of half sizes h: start coordinates ca (dim, ...),
    reciprocal directions inv and h broadcasting with it -> (...) bool (the slab test)."""
    lo, hi = (-h - ca) * inv, (h - ca) * inv
    enter = np.minimum(lo, hi).max(axis=0)  # the segment's t inside each box
    leave = np.maximum(lo, hi).min(axis=0)
    np.maximum(enter, 0.0, out=enter)
    np.minimum(leave, 1.0, out=leave)
    return enter <= leave


def segment_box_distance(a: np.ndarray, d: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Exact distance from segments a + s d, s in [0, 1], to centred boxes of half sizes h, all
    (dim, n) -> (n,).

    The squared distance is convex in s and, between the s where a coordinate crosses a face
    plane, a quadratic: the minimum is the least of each piece's vertex, clamped to the piece.
    """
    n = a.shape[1]
    moves = np.tile(d != 0, (2, 1))  # a coordinate that does not move crosses no plane
    dd = np.where(d != 0, d, 1.0)
    cross = np.where(moves, np.clip(np.concatenate([(-h - a) / dd, (h - a) / dd]), 0.0, 1.0), 0.0)
    s = np.sort(np.concatenate([np.zeros((1, n)), cross, np.ones((1, n))]), axis=0)  # (2 dim + 2, n)
    lo, hi = s[:-1], s[1:]
    p = a[:, None] + 0.5 * (lo + hi)[None] * d[:, None]  # (dim, pieces, n): each piece's middle
    side = np.where(p > h[:, None], 1.0, np.where(p < -h[:, None], -1.0, 0.0))  # faces outside
    off = a[:, None] - side * h[:, None]  # on the piece: excess_k = off_k + s d_k where side != 0
    dk = np.where(side != 0, d[:, None], 0.0)
    num, den = (dk * off).sum(axis=0), (dk * dk).sum(axis=0)
    vertex = np.where(den > 0, -num / np.where(den > 0, den, 1.0), lo)
    t = np.clip(vertex, lo, hi)  # (pieces, n)
    q = np.abs(a[:, None] + t[None] * d[:, None]) - h[:, None]
    return np.sqrt((np.maximum(q, 0.0) ** 2).sum(axis=0)).min(axis=0)


def segments_clear_of_boxes(ca: np.ndarray, d: np.ndarray, h: np.ndarray, margin: float, seg: np.ndarray,
                            n: int) -> np.ndarray:
    """Whether each of n segments keeps more than margin from all of its (segment, box) pairs,
    exactly. Pairs: start coordinates ca (dim, *S) in the box's frame, directions d and half
    sizes h broadcasting with it, seg (broadcasting with S) the pair's segment -> (n,) bool."""
    dim = ca.shape[0]
    inv = 1.0 / np.where(np.abs(d) < TINY, TINY, d)
    near = slab_hits(ca, inv, h + (margin + 2 * TINY))
    blocked = np.zeros(n, dtype=bool)
    if not near.any():
        return ~blocked
    idx = np.nonzero(near)
    sub = (slice(None), *idx)
    shape = (dim, *near.shape)
    cn, hn, inn = ca[sub], np.broadcast_to(h, shape)[sub], np.broadcast_to(inv, shape)[sub]  # (dim, k)
    sn = np.broadcast_to(seg, near.shape)[idx]
    inner = slab_hits(cn, inn, hn + (margin / np.sqrt(dim) - 2 * TINY))
    blocked[sn[inner]] = True
    # near the grown box, outside the inner one (past an edge or a corner), of a segment that
    # no other box has blocked yet: the exact distance decides
    past = np.nonzero(~inner & ~blocked[sn])[0]
    if len(past):
        dn = np.broadcast_to(d, shape)[sub][:, past]
        close = segment_box_distance(cn[:, past], dn, hn[:, past]) <= margin
        blocked[sn[past[close]]] = True
    return ~blocked
