"""The roadmap of travel times: upper bounds that stay close in free space, edges that never
cross obstacles, the cache, the settings it refuses, and its loss term in training."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from ntrl_core.config import ConfigError, RunConfig, defaults_for_kind
from ntrl_core.losses import roadmap_loss
from ntrl_core.model import ModelConfig
from ntrl_core.roadmap import RoadmapConfig, build_roadmap, make_roadmap
from ntrl_core.robot import PointRobot
from ntrl_core.samples import SampleConfig, make_samples
from ntrl_core.scene import Scene
from ntrl_core.scene.boxes import Boxes
from ntrl_core.speed import SpeedConfig, SpeedField
from ntrl_core.train import train

torch.set_num_threads(1)


def _free(d_max: float = 0.002) -> tuple[PointRobot, SpeedField]:
    robot = PointRobot(Scene(2, [0, 0], [1, 1]))
    return robot, SpeedField(robot, SpeedConfig(d_min=d_max / 2, d_max=d_max), "generic")


def _pairs(rm) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every (source, node) pair: positions (M N, dof) twice and T_G (M N,)."""
    nodes, src, t = rm.nodes.numpy(), rm.sources.numpy(), rm.times.numpy()
    a = np.repeat(nodes[src], len(nodes), axis=0)
    b = np.tile(nodes, (len(src), 1))
    return a, b, t.ravel()


def test_free_space_times_bound_the_straight_line_from_above_and_stay_close():
    robot, speed = _free()  # S* = 1 beyond 0.002 of the bounds
    rm = build_roadmap(robot, speed, RoadmapConfig(nodes=3000, neighbours=24, sources=20))
    a, b, t = _pairs(rm)
    d = np.linalg.norm(a - b, axis=1)
    # only nodes too close to a wall for any edge to be certified are cut off
    ok = np.isfinite(t)
    assert ok.mean() > 0.98
    far = ok & (d > 0.2)
    assert np.all(t[ok] >= d[ok] - 1e-5)  # a path in the graph is a path: never shorter than the chord
    ratio = t[far] / d[far]
    assert np.median(ratio) < 1.03 and np.percentile(ratio, 99) < 1.06, (np.median(ratio), ratio.max())


def test_a_wall_with_a_door_is_gone_around_never_through():
    # a wall across the box at x = 0.5 (unit x = 0), with a door in the top fifth
    wall = Boxes(np.array([[0.5, 0.4]]), np.array([[0.04, 0.8]]))
    robot = PointRobot(Scene(2, [0, 0], [1, 1], [wall]))
    speed = SpeedField(robot, SpeedConfig(d_min=0.001, d_max=0.002), "generic")
    rm = build_roadmap(robot, speed, RoadmapConfig(nodes=4000, neighbours=24, sources=30, seed=3))
    a, b, t = _pairs(rm)
    ok = np.isfinite(t)
    assert ok.mean() > 0.97  # only nodes too close to a wall for any certified edge are cut off
    across = ok & (np.sign(a[:, 0]) != np.sign(b[:, 0])) & (np.abs(a[:, 0]) > 0.05) & (np.abs(b[:, 0]) > 0.05)
    assert across.sum() > 1000
    # a path across passes x = 0 in the door, y in [0.3, 0.5] (unit coordinates): no graph
    # path is shorter than the shortest through the door
    door = np.stack([np.zeros(41), np.linspace(0.3, 0.5, 41)], axis=1)
    via = (np.linalg.norm(a[across, None] - door[None], axis=-1)
           + np.linalg.norm(b[across, None] - door[None], axis=-1)).min(axis=1)
    assert np.all(t[across] >= via - 1e-4)
    assert np.median(t[across] / via) < 1.05


