"""Scene generators: mazes (occupancy images), cluttered 3D boxes (C3D) and indoor floor plans.

Every generator is deterministic in ``seed`` and checks that the free space is connected.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

from .base import Scene, SceneError
from .boxes import Boxes
from .image import OccupancyImage


def free_space_components(
    scene: Scene, cells: int = 64, margin: float | None = None
) -> tuple[int, float]:
    """Connected components of the free cells of a grid over the scene.

    cells: grid cells along the longest axis. A cell is free when the exact clearance at its
    centre exceeds margin (unit coords; None: half the cell diagonal, so the whole closed cell is
    free and face-adjacent free cells are truly connected: no leaks through walls thinner than a
    cell). -> (number of components, largest one's share of the free cells). Face-connected.
    """
    ext = scene.unit_upper - scene.unit_lower
    n = np.maximum(2, np.round(cells * ext / ext.max())).astype(int)
    if margin is None:
        margin = 0.5 * float(np.linalg.norm(ext / n))
    axes = [scene.unit_lower[i] + (np.arange(n[i]) + 0.5) * ext[i] / n[i] for i in range(scene.dim)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, scene.dim)
    free = (scene.exact_clearance(g) > margin).reshape(*n)
    lab, k = ndimage.label(free)
    if k == 0:
        return 0, 0.0
    sizes = np.bincount(lab.reshape(-1))[1:]
    return int(k), float(sizes.max() / sizes.sum())


def write_scene(scene: Scene, directory: str | Path, name: str | None = None) -> Path:
    """Save scene as directory/name.yaml (+ its assets: name.png, ...). Returns the YAML path."""
    from .io import save_scene

    name = name or scene.name
    scene.name = name
    return save_scene(scene, Path(directory) / f"{name}.yaml")


# --- mazes -----------------------------------------------------------------------------------
@dataclass
class MazeGraph:
    """Cells (h rows, w cols; row 0 at the top) and open passages between neighbours."""

    east: np.ndarray  # (h, w-1) bool: open between (r, c) and (r, c+1)
    south: np.ndarray  # (h-1, w) bool: open between (r, c) and (r+1, c)

    @property
    def shape(self) -> tuple[int, int]:
        return self.south.shape[1], self.east.shape[0]  # (w, h)

    def n_edges(self) -> int:
        return int(self.east.sum() + self.south.sum())

    def cycle_rank(self) -> int:
        """Independent cycles = edges - cells + components (1 for a generated maze); 0: perfect."""
        w, h = self.shape
        return self.n_edges() - w * h + 1

    def degree(self) -> np.ndarray:
        """(h, w) number of open passages of each cell."""
        d = np.zeros(self.east.shape[:1] + self.south.shape[1:], dtype=int)
        d[:, :-1] += self.east
        d[:, 1:] += self.east
        d[:-1, :] += self.south
        d[1:, :] += self.south
        return d


def maze_graph(cells: tuple[int, int], seed: int, braid: float = 0.0) -> MazeGraph:
    """Random perfect maze (recursive backtracker), then a fraction ``braid`` of dead ends opened."""
    w, h = int(cells[0]), int(cells[1])
    if w < 2 or h < 2:
        raise SceneError(f"a maze needs at least 2 x 2 cells, got {cells}")
    rng = np.random.default_rng(seed)
    east = np.zeros((h, w - 1), dtype=bool)
    south = np.zeros((h - 1, w), dtype=bool)
    seen = np.zeros((h, w), dtype=bool)
    stack = [(int(rng.integers(h)), int(rng.integers(w)))]
    seen[stack[0]] = True
    steps = ((0, 1), (0, -1), (1, 0), (-1, 0))
    while stack:
        r, c = stack[-1]
        nb = [
            (r + dr, c + dc)
            for dr, dc in steps
            if 0 <= r + dr < h and 0 <= c + dc < w and not seen[r + dr, c + dc]
        ]
        if not nb:
            stack.pop()
            continue
        r2, c2 = nb[int(rng.integers(len(nb)))]
        _set_open(east, south, (r, c), (r2, c2))
        seen[r2, c2] = True
        stack.append((r2, c2))
    g = MazeGraph(east, south)
    if braid > 0:
        deg = g.degree()
        dead = [tuple(rc) for rc in np.argwhere(deg == 1)]
        for i in rng.permutation(len(dead)):
            r, c = dead[i]
            if g.degree()[r, c] != 1 or rng.uniform() >= braid:
                continue
            closed = [
                (r + dr, c + dc)
                for dr, dc in steps
                if 0 <= r + dr < h and 0 <= c + dc < w and not _is_open(east, south, (r, c), (r + dr, c + dc))
            ]
            if not closed:
                continue
            d2 = g.degree()
            # prefer joining two dead ends: fewer walls removed for the same number of cycles
            best = [rc for rc in closed if d2[rc] == 1] or closed
            _set_open(east, south, (r, c), best[int(rng.integers(len(best)))])
    return g


def _edge(a: tuple[int, int], b: tuple[int, int]) -> tuple[str, int, int]:
    (r, c), (r2, c2) = sorted([a, b])
    return ("east", r, c) if r == r2 else ("south", r, c)


def _set_open(east, south, a, b) -> None:
    k, r, c = _edge(a, b)
    (east if k == "east" else south)[r, c] = True


def _is_open(east, south, a, b) -> bool:
    k, r, c = _edge(a, b)
    return bool((east if k == "east" else south)[r, c])


def render_maze(g: MazeGraph, corridor_px: int = 8, wall_px: int = 2) -> np.ndarray:
    """Maze -> occupancy (H, W) bool, True = wall; H = h (corridor + wall) + wall, likewise W."""
    w, h = g.shape
    p = corridor_px + wall_px
    occ = np.ones((h * p + wall_px, w * p + wall_px), dtype=bool)
    for r in range(h):
        for c in range(w):
            y, x = wall_px + r * p, wall_px + c * p
            occ[y : y + corridor_px, x : x + corridor_px] = False
            if c < w - 1 and g.east[r, c]:
                occ[y : y + corridor_px, x + corridor_px : x + p] = False
            if r < h - 1 and g.south[r, c]:
                occ[y + corridor_px : y + p, x : x + corridor_px] = False
    return occ


def perfect_maze(
    cells: tuple[int, int] = (10, 10),
    seed: int = 0,
    corridor_px: int = 8,
    wall_px: int = 2,
    size: float = 10.0,
    braid: float = 0.0,
    name: str | None = None,
) -> Scene:
    """A maze as an occupancy image over [0, size]-ish bounds (square pixels), kind "maze".

    Defaults: 10 x 10 cells, corridors 8 px and walls 2 px of a 102 px image, i.e. corridors 7.8 %
    of the scene wide: their half-width (3.9 %) exceeds the maze d_max (2.5 %), so S* reaches 1.
    braid > 0 opens that fraction of the dead ends (see braided_maze).
    """
    g = maze_graph(cells, seed, braid)
    occ = render_maze(g, corridor_px, wall_px)
    hh, ww = occ.shape
    upper = np.array([size * ww / max(hh, ww), size * hh / max(hh, ww)])
    im = OccupancyImage(occ, [0.0, 0.0], upper)
    label = "braided" if braid > 0 else "perfect"
    sc = Scene(2, [0.0, 0.0], upper, [im], kind="maze", name=name or f"{label}_maze_{seed}")
    sc.maze_graph = g  # kept for tests and plots; not part of the scene file
    return sc


def braided_maze(
    cells: tuple[int, int] = (10, 10),
    seed: int = 0,
    braid: float = 0.5,
    corridor_px: int = 8,
    wall_px: int = 2,
    size: float = 10.0,
    name: str | None = None,
) -> Scene:
    """A perfect maze with a fraction ``braid`` of its dead ends opened into a neighbour, so it
    has loops and several homotopy classes of shortest paths (kind "maze")."""
    if not 0 < braid <= 1:
        raise SceneError(f"braid must be in (0, 1], got {braid}")
    return perfect_maze(cells, seed, corridor_px, wall_px, size, braid=braid, name=name)


# --- cluttered 3D ----------------------------------------------------------------------------
def cluttered_3d(
    seed: int = 0,
    n_boxes: int = 10,
    half_extent: float = 1.0,
    size_range: tuple[float, float] = (0.2, 0.7),
    grid: int = 40,
    name: str | None = None,
) -> Scene:
    """C3D-like: n_boxes axis-aligned boxes of random size in [-half_extent, half_extent]^3.

    Boxes lie inside the bounds; layouts whose free space (grid flood fill) is not connected are
    resampled. Coordinates are rounded to 1e-3 so scene files are short and round-trip exactly.
    """
    rng = np.random.default_rng(seed)
    lo, hi = -half_extent * np.ones(3), half_extent * np.ones(3)
    for _ in range(100):
        size = np.round(rng.uniform(*size_range, size=(n_boxes, 3)) * half_extent, 3)
        center = np.round(rng.uniform(lo + size / 2, hi - size / 2), 3)
        sc = Scene(3, lo, hi, [Boxes(center, size)], kind="c3d", name=name or f"c3d_{seed}")
        k, _ = free_space_components(sc, cells=grid)
        if k == 1:
            return sc
    raise SceneError("cluttered_3d: no connected layout in 100 tries; use fewer or smaller boxes")


# --- indoor floor plans ----------------------------------------------------------------------
@dataclass
class FloorPlan:
    """Rooms (x0, y0, x1, y1), wall pieces and furniture as 2D rectangles, metres."""

    width: float
    depth: float
    rooms: list = field(default_factory=list)
    #: wall pieces (cx, cy, sx, sy); door gaps are left out of them
    walls: list = field(default_factory=list)
    #: door gaps (x0, y0, x1, y1) in the wall they pierce
    doors: list = field(default_factory=list)
    #: (cx, cy, sx, sy, height)
    furniture: list = field(default_factory=list)
    height: float = 2.5

    def scene(self, dim: int = 3, doors_open: bool = True, name: str = "indoor") -> Scene:
        """Boxes scene: walls span the full height (3D), furniture stands on the floor."""
        rects = [(cx, cy, sx, sy, self.height) for cx, cy, sx, sy in self.walls] + list(self.furniture)
        if not doors_open:
            rects += [((a + c) / 2, (b + d) / 2, c - a, d - b, self.height) for a, b, c, d in self.doors]
        r = np.array(rects, dtype=np.float64)
        if dim == 2:
            center, size = r[:, :2], r[:, 2:4]
            lower, upper = [0.0, 0.0], [self.width, self.depth]
        elif dim == 3:
            center = np.c_[r[:, :2], r[:, 4] / 2]
            size = np.c_[r[:, 2:4], r[:, 4]]
            lower, upper = [0.0, 0.0, 0.0], [self.width, self.depth, self.height]
        else:
            raise SceneError(f"indoor floor plans are 2D or 3D, got dim {dim}")
        boxes = Boxes(np.round(center, 4), np.round(size, 4))
        return Scene(dim, lower, upper, [boxes], kind="indoor", name=name)


def _overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def indoor_layout(
    seed: int = 0,
    n_rooms: int | None = None,
    wall: float = 0.15,
    door: float = 1.1,
    min_side: float = 2.2,
    height: float = 2.5,
    furniture: float = 0.6,
) -> FloorPlan:
    """Recursive subdivision of a random rectangle into n_rooms rooms (random in [7, 16]).

    Each dividing wall spans its room and has one door; walls never cross an existing door. Each
    room gets a piece of furniture with probability ``furniture``, at least 0.45 m from its walls
    (so a passage remains around it).
    """
    rng = np.random.default_rng(seed)
    n = int(n_rooms) if n_rooms is not None else int(rng.integers(7, 17))
    if not 1 <= n <= 40:
        raise SceneError(f"n_rooms must be in [1, 40], got {n}")
    for _ in range(50):
        area_per_room = rng.uniform(7.0, 11.0)
        aspect = rng.uniform(1.2, 1.6)
        depth = float(np.sqrt(n * area_per_room / aspect))
        width = aspect * depth
        plan = FloorPlan(round(width, 2), round(depth, 2), height=height)
        rooms = [(0.0, 0.0, plan.width, plan.depth)]
        door_rects: list = []  # door gaps expanded by a margin (no wall may end in them)
        stuck = 0
        while len(rooms) < n and stuck < 200:
            areas = np.array([(r[2] - r[0]) * (r[3] - r[1]) for r in rooms])
            i = int(rng.choice(len(rooms), p=areas / areas.sum()))
            x0, y0, x1, y1 = rooms[i]
            ax = 0 if (x1 - x0) > (y1 - y0) * rng.uniform(0.8, 1.25) else 1
            lo, hi = ((x0, x1) if ax == 0 else (y0, y1))
            if hi - lo < 2 * min_side:
                stuck += 1
                continue
            ok = False
            for _ in range(30):
                s = round(float(rng.uniform(lo + min_side, hi - min_side)), 2)
                wr = (s - wall / 2, y0 - wall, s + wall / 2, y1 + wall) if ax == 0 else (
                    x0 - wall, s - wall / 2, x1 + wall, s + wall / 2)
                if not any(_overlap(wr, d) for d in door_rects):
                    ok = True
                    break
            if not ok:
                stuck += 1
                continue
            a, b = (y0, y1) if ax == 0 else (x0, x1)  # the wall's span
            dc = round(float(rng.uniform(a + 0.35 + door / 2, b - 0.35 - door / 2)), 2)
            da, db = dc - door / 2, dc + door / 2
            for p, q in ((a - wall / 2, da), (db, b + wall / 2)):  # two pieces around the door
                if ax == 0:
                    plan.walls.append((s, (p + q) / 2, wall, q - p))
                else:
                    plan.walls.append(((p + q) / 2, s, q - p, wall))
            gap = (s - wall / 2, da, s + wall / 2, db) if ax == 0 else (da, s - wall / 2, db, s + wall / 2)
            plan.doors.append(gap)
            m = 0.3
            door_rects.append((gap[0] - m, gap[1] - m, gap[2] + m, gap[3] + m))
            if ax == 0:
                rooms[i : i + 1] = [(x0, y0, s, y1), (s, y0, x1, y1)]
            else:
                rooms[i : i + 1] = [(x0, y0, x1, s), (x0, s, x1, y1)]
        if len(rooms) != n:
            continue
        plan.rooms = rooms
        keep = 0.45 + wall / 2
        for x0, y0, x1, y1 in rooms:
            if rng.uniform() >= furniture:
                continue
            sx = min(rng.uniform(0.5, 1.3), x1 - x0 - 2 * keep - 0.1)
            sy = min(rng.uniform(0.5, 1.3), y1 - y0 - 2 * keep - 0.1)
            if sx < 0.3 or sy < 0.3:
                continue
            cx = rng.uniform(x0 + keep + sx / 2, x1 - keep - sx / 2)
            cy = rng.uniform(y0 + keep + sy / 2, y1 - keep - sy / 2)
            fh = rng.uniform(0.4, 1.0)
            plan.furniture.append(tuple(round(float(v), 3) for v in (cx, cy, sx, sy, fh)))
        return plan
    raise SceneError(f"indoor_layout: could not fit {n} rooms (min_side {min_side}) in 50 tries")


def indoor_floorplan(
    seed: int = 0,
    n_rooms: int | None = None,
    dim: int = 3,
    grid: int = 96,
    name: str | None = None,
    **layout,
) -> Scene:
    """Multi-room floor plan as boxes (walls with door gaps, furniture), kind "indoor".

    dim 3 (default): bounds [0, W] x [0, D] x [0, height], walls floor to ceiling; dim 2: the plan.
    The free space is checked connected by a grid flood fill. ``scene.floor_plan`` keeps the layout.
    """
    for k in range(20):
        plan = indoor_layout(seed if k == 0 else seed + 7919 * k, n_rooms, **layout)
        sc = plan.scene(dim, name=name or f"indoor_{seed}")
        if free_space_components(sc, cells=grid)[0] == 1:
            sc.floor_plan = plan  # kept for tests and plots; not part of the scene file
            return sc
    raise SceneError("indoor_floorplan: no connected layout found")
