"""Path shortcutting against the exact geometry, with batched certified segment checks.

``segments_clear`` decides many segments at once: in closed form where the robot has an exact
segment test (a point among boxes and occupancy images, Robot.segments_free), otherwise by sphere
tracing (from both ends, one exact_clearance call per round for all of them), the same certificate
validate_path uses, after a first call at a few probe points settles the plainly blocked and the
plainly clear ones. ``shortcut_path`` then keeps a subset of the path's vertices (on short paths the
shortest polyline through the vertex pairs that one batched check clears; on long ones, greedily,
the farthest vertex each kept one sees), cuts the corners left with windowed passes (the shortest
polyline through the clear pairs of points placed along the segments) and runs random passes between
points inside segments. The result is never longer than the input and, when the input was valid,
stays valid (every new segment passed the certified check).
"""
from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass

import numpy as np

from ..robot import Robot, lipschitz_bound
from ..validate import path_length


@dataclass
class ShortcutConfig:
    #: clearance every new segment must keep (unit lengths); above validate_path's 1e-6 so that
    #: shortcuts do not graze obstacles (which also makes the certified check cheap)
    min_clearance: float = 1e-3
    #: decide segments by the robot's exact test where it has one (Robot.segments_free: a point
    #: among boxes and occupancy images) instead of sphere tracing: shortcutting in 0.4-0.6x
    #: the time indoors, on C3D and in the maze, the same verdicts (docs/RESULTS.md 2p)
    exact: bool = True
    #: sphere-tracing rounds per batched check; segments not finished by then count as blocked
    max_rounds: int = 300
    #: inner points per segment probed in one call before tracing (segments_clear)
    probes: int = 8
    #: paths of up to this many vertices take the vertex pass as one batched check of every
    #: vertex pair, keeping the shortest polyline through the clear ones (``_all_pairs``), instead
    #: of one check per kept vertex (the greedy pass: the farthest vertex each kept one sees).
    #: Longer paths take the greedy pass, whose checks grow linearly, not quadratically. 24
    #: covers 90 % of the field planners' indoor paths: 0.97-0.98x the plan time indoors, level
    #: on C3D and maze_a, lengths within 0.1 % (docs/RESULTS.md 2l). 0: always greedy
    all_pairs_max: int = 24
    #: windowed passes after the vertex pass: the path gets window_points evenly spaced
    #: points inside each segment, every pair of points at most ``window`` apart along the
    #: dense path goes through one batched check, and the shortest polyline through the clear
    #: pairs is kept (``_window_pass``). Each pass cuts every corner the vertex pass kept, as
    #: far as the point spacing allows, where the random passes reach only some of them: the
    #: field planners' maze paths 10-11 % shorter (now 5 % shorter than RRTConnect's, 2.6 %
    #: longer before) for 5-8 % more plan time, indoor ones 0.6-0.8 % at the same time
    #: (docs/RESULTS.md 2m). Stops early like the random passes. 0: none
    window_passes: int = 3
    window: int = 4
    window_points: int = 3
    #: random passes between points inside segments after the vertex pass: that pass keeps
    #: the corners where the field's path turned (off the walls, since T prefers clearance);
    #: these cut them, for paths 2-6 % shorter than before and shorter than RRTConnect's
    #: simplified ones, at 2-4.5 ms per plan (docs/RESULTS.md 2e). 0: the vertex pass only
    random_passes: int = 10
    random_pairs: int = 64
    #: this share of the pairs straddles a random inner vertex, each end up to corner_width of
    #: the path's length from it: the corners are where the savings are, so a pass saves more
    #: and fewer passes are needed. With the stop at 2 % below: indoors 25 % less shortcutting
    #: time and 0.4 % shorter paths than uniform pairs stopped at 0.5 % (docs/RESULTS.md 2h)
    corner_fraction: float = 0.75
    corner_width: float = 0.15
    #: stop the windowed passes, and then the random ones, once a pass saves less than this
    #: fraction of the length
    random_min_gain: float = 0.02


@functools.cache
def unit_fractions(n: int) -> np.ndarray:
    """n evenly spaced fractions 0..1, read-only (np.linspace costs 5 us, and every certificate
    call wants the same few)."""
    s = np.linspace(0.0, 1.0, n)
    s.flags.writeable = False
    return s