def test_unreachable_nodes_are_never_drawn():
    # a full wall splits the box: half the pairs have no path
    wall = Boxes(np.array([[0.5, 0.5]]), np.array([[0.04, 1.2]]))
    robot = PointRobot(Scene(2, [0, 0], [1, 1], [wall]))
    speed = SpeedField(robot, SpeedConfig(d_min=0.001, d_max=0.002), "generic")
    rm = build_roadmap(robot, speed, RoadmapConfig(nodes=1500, neighbours=16, sources=10))
    a, b, t = _pairs(rm)
    same = np.sign(a[:, 0]) == np.sign(b[:, 0])
    assert np.isinf(t[~same]).all() and np.isfinite(t[same]).mean() > 0.97
    qa, qb, tg = rm.draw(500, torch.Generator().manual_seed(0))
    assert len(tg) == 500 and torch.isfinite(tg).all() and (tg > 0).all()
    assert torch.all(torch.sign(qa[:, 0]) == torch.sign(qb[:, 0]))
    # either argument may hold the source
    src = rm.nodes[rm.sources]
    at_a = (qa[:, None] == src[None]).all(-1).any(-1)
    at_b = (qb[:, None] == src[None]).all(-1).any(-1)
    assert 0.3 < float(at_a.float().mean()) < 0.7 and bool((at_a | at_b).all())


def test_slow_bands_cost_their_time():
    # S* = d / d_max near the bounds: the same chord costs more near a wall than mid-box
    robot, speed = _free(d_max=0.2)
    rm = build_roadmap(robot, speed, RoadmapConfig(nodes=3000, neighbours=24, sources=40, seed=1))
    a, b, t = _pairs(rm)
    d = np.linalg.norm(a - b, axis=1)
    mid = (np.abs(a).max(1) < 0.2) & (np.abs(b).max(1) < 0.2) & (d > 0.1)
    assert mid.sum() > 50
    ratio = t[mid] / d[mid]
    assert np.all(ratio >= 1 - 1e-5) and np.median(ratio) < 1.04  # S* = 1 in the middle: the chord
    edge = (np.abs(a[:, 1] + 0.45) < 0.02) & (np.abs(b[:, 1] + 0.45) < 0.02) & (d > 0.3)
    assert edge.sum() > 5
    # along y = -0.45, 0.05 from the wall (S* = 0.25): the chord's time or the climb to faster
    # ground, either far above the chord's length
    assert np.all(t[edge] > 1.3 * d[edge])


def test_an_edge_between_mutual_neighbours_is_certified_once(monkeypatch):
    from scipy.spatial import cKDTree

    import ntrl_core.roadmap as roadmap

    robot, speed = _free()
    nodes = np.random.default_rng(3).uniform(0.05, 0.95, size=(400, 2)) - 0.5
    monkeypatch.setattr(roadmap, "sample_free_uniform", lambda *a, **k: nodes)  # no clearance calls there
    seen = []
    real = robot.exact_clearance
    monkeypatch.setattr(robot, "exact_clearance", lambda q: seen.append(len(q)) or real(q))
    cfg = RoadmapConfig(nodes=400, neighbours=8, sources=5, edge_samples=5)
    build_roadmap(robot, speed, cfg)
    _, nb = cKDTree(nodes).query(nodes, cfg.neighbours + 1)
    edges = {frozenset((a, int(b))) for a, row in enumerate(nb) for b in row[1:]}
    assert len(edges) < 400 * 8  # mutual neighbours exist, so counting each once matters
    assert sum(seen) == cfg.edge_samples * len(edges)


