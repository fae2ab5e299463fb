"""A roadmap of travel times from the obstacle geometry alone: anchors for the time field.

Nodes are free configurations drawn uniformly; each links to its k nearest neighbours by a
straight edge that clearance samples certify (Lipschitz bound, as the planners' segments), and
an edge costs its length times the trapezoid mean of 1 / S* along it. Shortest paths from M
source nodes (Dijkstra) then give travel times T_G(source, node) with impassable obstacles.

A path in the graph is a path in the scene, so T_G bounds the true travel time from above; in
the mazes 20000 nodes with 64 neighbours put it 0.5-0.8 % above fast marching on 1024 cells
(median per source, docs/RESULTS.md 3af; 32 neighbours: 1.2 %, 3n); in 3D, 27 nodes a side,
3-4 % (128 neighbours: 1.5-2.7 %, 3ae). The field followed the anchors up; divided by that
excess (RoadmapConfig.stretch) they gave lower fields on all six maze pairs and all seven 3D
scenes measured (3af). The Eikonal and TD terms tie T to its neighbours only, and whole
branches of a maze settle at the wrong level (docs/RESULTS.md 3k); these anchors tie distant
points together directly (3n: 9.3 -> 1.5 % on maze_a in ten minutes).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree
from tqdm.auto import tqdm

from .robot import Robot, lipschitz_bound
from .samples import cached_arrays, geometry_fingerprint
from .scene.base import sample_free_uniform
from .speed import SpeedField


@dataclass
class RoadmapConfig:
    #: free nodes (0: no roadmap, the default)
    nodes: int = 0
    #: edges per node, to its nearest neighbours: the roadmap's stretch falls with it (16: 3 %,
    #: 32: 1.2 %, 64: 0.8 % above the truth in the mazes), its build time grows with it
    neighbours: int = 64
    #: nodes the shortest paths start from; the anchors are (source, any node) pairs
    sources: int = 512
    #: clearance samples per edge, ends included
    edge_samples: int = 9
    #: the loss term: weight * mean (T - T_G)^2 over ``pairs`` anchors per step and scene
    weight: float = 1.0
    pairs: int = 2000
    #: the graph's expected fraction above the truth: the anchors' targets are T_G / (1 + stretch).
    #: A graph path is an upper bound, so unscaled anchors hold the field high (0: as built)
    stretch: float = 0.0
    seed: int = 0


class Roadmap:
    """nodes (N, dof) float32 unit coordinates; sources (M,) node indices; times (M, N) float32
    shortest-path travel times from each source (inf where unreachable)."""

    def __init__(self, nodes: np.ndarray, sources: np.ndarray, times: np.ndarray) -> None:
        self.nodes = torch.as_tensor(nodes, dtype=torch.float32)
        self.sources = torch.as_tensor(sources, dtype=torch.long)
        self.times = torch.as_tensor(times, dtype=torch.float32)

    def draw(self, k: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """k anchors (fewer only if the roadmap is nearly disconnected): (qa (k, dof), qb (k, dof),
        T_G (k,)); the source is at either end at random, as T's arguments are both trained."""
        M, N = self.times.shape
        a = torch.randint(M, (2 * k,), generator=gen)
        b = torch.randint(N, (2 * k,), generator=gen)
        t = self.times[a, b]
        keep = torch.isfinite(t) & (t > 0)
        a, b, t = a[keep][:k], b[keep][:k], t[keep][:k]
        qa, qb = self.nodes[self.sources[a]], self.nodes[b]
        swap = torch.rand(len(t), generator=gen) < 0.5
        qa, qb = torch.where(swap[:, None], qb, qa), torch.where(swap[:, None], qa, qb)
        return qa, qb, t