def segments_clear(
    robot: Robot, a: np.ndarray, b: np.ndarray, min_clearance: float = 1e-6, max_rounds: int = 300,
    probes: int = 0, exact: bool = True,
) -> np.ndarray:
    """Certify straight segments a[m] -> b[m]. a, b: (M, dof) -> (M,) bool (True: clear).

    exact and a robot with exact_segments (a point among boxes and occupancy images): decided
    exactly in one call (Robot.segments_free), without tracing; there shortcutting takes 0.4-0.6x
    the time (docs/RESULTS.md 2p). Otherwise:
    Traces from both ends; clearance c at a point certifies the ball of radius c / L around it.
    probes > 0: first one exact clearance call at the ends and that many evenly spaced inner
    points per segment. A segment with a point at or under min_clearance is blocked, and one whose
    points' balls already cover it is clear, both without tracing. Of the rest only the gaps
    between probes that the balls leave open are traced, each from its two probed ends: a
    segment that grazes a wall takes a ninth of the rounds it takes traced end to end.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    M = len(a)
    ok = np.zeros(M, dtype=bool)
    if M == 0:
        return ok
    if exact and getattr(robot, "exact_segments", False):
        return robot.segments_free(a, b, min_clearance)
    L = lipschitz_bound(robot)
    lo, hi = robot.lower - 1e-9, robot.upper + 1e-9
    inb = np.all((a >= lo) & (a <= hi) & (b >= lo) & (b <= hi), axis=1)  # bounds are a box: convex
    if probes <= 0 or not inb.any():
        idx = np.nonzero(inb)[0]
        z = np.zeros(len(idx))
        ok[idx] = _trace(robot, a[idx], b[idx], z, z.copy(), L, min_clearance, max_rounds)
        return ok
    f = unit_fractions(probes + 2)
    idx = np.nonzero(inb)[0]
    pts = a[idx, None] + f[None, :, None] * (b - a)[idx, None]  # (m, probes + 2, dof)
    c = robot.exact_clearance(pts.reshape(-1, a.shape[1])).reshape(len(idx), probes + 2)
    blocked = (c <= min_clearance).any(axis=1)
    gap = np.linalg.norm(b[idx] - a[idx], axis=1) / (probes + 1)
    # balls that overlap by min_clearance keep min_clearance / 2 between them, as tracing does
    open_gap = ~blocked[:, None] & (gap[:, None] * L + min_clearance > c[:, :-1] + c[:, 1:])
    ok[idx] = ~blocked & ~open_gap.any(axis=1)
    si, gj = np.nonzero(open_gap)
    if len(si):
        sub = _trace(robot, pts[si, gj], pts[si, gj + 1], c[si, gj] / L, c[si, gj + 1] / L, L,
                     min_clearance, max_rounds)
        failed = np.bincount(si, weights=~sub, minlength=len(idx)) > 0
        traced = np.unique(si)
        ok[idx[traced]] = ~failed[traced]
    return ok


def _trace(robot: Robot, a: np.ndarray, b: np.ndarray, tf: np.ndarray, tb: np.ndarray, L: float,
           min_clearance: float, max_rounds: int) -> np.ndarray:
    """Sphere-trace segments a -> b (M, dof) from both ends, tf / tb (M,) of each already
    certified from a / b, one exact_clearance call per round. -> (M,) bool; segments not
    finished within max_rounds count as blocked."""
    M = len(a)
    ok = np.zeros(M, dtype=bool)
    seg = np.linalg.norm(b - a, axis=1)
    u = (b - a) / np.maximum(seg, 1e-300)[:, None]
    done = tf + tb >= seg
    ok[done] = True
    active = ~done
    for _ in range(max_rounds):
        idx = np.nonzero(active)[0]
        if len(idx) == 0:
            break
        q = np.concatenate([a[idx] + tf[idx, None] * u[idx], b[idx] - tb[idx, None] * u[idx]])
        c = robot.exact_clearance(q)
        cf, cb = c[: len(idx)], c[len(idx):]
        bad = (cf <= min_clearance) | (cb <= min_clearance)
        tf[idx] += cf / L
        tb[idx] += cb / L
        fin = ~bad & (tf[idx] + tb[idx] >= seg[idx])
        ok[idx[fin]] = True
        active[idx[bad | fin]] = False
    return ok


def _greedy(robot: Robot, path: np.ndarray, cfg: ShortcutConfig) -> np.ndarray:
    keep = [0]
    i, N = 0, len(path)
    while i < N - 1:
        js = np.arange(i + 1, N)
        if len(js) == 1:
            j = N - 1
        else:
            a = np.repeat(path[i][None], len(js), 0)
            clear = segments_clear(robot, a, path[js], cfg.min_clearance, cfg.max_rounds, cfg.probes, cfg.exact)
            clear[0] = True  # the input's own segment: keeps validity of a valid input
            j = int(js[np.nonzero(clear)[0][-1]])
        keep.append(j)
        i = j
    return path[keep]


def _all_pairs(robot: Robot, path: np.ndarray, cfg: ShortcutConfig) -> np.ndarray:
    """The shortest polyline through path's vertices, in order, over the segments that one
    batched check certifies (and the input's own segments, which keep a valid input valid)."""
    i, j = np.triu_indices(len(path), k=2)
    clear = segments_clear(robot, path[i], path[j], cfg.min_clearance, cfg.max_rounds, cfg.probes, cfg.exact)
    return path[_shortest_forward(path, i, j, clear)]


def _shortest_forward(path: np.ndarray, a: np.ndarray, b: np.ndarray, clear: np.ndarray) -> np.ndarray:
    """The shortest polyline from path[0] to path[-1] through path's points in order, over the
    consecutive segments (always allowed) and the pairs a[k] < b[k] with clear[k]; of equal
    ones, each point's step from the earliest point. -> indices into path."""
    N = len(path)
    a, b = a[clear], b[clear]
    order = np.lexsort((a, b))  # by end point, then start point
    a, b = a[order], b[order]
    w = np.linalg.norm(path[b] - path[a], axis=1).tolist()
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1).tolist()
    start = np.searchsorted(b, np.arange(N + 1)).tolist()
    al = a.tolist()
    # python floats: the sweep touches a few entries per point, where numpy's calls cost more
    d, prev = [0.0] * N, list(range(-1, N - 1))
    for j in range(1, N):  # every edge runs forward: one sweep in path order settles it
        best, arg = d[j - 1] + seg[j - 1], j - 1
        for k in range(start[j], start[j + 1]):
            c = d[al[k]] + w[k]
            if c < best or (c == best and al[k] < arg):
                best, arg = c, al[k]
        d[j], prev[j] = best, arg
    keep = [N - 1]
    while keep[-1] != 0:
        keep.append(prev[keep[-1]])
    return np.array(keep[::-1])


