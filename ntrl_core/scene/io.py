"""Scene files (YAML): loading with user-facing errors, and saving with their asset files.

Format (paths relative to the YAML file; several obstacle kinds may be combined)::

    dim: 2                          # or 3
    bounds: [[0, 0], [10, 10]]      # lower corner, upper corner, scene units (the walls)
    kind: maze                      # optional: maze | c3d | indoor | generic (default generic)
    name: maze_a                    # optional (default: the file name)
    image: maze.png                 # 2D: pixels darker than 128 are obstacles
    boxes:                          # full edge lengths; optional quaternion [x, y, z, w]
      - {center: [0.1, 0.2, 0.3], size: [0.2, 0.2, 0.4], quaternion: [0, 0, 0, 1]}
    mesh: room.obj                  # 3D triangle-mesh obstacles (.obj / .stl / .ply)
    points: cloud.npy               # obstacle points (N, dim), .npy or .ply
    point_radius: 0.01              # optional, scene units

image, mesh and points also accept a list of files. 2D boxes may give ``angle`` (radians)
instead of a quaternion about z.
"""
from __future__ import annotations

import math
from numbers import Real
from pathlib import Path

import numpy as np
import yaml

from .base import Scene, SceneError
from .boxes import Boxes
from .cloud import PointCloud
from .image import OccupancyImage
from .mesh import TriangleMesh

KINDS = ("maze", "c3d", "indoor", "generic")
KEYS = ("dim", "bounds", "kind", "name", "image", "boxes", "mesh", "points", "point_radius")
BOX_KEYS = ("center", "size", "quaternion", "angle")


def _is_number(v) -> bool:
    return isinstance(v, Real) and not isinstance(v, bool) and math.isfinite(float(v))


def _vector(v, n: int, what: str) -> list[float]:
    if not isinstance(v, (list, tuple)) or len(v) != n or not all(_is_number(a) for a in v):
        raise SceneError(f"{what} must be a list of {n} finite numbers, got {v!r}")
    return [float(a) for a in v]


def _files(v, key: str, base_dir: Path) -> list[Path]:
    items = v if isinstance(v, list) else [v]
    if not items or not all(isinstance(s, str) and s.strip() for s in items):
        raise SceneError(f"'{key}' must be a file path (or a list of file paths), got {v!r}")
    return [(base_dir / s).resolve() if not Path(s).is_absolute() else Path(s) for s in items]


def _boxes(v, dim: int) -> Boxes | None:
    if not isinstance(v, list):
        raise SceneError(f"'boxes' must be a list of {{center, size}} mappings, got {type(v).__name__}")
    if not v:
        return None
    centers, sizes, quats = [], [], []
    for i, b in enumerate(v):
        where = f"boxes[{i}]"
        if not isinstance(b, dict):
            raise SceneError(f"{where} must be a mapping with center and size, got {b!r}")
        bad = sorted(str(k) for k in b if k not in BOX_KEYS)
        if bad:
            raise SceneError(f"{where}: unknown keys {bad} (allowed: {list(BOX_KEYS)})")
        for k in ("center", "size"):
            if k not in b:
                raise SceneError(f"{where}: missing '{k}'")
        centers.append(_vector(b["center"], dim, f"{where}.center"))
        size = _vector(b["size"], dim, f"{where}.size")
        if min(size) <= 0:
            raise SceneError(f"{where}.size must be positive full edge lengths, got {size}")
        sizes.append(size)
        if "quaternion" in b and "angle" in b:
            raise SceneError(f"{where}: give either quaternion or angle, not both")
        q = _vector(b["quaternion"], 4, f"{where}.quaternion") if "quaternion" in b else [0, 0, 0, 1.0]
        n = math.sqrt(sum(a * a for a in q))
        if abs(n - 1) > 1e-3:
            raise SceneError(
                f"{where}.quaternion must be a unit quaternion [x, y, z, w], got {q} (norm {n:.4g})"
            )
        if dim == 2 and (abs(q[0]) > 1e-6 or abs(q[1]) > 1e-6):
            raise SceneError(f"{where}.quaternion: a 2D box can only rotate about z ([0, 0, z, w]), got {q}")
        if "angle" in b:
            if dim != 2:
                raise SceneError(f"{where}.angle is for 2D boxes; use a quaternion in 3D")
            if not _is_number(b["angle"]):
                raise SceneError(f"{where}.angle must be a number (radians), got {b['angle']!r}")
            a = 0.5 * float(b["angle"])
            q = [0.0, 0.0, math.sin(a), math.cos(a)]
        quats.append(q)
    return Boxes(np.array(centers), np.array(sizes), quaternion=np.array(quats))