def test_roadmaps_are_cached_by_geometry_speed_and_graph_settings(tmp_path, monkeypatch):
    import os

    import ntrl_core.roadmap as roadmap

    builds = []
    real = roadmap.build_roadmap
    monkeypatch.setattr(roadmap, "build_roadmap", lambda *a, **k: builds.append(1) or real(*a, **k))
    robot, speed = _free()
    cfg = RoadmapConfig(nodes=600, neighbours=8, sources=5)
    r1 = make_roadmap(robot, speed, cfg, str(tmp_path))
    (entry,) = tmp_path.glob("roadmap-*.npz")
    os.utime(entry, (1.0, 1.0))
    # the loss term's settings do not make a new graph: read back, not built, and marked recently
    # used so that the cache's pruning spares it
    r2 = make_roadmap(robot, speed, RoadmapConfig(nodes=600, neighbours=8, sources=5, weight=3.0, pairs=7),
                      str(tmp_path))
    assert len(builds) == 1 and entry.stat().st_mtime > 1e9
    assert len(list(tmp_path.glob("roadmap-*.npz"))) == 1
    assert torch.equal(r1.times, r2.times) and torch.equal(r1.nodes, r2.nodes)
    # the stretch scales the cached graph's times, it builds no other graph
    r4 = make_roadmap(robot, speed, RoadmapConfig(nodes=600, neighbours=8, sources=5, stretch=0.25), str(tmp_path))
    assert len(builds) == 1 and len(list(tmp_path.glob("roadmap-*.npz"))) == 1
    finite = torch.isfinite(r1.times)
    assert torch.allclose(r4.times[finite] * 1.25, r1.times[finite]) and torch.isinf(r4.times[~finite]).all()
    make_roadmap(robot, speed, RoadmapConfig(nodes=600, neighbours=8, sources=5, seed=1), str(tmp_path))
    assert len(list(tmp_path.glob("roadmap-*.npz"))) == 2
    # a damaged entry is rebuilt, not trusted
    for f in tmp_path.glob("roadmap-*.npz"):
        f.write_bytes(b"not a zip")
    r3 = make_roadmap(robot, speed, cfg, str(tmp_path))
    assert torch.equal(r3.times, r1.times) and len(builds) == 3
    # a changed builder never reads an older builder's entry
    monkeypatch.setattr(roadmap, "ROADMAP_BUILDER", roadmap.ROADMAP_BUILDER + 1)
    make_roadmap(robot, speed, cfg, str(tmp_path))
    assert len(builds) == 4


@pytest.mark.parametrize("text", ["nodes: -1", "nodes: 10\n  neighbours: 10", "nodes: 100\n  sources: 0",
                                  "nodes: 100\n  edge_samples: 1", "nodes: 100\n  weight: -1",
                                  "nodes: 2.5", "nodes: 100\n  stretch: -0.1", "nodes: 100\n  stretch: 1.0"])
def test_config_refuses_roadmaps_that_cannot_work(tmp_path, text):
    p = tmp_path / "c.yaml"
    p.write_text("roadmap:\n  " + text + "\n")
    with pytest.raises(ConfigError, match="roadmap"):
        RunConfig.from_yaml(p)


def test_roadmap_loss_is_the_mean_squared_gap():
    class Half:
        def __call__(self, qs, qg, ctx=None):
            return 0.5 * (qs - qg).norm(dim=-1)

    qa, qb = torch.zeros(4, 2), torch.tensor([[1.0, 0.0], [0.0, 2.0], [3.0, 0.0], [0.0, 4.0]])
    t = torch.tensor([1.0, 1.0, 1.0, 1.0])
    assert float(roadmap_loss(Half(), qa, qb, t)) == pytest.approx((0.25 + 0 + 0.25 + 1.0) / 4)