def build_roadmap(robot: Robot, speed: SpeedField, cfg: RoadmapConfig, chunk: int = 50_000,
                  progress: bool = False) -> Roadmap:
    """The roadmap of ``cfg`` (nodes > 0) over robot's free space, S* from ``speed``, with the
    graph's own times (``cfg.stretch`` is applied by make_roadmap, which training uses). progress: a
    bar over the edge checks (15 s for a maze's default roadmap on a quiet 2-core CPU, RESULTS 3o)."""
    if cfg.nodes <= cfg.neighbours or cfg.edge_samples < 2 or cfg.sources < 1:
        raise ValueError("roadmap: need nodes > neighbours, edge_samples >= 2 and sources >= 1")
    rng = np.random.default_rng(cfg.seed)
    # (drawn 2x what is missing per round, at least 4096: the draw the measured roadmaps had)
    nodes = sample_free_uniform(robot.lower, robot.upper, robot.exact_clearance, cfg.nodes, rng, oversample=2,
                                min_batch=4096, tries=200)
    dist, nb = cKDTree(nodes).query(nodes, cfg.neighbours + 1)
    i = np.repeat(np.arange(len(nodes)), cfg.neighbours)
    j, length = nb[:, 1:].ravel(), dist[:, 1:].ravel()
    # two nodes that are each other's neighbours share one edge: certify and cost it once
    # (the graph is undirected, and the certificate and the cost are the same either way)
    lo_, hi_ = np.minimum(i, j), np.maximum(i, j)
    _, first = np.unique(lo_ * len(nodes) + hi_, return_index=True)
    i, j, length = lo_[first], hi_[first], length[first]
    s = np.linspace(0.0, 1.0, cfg.edge_samples)
    L = lipschitz_bound(robot)
    cost = np.full(len(i), np.inf)
    for lo in tqdm(range(0, len(i), chunk), desc="roadmap edges", disable=not progress, leave=False):
        e = slice(lo, lo + chunk)
        a, d = nodes[i[e]], nodes[j[e]] - nodes[i[e]]
        pts = a[:, None, :] + s[None, :, None] * d[:, None, :]
        c = robot.exact_clearance(pts.reshape(-1, robot.dof)).reshape(len(a), len(s))
        # every sample clears half the spacing: the whole edge is free (clearance is L-Lipschitz)
        ok = (c > L * length[e, None] / (2 * (len(s) - 1))).all(axis=1)
        inv = 1.0 / speed.from_distance(torch.from_numpy(c)).numpy()
        mean_inv = (inv[:, 1:] + inv[:, :-1]).sum(axis=1) / (2 * (len(s) - 1))
        cost[e] = np.where(ok, length[e] * mean_inv, np.inf)
    keep = np.isfinite(cost)
    graph = csr_matrix((cost[keep], (i[keep], j[keep])), shape=(len(nodes), len(nodes)))
    sources = rng.choice(len(nodes), size=min(cfg.sources, len(nodes)), replace=False)
    times = dijkstra(graph, directed=False, indices=sources).astype(np.float32)
    if not (np.isfinite(times) & (times > 0)).any():
        raise ValueError("roadmap: no certified edge joins any two nodes; the free space is too narrow "
                         "for its neighbours' distance (raise nodes)")
    return Roadmap(nodes.astype(np.float32), sources, times)


#: part of every roadmap cache key: raise it whenever build_roadmap would build another graph or
#: other times from the same settings
ROADMAP_BUILDER = 1


def make_roadmap(robot: Robot, speed: SpeedField, cfg: RoadmapConfig, cache_dir: str | None = None,
                 cache_max_mb: float = 1024.0, progress: bool = False) -> Roadmap:
    """build_roadmap, from the sample cache when the same geometry, speed and graph settings were
    built before (the loss term's weight and pairs do not change the graph, and the stretch only
    scales its times after the build)."""
    key = {"builder": ROADMAP_BUILDER, "geo": geometry_fingerprint(robot), "speed": asdict(speed.cfg),
           "roadmap": {k: v for k, v in asdict(cfg).items() if k not in ("weight", "pairs", "stretch")}}

    def build() -> dict[str, np.ndarray]:
        rm = build_roadmap(robot, speed, cfg, progress=progress)
        return {"nodes": rm.nodes.numpy(), "sources": rm.sources.numpy(), "times": rm.times.numpy()}

    z = cached_arrays("roadmap", key, ("nodes", "sources", "times"), build, cache_dir, cache_max_mb)
    return Roadmap(z["nodes"], z["sources"], z["times"] / np.float32(1.0 + cfg.stretch))