def _window_pass(robot: Robot, path: np.ndarray, cfg: ShortcutConfig) -> np.ndarray:
    """Densify the path (window_points inner points per segment), check every pair of dense
    points up to ``window`` apart in one batched call, keep the shortest polyline through
    the clear ones. Never longer than the input: its own segments are among the candidates."""
    if cfg.window_points < 0:
        raise ValueError(f"shortcut window_points must be >= 0, got {cfg.window_points}")
    n = cfg.window_points + 1
    f = unit_fractions(n + 1)[:-1]  # 0, 1/n, ..., (n-1)/n
    inner = path[:-1, None] + f[None, :, None] * np.diff(path, axis=0)[:, None]  # (M - 1, n, dof)
    dense = np.concatenate([inner.reshape(-1, path.shape[1]), path[-1:]])
    N = len(dense)
    span = np.arange(2, min(cfg.window, N - 1) + 1)
    if len(span) == 0:
        return path
    a = np.repeat(np.arange(N), len(span))
    b = a + np.tile(span, N)
    inside = b < N
    a, b = a[inside], b[inside]
    # pairs on one input segment (a vertex ends the segment before it) gain nothing
    apart = b // n > a // n + (b % n == 0)
    a, b = a[apart], b[apart]
    if len(a) == 0:
        return path
    clear = segments_clear(robot, dense[a], dense[b], cfg.min_clearance, cfg.max_rounds, cfg.probes, cfg.exact)
    keep = _shortest_forward(dense, a, b, clear)
    out = dense[keep]
    # drop the dense points the polyline passes straight through (on one input segment)
    if len(out) > 2:
        seg = np.linalg.norm(np.diff(out, axis=0), axis=1)
        bend = seg[:-1] + seg[1:] - np.linalg.norm(out[2:] - out[:-2], axis=1)
        out = np.concatenate([out[:1], out[1:-1][bend > 1e-12], out[-1:]])
    return out