def test_training_with_a_roadmap_fits_its_anchors_and_logs_the_term(tmp_path):
    # a wall with a door: the anchors carry the way round it, which the field must learn
    wall = Boxes(np.array([[0.5, 0.4]]), np.array([[0.04, 0.8]]))
    robot = PointRobot(Scene(2, [0, 0], [1, 1], [wall]))
    speed = SpeedField(robot, SpeedConfig(d_min=0.005, d_max=0.01), "generic")
    cfg = RunConfig()
    cfg.model = ModelConfig(n_freq=16, width=48, blocks=1, latent=64, sigma=0.5)
    cfg.train.epochs, cfg.train.batch_size, cfg.train.steps_per_epoch, cfg.train.lr = 16, 256, 5, 3e-3
    cfg.samples = SampleConfig(n_pairs=4000, cache_dir=str(tmp_path))
    cfg.roadmap = RoadmapConfig(nodes=1500, neighbours=16, sources=40, pairs=256, weight=1.0)
    samples = make_samples(robot, speed, cfg.samples)
    model, records = train(robot, samples, cfg, tmp_path / "run", progress=False, speed=speed)
    assert all(np.isfinite(r["roadmap"]) for r in records)
    assert records[-1]["roadmap"] < 0.25 * records[0]["roadmap"]
    # the same run with the term weighted 0 (still logged, never trained): the anchors' fit is
    # the term's doing, not the other terms'
    cfg.roadmap = RoadmapConfig(nodes=1500, neighbours=16, sources=40, pairs=256, weight=0.0)
    plain, plain_records = train(robot, samples, cfg, tmp_path / "plain", progress=False, speed=speed)
    assert records[-1]["roadmap"] < 0.5 * plain_records[-1]["roadmap"]
    rm = make_roadmap(robot, speed, cfg.roadmap, str(tmp_path))
    qa, qb, tg = rm.draw(2000, torch.Generator().manual_seed(5))
    with torch.no_grad():
        rel = float((model(qa, qb) - tg).abs().mean() / tg.mean())
        rel_plain = float((plain(qa, qb) - tg).abs().mean() / tg.mean())
    assert rel < 0.15 and rel < 0.7 * rel_plain, (rel, rel_plain)


def test_training_fits_the_anchors_at_the_graph_times_divided_by_one_plus_the_stretch(tmp_path, monkeypatch):
    """The stretch reaches training: the same seed draws the same anchors, their targets scaled."""
    import ntrl_core.train as train_mod

    robot, speed = _free(0.05)
    cfg = RunConfig()
    cfg.model = ModelConfig(n_freq=8, width=16, blocks=1, latent=16)
    cfg.train.epochs, cfg.train.batch_size, cfg.train.steps_per_epoch = 1, 64, 2
    cfg.samples = SampleConfig(n_pairs=500, cache_dir=str(tmp_path))
    seen = []
    real = train_mod.roadmap_loss
    monkeypatch.setattr(train_mod, "roadmap_loss", lambda m, qa, qb, tg, ctx: seen.append((qa, qb, tg)) or
                        real(m, qa, qb, tg, ctx))
    samples = make_samples(robot, speed, cfg.samples)
    draws = {}
    for stretch in (0.0, 0.25):
        cfg.roadmap = RoadmapConfig(nodes=200, neighbours=8, sources=5, pairs=32, weight=1.0, stretch=stretch)
        seen.clear()
        train(robot, samples, cfg, tmp_path / f"run{stretch}", progress=False, speed=speed)
        draws[stretch] = [tuple(x.clone() for x in d) for d in seen]
    assert len(draws[0.0]) == len(draws[0.25]) == 2
    for (qa, qb, tg), (qa2, qb2, tg2) in zip(draws[0.0], draws[0.25], strict=True):
        assert torch.equal(qa, qa2) and torch.equal(qb, qb2)
        torch.testing.assert_close(tg2, tg / 1.25)