def scene_from_dict(d: dict, base_dir: str | Path | None = None, name: str | None = None) -> Scene:
    """Build a Scene from a parsed scene file. Relative paths resolve against base_dir."""
    base = Path(base_dir) if base_dir is not None else Path.cwd()
    if not isinstance(d, dict):
        raise SceneError(f"a scene must be a mapping of keys ({', '.join(KEYS)}), got {type(d).__name__}")
    unknown = sorted(str(k) for k in d if k not in KEYS)
    if unknown:
        raise SceneError(f"unknown keys {unknown} (allowed: {list(KEYS)})")
    if "dim" not in d:
        raise SceneError("missing 'dim' (2 or 3)")
    dim = d["dim"]
    if isinstance(dim, bool) or dim not in (2, 3):
        raise SceneError(f"'dim' must be 2 or 3, got {dim!r}")
    dim = int(dim)
    if "bounds" not in d:
        raise SceneError(f"missing 'bounds' ([[lower x{', z' if dim == 3 else ''}...], [upper ...]])")
    bnd = d["bounds"]
    if not isinstance(bnd, (list, tuple)) or len(bnd) != 2:
        raise SceneError(f"'bounds' must be [lower corner, upper corner], each of {dim} numbers, got {bnd!r}")
    lower = np.array(_vector(bnd[0], dim, "bounds lower corner"))
    upper = np.array(_vector(bnd[1], dim, "bounds upper corner"))
    if np.any(upper <= lower):
        raise SceneError(f"bounds: the upper corner must exceed the lower corner on every axis, got {bnd!r}")
    kind = d.get("kind", "generic")
    if kind not in KINDS:
        raise SceneError(f"'kind' must be one of {list(KINDS)}, got {kind!r}")
    nm = d.get("name", name or "scene")
    if not isinstance(nm, str):
        raise SceneError(f"'name' must be a string, got {nm!r}")

    obstacles: list = []
    if "image" in d:
        if dim != 2:
            raise SceneError("'image' obstacles need dim 2 (use boxes, mesh or points in 3D)")
        for p in _files(d["image"], "image", base):
            obstacles.append(OccupancyImage.from_file(p, lower, upper))
    if "boxes" in d:
        b = _boxes(d["boxes"], dim)
        if b is not None:
            obstacles.append(b)
    if "mesh" in d:
        if dim != 3:
            raise SceneError("'mesh' obstacles need dim 3")
        for p in _files(d["mesh"], "mesh", base):
            obstacles.append(TriangleMesh.from_file(p))
    if "point_radius" in d and "points" not in d:
        raise SceneError("'point_radius' given without 'points'")
    if "points" in d:
        files = _files(d["points"], "points", base)
        r = d.get("point_radius")
        radii = r if isinstance(r, list) else [r] * len(files)
        if len(radii) != len(files) or not all(x is None or (_is_number(x) and x >= 0) for x in radii):
            raise SceneError(f"'point_radius' must be a non-negative number (one per points file), got {r!r}")
        for p, rad in zip(files, radii):
            pc = PointCloud.from_file(p, None if rad is None else float(rad))
            if pc.dim != dim:
                raise SceneError(f"points file {p} holds {pc.dim}D points in a {dim}D scene")
            obstacles.append(pc)
    return Scene(dim, lower, upper, obstacles, kind=kind, name=nm)


def load_scene(path: str | Path) -> Scene:
    """Load a scene YAML file; any problem raises SceneError naming the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"scene file not found: {path}")
    try:
        d = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        what = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise SceneError(f"{path}: not valid YAML ({what}{where})") from None
    if not isinstance(d, dict):
        raise SceneError(f"{path}: a scene file must be a YAML mapping of keys, got {type(d).__name__}")
    try:
        return scene_from_dict(d, path.parent, name=path.stem)
    except SceneError as e:
        raise SceneError(f"{path}: {e}") from None


def _floats(a) -> list:
    return [float(v) for v in np.asarray(a, dtype=np.float64).reshape(-1)]


def scene_to_dict(scene: Scene, path: str | Path) -> dict:
    """Scene -> scene-file mapping; writes image/mesh/points assets next to path (its stem + suffix)."""
    from PIL import Image

    path = Path(path)
    stem = path.stem
    d: dict = {
        "dim": scene.dim,
        "bounds": [_floats(scene.lower), _floats(scene.upper)],
        "kind": scene.kind,
        "name": scene.name,
    }
    images, boxes, meshes, clouds = [], [], [], []
    groups = {OccupancyImage: images, Boxes: boxes, TriangleMesh: meshes, PointCloud: clouds}
    for ob in scene.obstacles:
        if type(ob) not in groups:
            raise SceneError(f"cannot save an obstacle of type {type(ob).__name__}")
        groups[type(ob)].append(ob)

    def name(suffix: str, i: int, n: int) -> str:
        return f"{stem}{'' if n == 1 else f'_{i}'}{suffix}"

    if images:
        files = []
        for i, im in enumerate(images):
            if not (np.allclose(im.lower, scene.lower) and np.allclose(im.upper, scene.upper)):
                raise SceneError("cannot save an image whose bounds differ from the scene bounds")
            files.append(name(".png", i, len(images)))
            Image.fromarray(im.to_gray()).save(path.parent / files[-1])
        d["image"] = files[0] if len(files) == 1 else files
    if boxes:
        d["boxes"] = []
        for b in boxes:
            quats = b.quaternions()
            for c, s, q, rot in zip(b.center, b.size, quats, b.rotation):
                e = {"center": _floats(c), "size": _floats(s)}
                if not np.allclose(rot, np.eye(scene.dim)):
                    e["quaternion"] = _floats(q)
                d["boxes"].append(e)
    if meshes:
        files = []
        for i, m in enumerate(meshes):
            files.append(name(".obj", i, len(meshes)))
            m.mesh.export(path.parent / files[-1])
        d["mesh"] = files[0] if len(files) == 1 else files
    if clouds:
        files = []
        for i, c in enumerate(clouds):
            files.append(name("_points.npy", i, len(clouds)))
            np.save(path.parent / files[-1], c.points)
        d["points"] = files[0] if len(files) == 1 else files
        radii = [float(c.radius) for c in clouds]
        d["point_radius"] = radii[0] if len(radii) == 1 else radii
    return d


def save_scene(scene: Scene, path: str | Path) -> Path:
    """Write scene as YAML at path (plus asset files beside it); returns the YAML path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    d = scene_to_dict(scene, path)
    text = yaml.safe_dump(d, sort_keys=False, default_flow_style=None, width=110)
    path.write_text(text)
    return path