def _random_pass(robot: Robot, path: np.ndarray, cfg: ShortcutConfig, rng: np.random.Generator) -> np.ndarray:
    """Try random pairs of points along the path (one batched check), most of them around a
    corner; apply the valid ones that save the most, as many as do not overlap along the path."""
    seglen = np.linalg.norm(np.diff(path, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seglen)])
    total = cum[-1]
    if len(path) < 3 or total <= 0:
        return path
    n_corner = int(round(cfg.corner_fraction * cfg.random_pairs))
    s = np.sort(rng.uniform(0, total, size=(cfg.random_pairs - n_corner, 2)), axis=1)
    if n_corner:
        v = cum[rng.integers(1, len(path) - 1, size=n_corner)]
        w = cfg.corner_width * total * rng.uniform(size=(n_corner, 2))
        s = np.concatenate([s, np.stack([np.maximum(v - w[:, 0], 0.0), np.minimum(v + w[:, 1], total)], axis=1)])

    def point(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = np.clip(np.searchsorted(cum, t, side="right") - 1, 0, len(seglen) - 1)
        f = np.where(seglen[k] > 0, (t - cum[k]) / np.maximum(seglen[k], 1e-300), 0.0)
        return path[k] + f[:, None] * (path[k + 1] - path[k]), k

    p1, k1 = point(s[:, 0])
    p2, k2 = point(s[:, 1])
    cand = k2 > k1  # points on different segments: only then can a shortcut help
    gain = (s[:, 1] - s[:, 0]) - np.linalg.norm(p2 - p1, axis=1)
    cand &= gain > 1e-9
    ci = np.nonzero(cand)[0]
    if len(ci) == 0:
        return path
    ok = segments_clear(robot, p1[ci], p2[ci], cfg.min_clearance, cfg.max_rounds, cfg.probes, cfg.exact)
    if not ok.any():
        return path
    chosen: list[int] = []
    for i in ci[ok][np.argsort(-gain[ci[ok]])]:  # the largest savings first, disjoint intervals
        if all(s[i, 1] <= s[j, 0] or s[i, 0] >= s[j, 1] for j in chosen):
            chosen.append(int(i))
    out, at = [], 0  # at: the next path vertex not yet emitted
    for i in sorted(chosen, key=lambda j: s[j, 0]):
        out.append(path[at: k1[i] + 1])
        out.append(np.stack([p1[i], p2[i]]))
        at = k2[i] + 1
    out.append(path[at:])
    return np.concatenate(out)


def shortcut_path(
    robot: Robot, path: np.ndarray, cfg: ShortcutConfig | None = None, rng: np.random.Generator | None = None
) -> np.ndarray:
    """Shorten a polyline. path: (N, dof) -> (M, dof), same end points, never longer."""
    cfg = cfg or ShortcutConfig()
    path = np.asarray(path, dtype=np.float64)
    if len(path) < 3:
        return path
    # drop repeated vertices first (a stalled planner leaves many)
    # (exact comparison: the norm of a tiny step underflows to 0 and would drop a distinct goal)
    moved = np.any(np.diff(path, axis=0) != 0, axis=1)
    path = np.concatenate([path[:1], path[1:][moved]]) if not np.all(moved) else path
    if len(path) < 3:
        return path
    out = _all_pairs(robot, path, cfg) if len(path) <= cfg.all_pairs_max else _greedy(robot, path, cfg)
    length = path_length(out)
    for _ in range(cfg.window_passes):
        if len(out) < 3:
            break
        out = _window_pass(robot, out, cfg)
        before, length = length, path_length(out)
        if length > (1 - cfg.random_min_gain) * before:
            break
    if cfg.random_passes > 0 and len(out) >= 3:
        rng = rng or np.random.default_rng(0)
        for _ in range(cfg.random_passes):
            out = _random_pass(robot, out, cfg, rng)
            before, length = length, path_length(out)
            if length > (1 - cfg.random_min_gain) * before:
                break  # as good as this gets: most paths stop after one or two passes
    return out


def resample_path(path: np.ndarray, step: float) -> np.ndarray:
    """Insert points so that no segment is longer than step. path: (N, dof) -> (M, dof)."""
    path = np.asarray(path, dtype=np.float64)
    if len(path) < 2:
        return path
    out = [path[:1]]
    for a, b in itertools.pairwise(path):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        t = np.arange(1, n + 1)[:, None] / n
        out.append(a + t * (b - a))
    return np.concatenate(out)