def test_measured_kinds_train_with_anchors_by_default_and_other_kinds_without():
    assert defaults_for_kind("maze", 2).roadmap.nodes == 20_000
    for kind in ("c3d", "indoor"):
        assert defaults_for_kind(kind, 3).roadmap.nodes == 20_000, kind
    for kind in ("generic", "arm"):
        assert defaults_for_kind(kind, 3).roadmap.nodes == 0, kind
    assert RunConfig().roadmap.nodes == 0
    # indoors the graph has twice the neighbours (RESULTS 3ae); the other kinds keep 64
    assert defaults_for_kind("indoor", 3).roadmap.neighbours == 128
    assert defaults_for_kind("maze", 2).roadmap.neighbours == defaults_for_kind("c3d", 3).roadmap.neighbours == 64
    # the mazes divide their anchors by the graph's measured excess (RESULTS 3af)
    assert defaults_for_kind("maze", 2).roadmap.stretch == 0.008 and RunConfig().roadmap.stretch == 0.0
    assert (defaults_for_kind("c3d", 3).roadmap.stretch, defaults_for_kind("indoor", 3).roadmap.stretch) == (0.03, 0.02)
    assert defaults_for_kind("generic", 3).roadmap.stretch == defaults_for_kind("arm", 7).roadmap.stretch == 0.0


def test_several_scenes_train_each_against_its_own_roadmap(tmp_path, monkeypatch):
    """The generalising model: each scene's anchors come from its own roadmap and are fitted under
    its own cloud's conditioning."""
    import ntrl_core.train as tr

    rng = np.random.default_rng(0)
    robots, samples, clouds = [], [], []
    for cx in (0.3, 0.7):
        scene = Scene(2, [0, 0], [1, 1], [Boxes(np.array([[cx, 0.5]]), np.array([[0.1, 0.4]]))])
        robot = PointRobot(scene)
        robots.append(robot)
        samples.append(make_samples(robot, SpeedField(robot, SpeedConfig(), "generic"),
                                    SampleConfig(n_pairs=2000, cache_dir=str(tmp_path))))
        clouds.append(torch.as_tensor(scene.surface_samples(256, rng), dtype=torch.float32))
    seen = []
    real = tr.roadmap_loss
    monkeypatch.setattr(tr, "roadmap_loss", lambda m, qa, qb, t, ctx: seen.append((qa, ctx)) or real(m, qa, qb, t, ctx))
    cfg = RunConfig()
    cfg.model = ModelConfig(n_freq=16, width=32, blocks=1, latent=64, point_cloud=True, tokens=8, token_dim=16)
    cfg.train.epochs, cfg.train.batch_size, cfg.train.steps_per_epoch = 3, 256, 2
    cfg.samples.cache_dir = str(tmp_path)
    cfg.roadmap = RoadmapConfig(nodes=600, neighbours=12, sources=16, pairs=128)
    _, records = train(robots, samples, cfg, progress=False, cloud=clouds)
    assert len(list(tmp_path.glob("roadmap-*.npz"))) == 2 and all(np.isfinite(r["roadmap"]) for r in records)
    assert len(seen) == 3 * 2 * 2  # epochs x steps x scenes
    # anchors alternate between the scenes, each under its own cloud's tokens, none in its box
    for k, (qa, _) in enumerate(seen):
        box_x = (0.3, 0.7)[k % 2] - 0.5  # unit coordinates of that scene's box centre
        inside = (torch.abs(qa[:, 0] - box_x) < 0.05) & (torch.abs(qa[:, 1]) < 0.2)
        assert not bool(inside.any())
    assert all(not torch.equal(seen[k][1], seen[k + 1][1]) for k in range(0, len(seen), 2))


def test_anchors_need_a_speed_field_not_just_any_callable(tmp_path):
    robot, speed = _free()
    cfg = RunConfig()
    cfg.model = ModelConfig(n_freq=8, width=16, blocks=1, latent=16)
    cfg.train.epochs, cfg.train.batch_size = 1, 64
    cfg.samples = SampleConfig(n_pairs=500, cache_dir=str(tmp_path))
    cfg.roadmap = RoadmapConfig(nodes=300, neighbours=8, sources=4)
    samples = make_samples(robot, speed, cfg.samples)
    with pytest.raises(ValueError, match="SpeedField"):
        train(robot, samples, cfg, progress=False, speed=lambda q: torch.ones(len(q)))
    _, records = train(robot, samples, cfg, progress=False, speed=speed)
    assert np.isfinite(records[0]["roadmap"])
