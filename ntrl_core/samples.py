"""Training pairs: starts near obstacles (d_min < d < d_max, as the paper's demo) plus a uniform
share, goals along random directions; S* and clearance normals precomputed and cached on disk
keyed by the scene's geometry, so a second run starts at once."""
from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from .losses import Batch
from .robot import Robot
from .speed import SpeedField


@dataclass
class SampleConfig:
    n_pairs: int = 100_000
    #: share of starts drawn from the near-obstacle band d_min < d < d_max (rest uniform)
    near_fraction: float = 0.5
    #: goal = start + direction * U(0, goal_radius); None = sqrt(dof) (the demo)
    goal_radius: float | None = None
    seed: int = 0
    #: where cached samples live; None = $NTRL_CACHE or ~/.cache/ntrl
    cache_dir: str | None = None
    #: the cache keeps its most recently used entries within this many MB (one entry of 100k
    #: pairs in 3D is about 5 MB)
    cache_max_mb: float = 1024.0


def default_cache_dir() -> Path:
    env = os.environ.get("NTRL_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "ntrl"


def geometry_fingerprint(robot: Robot, n: int = 4096) -> str:
    """A hash of the robot's exact clearance at fixed probe points: equal geometry, equal key,
    whatever file the scene came from."""
    rng = np.random.default_rng(12345)
    q = rng.uniform(robot.lower, robot.upper, size=(n, robot.dof))
    d = np.round(robot.exact_clearance(q), 7)
    h = hashlib.sha256()
    h.update(np.round(np.concatenate([robot.lower, robot.upper]), 9).tobytes())
    h.update(d.tobytes())
    return h.hexdigest()[:16]


def uniform_points(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray, n: int) -> np.ndarray:
    """n points uniform in the box [lo, hi]: (n, dof)."""
    return rng.uniform(lo, hi, size=(n, len(lo)))


def near_band_points(robot: Robot, speed: SpeedField, rng: np.random.Generator, n: int) -> np.ndarray:
    """n points (n, dof) whose clearance lies between the speed's d_min and d_max (the band where
    S* changes), filled up uniformly where the scene has too little obstacle surface."""
    lo, hi = robot.lower, robot.upper
    d_min, d_max = speed.cfg.d_min, speed.cfg.d_max
    out, have = [], 0
    for _ in range(200):
        q = uniform_points(rng, lo, hi, max(8 * (n - have), 4096))
        with torch.no_grad():
            d = robot.clearance(torch.from_numpy(q)).numpy()
        q = q[(d > d_min) & (d < d_max)]
        out.append(q)
        have += len(q)
        if have >= n:
            break
    q = np.concatenate(out) if out else np.zeros((0, len(lo)))
    if len(q) < n:  # a scene with little obstacle surface: fill up uniformly
        q = np.concatenate([q, uniform_points(rng, lo, hi, n - len(q))])
    return q[:n]


def goals_around(rng: np.random.Generator, starts: np.ndarray, lo: np.ndarray, hi: np.ndarray, radius: float
                 ) -> np.ndarray:
    """One goal per start (n, dof): along a random direction, at a distance uniform in [0, radius),
    redrawn until inside [lo, hi] (uniform in the box after 100 tries)."""
    goals = np.empty_like(starts)
    todo = np.arange(len(starts))
    for _ in range(100):
        v = rng.normal(size=(len(todo), starts.shape[1]))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        g = starts[todo] + v * rng.uniform(0, radius, size=(len(todo), 1))
        ok = np.all((g >= lo) & (g <= hi), axis=1)
        goals[todo[ok]] = g[ok]
        todo = todo[~ok]
        if len(todo) == 0:
            return goals
    goals[todo] = uniform_points(rng, lo, hi, len(todo))
    return goals


def prune_cache(cache: Path, max_mb: float, keep: Path | None = None) -> list[Path]:
    """Delete the least recently used sample (and roadmap) files in ``cache`` until they total
    at most ``max_mb`` (``keep`` always stays). Returns the deleted paths."""
    entries = []
    for f in [*cache.glob("samples-*.npz"), *cache.glob("roadmap-*.npz")]:
        try:
            st = f.stat()
        except OSError:
            continue  # removed meanwhile by another run
        entries.append((st.st_mtime, st.st_size, f))
    total = sum(e[1] for e in entries)
    gone = []
    for _, size, f in sorted(entries, key=lambda e: e[0]):
        if total <= max_mb * 1e6:
            break
        if keep is not None and f == keep:
            continue
        try:
            f.unlink()
        except OSError:
            continue
        total -= size
        gone.append(f)
    return gone


BATCH_FIELDS = ("qs", "qg", "ss", "sg", "ns", "ng")


def cached_arrays(prefix: str, key: dict, names: Sequence[str], build: Callable[[], dict[str, np.ndarray]],
                  cache_dir: str | None = None, cache_max_mb: float = 1024.0) -> dict[str, np.ndarray]:
    """The arrays ``names`` that ``build()`` makes, kept in the cache as PREFIX-<hash of key>.npz:
    read back when present (and marked recently used, so pruning spares it), built again when
    missing or damaged, then stored and the cache pruned to cache_max_mb. key: what the arrays
    depend on (JSON-serialisable); cache_dir None: $NTRL_CACHE or ~/.cache/ntrl."""
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]
    cache = Path(cache_dir) if cache_dir else default_cache_dir()
    path = cache / f"{prefix}-{digest}.npz"
    if path.exists():
        try:
            with np.load(path) as z:
                arrays = {k: z[k] for k in names}
            os.utime(path)  # recently used: the last to be pruned
            return arrays
        except (OSError, ValueError, KeyError):
            pass  # a damaged cache entry is simply rebuilt
    arrays = build()
    try:
        cache.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")  # two runs may build the same entry at once
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
        prune_cache(cache, cache_max_mb, keep=path)
    except OSError:
        pass  # caching is an optimisation; a read-only home must not stop training
    return arrays


#: part of every sample cache key: raise it whenever _draw_pairs would draw other pairs from the
#: same settings, so that no run trains on an older builder's entries
SAMPLES_BUILDER = 1


def make_samples(robot: Robot, speed: SpeedField, cfg: SampleConfig) -> Batch:
    """All n_pairs training pairs (float32 tensors), from the cache when present."""
    key = {"builder": SAMPLES_BUILDER, "geo": geometry_fingerprint(robot), "speed": asdict(speed.cfg),
           "samples": {k: v for k, v in asdict(cfg).items() if not k.startswith("cache_")}}
    arrays = cached_arrays("samples", key, BATCH_FIELDS, lambda: _draw_pairs(robot, speed, cfg), cfg.cache_dir,
                           cfg.cache_max_mb)
    return Batch(*(torch.from_numpy(arrays[k]) for k in BATCH_FIELDS))


def _draw_pairs(robot: Robot, speed: SpeedField, cfg: SampleConfig) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(cfg.seed)
    lo, hi = robot.lower, robot.upper
    n_near = int(round(cfg.near_fraction * cfg.n_pairs))
    starts = np.concatenate([near_band_points(robot, speed, rng, n_near),
                             uniform_points(rng, lo, hi, cfg.n_pairs - n_near)])
    rng.shuffle(starts)
    radius = cfg.goal_radius if cfg.goal_radius is not None else float(np.sqrt(robot.dof))
    goals = goals_around(rng, starts, lo, hi, radius)
    # half the pairs swap ends so the near-obstacle band feeds both arguments symmetrically
    swap = rng.random(len(starts)) < 0.5
    starts[swap], goals[swap] = goals[swap], starts[swap].copy()
    arrays = {"qs": starts, "qg": goals}
    for name, q in (("s", starts), ("g", goals)):
        ss, ns = [], []
        for chunk in np.array_split(q, max(1, len(q) // 20000)):
            s, n = speed.speed_and_normal(torch.from_numpy(chunk))
            ss.append(s.numpy())
            ns.append(n.numpy())
        arrays["s" + name] = np.concatenate(ss)
        arrays["n" + name] = np.concatenate(ns)
    return {k: v.astype(np.float32) for k, v in arrays.items()}
