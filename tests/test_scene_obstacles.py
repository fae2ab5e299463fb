"""Obstacle kinds against brute force, torch vs exact, gradients, and the Scene around them."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from ntrl_core.scene import Boxes, Obstacle, OccupancyImage, PointCloud, Scene, SceneError, TriangleMesh
from ntrl_core.scene.mesh import winding_number


def _rect_dist(p, lo, hi):
    """Brute-force distance from points p (N, 2) to rectangles [lo, hi] (K, 2) -> (N, K)."""
    q = np.maximum(np.maximum(lo[None] - p[:, None], p[:, None] - hi[None]), 0)
    return np.linalg.norm(q, axis=-1)


# --- boxes -----------------------------------------------------------------------------------
def _box_brute(x, center, size, rot):
    """Box SDF by clipping in the box frame (closest point), independent of the max-formula."""
    local = (x - center) @ rot
    h = size / 2
    out = np.linalg.norm(local - np.clip(local, -h, h), axis=-1)
    inside = np.all(np.abs(local) < h, axis=-1)
    return np.where(inside, -np.min(h - np.abs(local), axis=-1), out)


unit = st.floats(-1, 1, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(
    c=st.lists(unit, min_size=3, max_size=3),
    s=st.lists(st.floats(0.05, 1.0), min_size=3, max_size=3),
    q=st.lists(unit, min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 0.1),
    p=st.lists(st.floats(-2, 2, allow_nan=False), min_size=3, max_size=3),
)
def test_box_sdf_matches_brute_force(c, s, q, p):
    q = np.array(q) / np.linalg.norm(q)
    b = Boxes([c], [s], quaternion=[q])
    x = np.array([p])
    want = _box_brute(x, np.array(c), np.array(s), b.rotation[0])
    np.testing.assert_allclose(b.exact_distance(x), want, atol=1e-12)
    got = b.distance(torch.tensor(x)).numpy()
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_box_surface_is_zero_and_dense_samples_bound_distance():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(3, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    b = Boxes(rng.uniform(-1, 1, (3, 3)), rng.uniform(0.2, 0.8, (3, 3)), quaternion=q)
    surf = b.surface_samples(20000, rng)
    assert np.abs(b.exact_distance(surf)).max() < 1e-12
    x = rng.uniform(-2, 2, (300, 3))
    d = b.exact_distance(x)
    out = d > 0
    nearest = np.linalg.norm(x[out, None] - surf[None], axis=-1).min(1)
    assert np.all(nearest >= d[out] - 1e-12)  # a true surface point is never closer than d
    assert np.all(nearest - d[out] < 0.05)  # and dense samples get close to it


def test_box_2d_angle_equals_quaternion_and_roundtrip():
    a = np.array([0.3, -1.1])
    b1 = Boxes([[0, 0], [1, 1]], [[1, 0.5], [0.3, 0.6]], angle=a)
    q = np.stack([np.zeros(2), np.zeros(2), np.sin(a / 2), np.cos(a / 2)], -1)
    b2 = Boxes([[0, 0], [1, 1]], [[1, 0.5], [0.3, 0.6]], quaternion=q)
    x = np.random.default_rng(1).uniform(-1, 2, (500, 2))
    np.testing.assert_allclose(b1.exact_distance(x), b2.exact_distance(x), atol=1e-12)
    np.testing.assert_allclose(b1.quaternions(), q, atol=1e-12)
    want = np.minimum(*[_box_brute(x, b1.center[i], b1.size[i], b1.rotation[i]) for i in range(2)])
    np.testing.assert_allclose(b1.exact_distance(x), want, atol=1e-12)
    np.testing.assert_allclose(b1.distance(torch.tensor(x)).numpy(), want, atol=1e-12)


def test_box_quaternion_roundtrip_3d():
    rng = np.random.default_rng(2)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.sign(q[:, 3:4])
    b = Boxes(np.zeros((50, 3)), np.ones((50, 3)), quaternion=q)
    np.testing.assert_allclose(b.quaternions(), q, atol=1e-10)


def test_box_gradcheck_and_bounds():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(4, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    b = Boxes(rng.uniform(-1, 1, (4, 3)), rng.uniform(0.2, 0.8, (4, 3)), quaternion=q)
    x = torch.tensor(rng.uniform(-1.5, 1.5, (20, 3)), requires_grad=True)
    assert torch.autograd.gradcheck(b.distance, (x,), eps=1e-7, atol=1e-5)
    lo, hi = b.bounds()
    k = b.corners().reshape(-1, 3)
    assert np.all(k >= lo - 1e-12) and np.all(k <= hi + 1e-12)


@pytest.mark.parametrize(
    "kw",
    [
        dict(center=[[0, 0, 0]], size=[[1, -1, 1]]),
        dict(center=[[0, 0, 0]], size=[[1, 1]]),
        dict(center=[[0, 0, 0]], size=[[1, 1, 1]], quaternion=[[0, 0, 0, 0]]),
        dict(center=[[0, 0, 0]], size=[[1, 1, 1]], quaternion=[[0, 0, 0, 2]]),
        dict(center=[[0, 0]], size=[[1, 1]], quaternion=[[1, 0, 0, 0]]),
    ],
)
def test_box_rejects_bad_input(kw):
    with pytest.raises(SceneError):
        Boxes(**kw)


# --- occupancy image -------------------------------------------------------------------------
def _image_brute(im: OccupancyImage, x: np.ndarray) -> np.ndarray:
    h, w = im.occupied.shape
    px, py = im.pixel
    r, c = np.mgrid[0:h, 0:w]
    lo = np.stack([im.lower[0] + c * px, im.upper[1] - (r + 1) * py], -1).reshape(-1, 2)
    hi = lo + im.pixel
    occ = im.occupied.reshape(-1)
    d_obs = _rect_dist(x, lo[occ], hi[occ]).min(1) if occ.any() else np.full(len(x), np.inf)
    d_free = _rect_dist(x, lo[~occ], hi[~occ]).min(1) if (~occ).any() else np.full(len(x), np.inf)
    # the plane outside the image is free too
    to_border = np.minimum(x - im.lower, im.upper - x).min(1)
    inside_img = to_border > 0
    d_free = np.where(inside_img, np.minimum(d_free, to_border), 0.0)
    ins = im.inside(x)
    return np.where(ins, -d_free, d_obs)


@pytest.mark.parametrize(
    "seed,shape,upper", [(0, (13, 17), (3.0, 1.0)), (1, (20, 9), (1.0, 5.0)), (2, (30, 30), (1, 1))]
)
def test_image_matches_brute_force(seed, shape, upper):
    rng = np.random.default_rng(seed)
    occ = rng.uniform(size=shape) < 0.35
    im = OccupancyImage(occ, [0.0, 0.0], upper)
    x = rng.uniform(-0.3, np.array(upper) + 0.3, (3000, 2))
    want = _image_brute(im, x)
    np.testing.assert_allclose(im.exact_distance(x), want, atol=1e-12)
    np.testing.assert_allclose(im.distance(torch.tensor(x)).numpy(), want, atol=1e-12)


def test_image_sparse_obstacles_far_points_exact():
    """A few isolated pixels: the k nearest centres are not enough, certification must grow k."""
    occ = np.zeros((64, 64), dtype=bool)
    occ[[3, 40, 60, 10, 50], [5, 30, 2, 60, 50]] = True
    occ[20:24, 20:60] = True
    im = OccupancyImage(occ, [0, 0], [2.0, 1.0])
    x = np.random.default_rng(0).uniform(-1, 3, (4000, 2))
    np.testing.assert_allclose(im.exact_distance(x), _image_brute(im, x), atol=1e-12)


def test_image_from_file_orientation_and_gradcheck(tmp_path):
    from PIL import Image

    g = np.full((10, 20), 255, dtype=np.uint8)
    g[0, 0] = 0  # top-left pixel: upper y bound, lower x bound
    g[9, 19] = 100  # bottom-right, darker than 128
    g[5, 5] = 200  # light gray: free
    Image.fromarray(np.stack([g] * 3, -1)).save(tmp_path / "a.png")
    im = OccupancyImage.from_file(tmp_path / "a.png", [0, 0], [2, 1])
    assert im.occupied.sum() == 2
    assert im.inside(np.array([[0.05, 0.95], [1.95, 0.05]])).all()
    assert not im.inside(np.array([[0.55, 0.45]])).any()
    x = torch.tensor([[0.4, 0.7], [1.5, 0.3], [0.05, 0.93], [1.2, 0.8]], dtype=torch.float64)
    x.requires_grad_(True)
    assert torch.autograd.gradcheck(im.distance, (x,), eps=1e-7, atol=1e-6)
    s = im.surface_samples(500, np.random.default_rng(0))
    assert np.abs(im.exact_distance(s)).max() < 1e-12
    lo, hi = im.bounds()
    np.testing.assert_allclose([lo, hi], [[0, 0], [2, 1]], atol=1e-12)


def test_image_errors(tmp_path):
    (tmp_path / "bad.png").write_bytes(b"not a png")
    with pytest.raises(SceneError, match="cannot read image"):
        OccupancyImage.from_file(tmp_path / "bad.png", [0, 0], [1, 1])
    with pytest.raises(SceneError, match="not found"):
        OccupancyImage.from_file(tmp_path / "none.png", [0, 0], [1, 1])


# --- triangle mesh ---------------------------------------------------------------------------
def _mesh_parts():
    a = trimesh.creation.icosphere(subdivisions=1, radius=0.4).apply_translation([0.5, 0.2, 0.1])
    b = trimesh.creation.box(extents=[0.5, 0.3, 0.9]).apply_translation([-0.4, -0.2, 0.0])
    return trimesh.util.concatenate([a, b])


def _mesh_brute(m: trimesh.Trimesh, x: np.ndarray) -> np.ndarray:
    tri = m.triangles
    n, f = len(x), len(tri)
    cp = trimesh.triangles.closest_point(np.repeat(tri[None], n, 0).reshape(-1, 3, 3), np.repeat(x, f, 0))
    return np.linalg.norm(cp.reshape(n, f, 3) - x[:, None], axis=-1).min(1)


def test_mesh_exact_matches_brute_force_and_sign():
    m = _mesh_parts()
    ob = TriangleMesh(m.vertices, m.faces, n_samples=20000)
    assert ob.watertight
    rng = np.random.default_rng(0)
    near = ob.surface_samples(100, rng) + rng.normal(0, 0.01, (100, 3))
    x = np.concatenate([rng.uniform(-1.2, 1.2, (400, 3)), near])
    want = _mesh_brute(m, x)
    np.testing.assert_allclose(ob.unsigned_distance(x), want, atol=1e-12)
    inside = np.abs(winding_number(x, m.triangles)) > 0.5
    d = ob.exact_distance(x)
    np.testing.assert_array_equal(d < 0, inside)
    np.testing.assert_allclose(np.abs(d), want, atol=1e-12)


def test_mesh_torch_within_sample_spacing_and_exact_mode():
    m = _mesh_parts()
    ob = TriangleMesh(m.vertices, m.faces, n_samples=20000)
    rng = np.random.default_rng(1)
    x = rng.uniform(-1.2, 1.2, (2000, 3))
    exact = ob.exact_distance(x)
    got = ob.distance(torch.tensor(x)).numpy()
    far = np.abs(exact) > ob.sample_spacing
    np.testing.assert_array_equal(np.sign(got[far]), np.sign(exact[far]))
    err = np.abs(got) - np.abs(exact)
    assert err.min() >= -1e-12 and err.max() <= ob.sample_spacing + 1e-12
    ex = TriangleMesh(m.vertices, m.faces, n_samples=2000, torch_mode="exact")
    xt = torch.tensor(x[:50], requires_grad=True)
    np.testing.assert_allclose(ex.distance(xt).detach().numpy(), exact[:50], atol=1e-12)
    assert torch.autograd.gradcheck(ex.distance, (xt,), eps=1e-7, atol=1e-5)


def test_mesh_open_surface_is_unsigned_and_file_errors(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=float)
    ob = TriangleMesh(v, [[0, 1, 2], [1, 3, 2]])
    assert not ob.watertight
    x = np.array([[0.5, 0.5, -0.3], [0.5, 0.5, 0.2], [2, 0.5, 0]])
    np.testing.assert_allclose(ob.exact_distance(x), [0.3, 0.2, 1.0], atol=1e-12)
    (tmp_path / "bad.obj").write_text("this is not\na mesh\n")
    with pytest.raises(SceneError, match="bad.obj"):
        TriangleMesh.from_file(tmp_path / "bad.obj")
    with pytest.raises(SceneError, match="not found"):
        TriangleMesh.from_file(tmp_path / "none.obj")
    m = _mesh_parts()
    m.export(tmp_path / "ok.stl")
    ob = TriangleMesh.from_file(tmp_path / "ok.stl", n_samples=5000)
    assert ob.watertight and abs(ob.exact_distance(np.array([[0.5, 0.2, 0.1]]))[0] + 0.4) < 0.05


# --- point cloud -----------------------------------------------------------------------------
def test_cloud_brute_force_default_radius_and_gradcheck(tmp_path):
    rng = np.random.default_rng(0)
    p = rng.uniform(-1, 1, (500, 3))
    pc = PointCloud(p)
    nn = np.sort(np.linalg.norm(p[:, None] - p[None], axis=-1), axis=1)[:, 1]
    assert pc.radius == pytest.approx(0.5 * np.median(nn))
    x = rng.uniform(-1.5, 1.5, (300, 3))
    want = np.linalg.norm(x[:, None] - p[None], axis=-1).min(1) - pc.radius
    np.testing.assert_allclose(pc.exact_distance(x), want, atol=1e-12)
    np.testing.assert_allclose(pc.distance(torch.tensor(x)).numpy(), want, atol=1e-12)
    from ntrl_core.scene.base import query_workers

    assert query_workers(300) == 1 and query_workers(5000) == -1  # threads only for large queries
    xl = rng.uniform(-1.5, 1.5, (5000, 3))  # the threaded query gives the same answers
    np.testing.assert_allclose(pc.exact_distance(xl), np.linalg.norm(xl[:, None] - p[None], axis=-1).min(1) - pc.radius,
                               atol=1e-12)
    xt = torch.tensor(x[:20], requires_grad=True)
    assert torch.autograd.gradcheck(pc.distance, (xt,), eps=1e-7, atol=1e-6)
    s = pc.surface_samples(200, rng)
    assert np.all(pc.exact_distance(s) <= 1e-12)
    np.save(tmp_path / "c.npy", p[:, :2])
    assert PointCloud.from_file(tmp_path / "c.npy", radius=0.1).dim == 2
    trimesh.PointCloud(p).export(tmp_path / "c.ply")
    np.testing.assert_allclose(PointCloud.from_file(tmp_path / "c.ply").points, p, atol=1e-6)
    for bad in (np.zeros((5, 4)), np.array([[0.0, np.nan, 1.0]]), np.zeros((0, 3))):
        with pytest.raises(SceneError):
            PointCloud(bad)


# --- scene ------------------------------------------------------------------------------------
def test_scene_clearance_walls_units_and_combined_kinds():
    occ = np.zeros((20, 20), dtype=bool)
    occ[8:12, 8:12] = True
    im = OccupancyImage(occ, [0, 0], [4, 2])
    bx = Boxes([[0.5, 1.5]], [[0.4, 0.4]])
    pc = PointCloud(np.array([[3.5, 0.5]]), radius=0.1)
    sc = Scene(2, [0, 0], [4, 2], [im, bx, pc])
    rng = np.random.default_rng(0)
    x = rng.uniform([0, 0], [4, 2], (2000, 2))
    u = sc.to_unit(x)
    np.testing.assert_allclose(sc.from_unit(u), x, atol=1e-12)
    ut = torch.tensor(u)
    np.testing.assert_allclose(sc.to_unit(sc.from_unit(ut)).numpy(), u, atol=1e-12)
    walls = np.minimum(x - [0, 0], [4, 2] - x).min(1)
    obs = [ob.exact_distance(x) for ob in (im, bx, pc)]
    want = np.minimum.reduce([walls, *obs]) / sc.scale
    np.testing.assert_allclose(sc.exact_clearance(u), want, atol=1e-12)
    np.testing.assert_allclose(sc.clearance(ut).numpy(), want, atol=1e-12)
    # near a wall and far from obstacles the clearance is the wall distance
    np.testing.assert_allclose(sc.exact_clearance(sc.to_unit(np.array([[2.0, 0.05]]))), 0.05 / 4)
    assert sc.surface_samples(300, rng).shape[1] == 2
    free = sc.sample_free(100, rng, margin=0.01)
    assert np.all(sc.exact_clearance(free) > 0.01)


def test_many_boxes_across_chunks_match_brute_force():
    """exact_distance works per box axis in chunks of points: many rotated boxes, several chunks."""
    rng = np.random.default_rng(3)
    q = rng.normal(size=(30, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    b = Boxes(rng.uniform(-1, 1, (30, 3)), rng.uniform(0.05, 0.6, (30, 3)), quaternion=q)
    x = rng.uniform(-1.5, 1.5, (5000, 3))  # 5000 x 30 elements: three chunks
    want = np.min([_box_brute(x, b.center[m], b.size[m], b.rotation[m]) for m in range(30)], axis=0)
    np.testing.assert_allclose(b.exact_distance(x), want, atol=1e-12)
    a = Boxes(rng.uniform(-1, 1, (30, 2)), rng.uniform(0.05, 0.6, (30, 2)))  # axis-aligned, 2D
    x2 = rng.uniform(-1.5, 1.5, (3000, 2))
    want2 = np.min([_box_brute(x2, a.center[m], a.size[m], np.eye(2)) for m in range(30)], axis=0)
    np.testing.assert_array_equal(a.exact_distance(x2), want2)  # the identity frame adds no rounding


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("rotated", [False, True])
def test_a_few_points_take_their_own_path_with_the_same_distances(dim, rotated):
    """Up to _SMALL_POINTS points go through one (n, dim, M) array instead of the per-axis loop."""
    from ntrl_core.scene import boxes as boxes_mod

    rng = np.random.default_rng(11)
    b = _random_boxes(rng, 12, dim, rotated, (-1, 1), (0.05, 0.6))
    x = rng.uniform(-1.5, 1.5, (boxes_mod._SMALL_POINTS + 1, dim))
    x[0] = b.center[0]  # deep inside a box: the negative branch
    want = np.min([_box_brute(x, b.center[m], b.size[m], b.rotation[m]) for m in range(12)], axis=0)
    loop = b._all_boxes(x)  # one point over the limit: the loop
    for n in (1, 2, 7, boxes_mod._SMALL_POINTS):
        got = b._all_boxes(x[:n])
        np.testing.assert_allclose(got, want[:n], atol=1e-12)
        np.testing.assert_allclose(got, loop[:n], rtol=0, atol=1e-15)
    assert want[0] < 0


def _random_boxes(rng, m, dim, rotated, centres, sizes):
    """m boxes with centres and edge lengths uniform in the given ranges, axis-aligned or in
    random orientations."""
    kw = {}
    if rotated:
        if dim == 3:
            q = rng.normal(size=(m, 4))
            kw["quaternion"] = q / np.linalg.norm(q, axis=1, keepdims=True)
        else:
            kw["angle"] = rng.uniform(0, np.pi, m)
    return Boxes(rng.uniform(*centres, (m, dim)), rng.uniform(*sizes, (m, dim)), **kw)


@pytest.mark.parametrize("dim,rotated", [(3, False), (3, True), (2, False), (2, True)])
def test_candidate_grid_is_exact_near_surfaces_and_outside_the_grid(dim, rotated):
    """Large batches meet only their grid cell's candidate boxes: the same distances as against
    every box, for points on and just off the surfaces (where the nearest box changes), inside
    boxes, and far outside the grid (those take the all-boxes path in the same call)."""
    rng = np.random.default_rng(7 + dim)
    m = 40
    b = _random_boxes(rng, m, dim, rotated, (0, 10), (0.1, 2.0))
    x = np.concatenate([
        b.surface_samples(3000, rng) + rng.normal(scale=0.02, size=(3000, dim)),
        rng.uniform(-1, 11, (3000, dim)),
        rng.uniform(-40, 50, (500, dim)),  # mostly beyond the grid's margin
    ])
    want = np.min([_box_brute(x, b.center[k], b.size[k], b.rotation[k]) for k in range(m)], axis=0)
    got = b.exact_distance(x)
    grid = b._cache["grid"]
    assert grid.count.mean() < m / 3  # it really prunes
    assert 0 < (~grid.covers(x)).sum() < 500
    np.testing.assert_allclose(got, want, atol=1e-12)
    np.testing.assert_allclose(b.exact_distance(x[:5]), want[:5], atol=1e-12)  # few points: every box


def test_scene_clearance_small_no_grad_batches_take_the_exact_path_with_the_same_values():
    """Small no-grad queries (the planners' certificates) are answered by exact_clearance; large
    ones and those that need a gradient by the torch distances; all agree. A mesh whose torch
    distance is approximate keeps the torch path."""
    rng = np.random.default_rng(1)
    turn = [[0, 0, 0.38268343, 0.92387953]] * 12  # 45 degrees about z
    bx = Boxes(rng.uniform(0.5, 3.5, (12, 3)), rng.uniform(0.1, 0.8, (12, 3)), quaternion=turn)
    pc = PointCloud(rng.uniform(0, 4, (50, 3)), radius=0.05)
    sc = Scene(3, [0, 0, 0], [4, 4, 4], [bx, pc])
    u = torch.tensor(sc.to_unit(rng.uniform(0, 4, (3000, 3))), dtype=torch.float32)
    want = sc.exact_clearance(u.double().numpy())
    calls = []
    exact = sc.exact_clearance
    sc.exact_clearance = lambda q: (calls.append(len(q)), exact(q))[1]
    with torch.no_grad():
        small = sc.clearance(u[:40])  # numpy path
        large = sc.clearance(u)  # torch path (above the size limit)
    assert small.dtype == torch.float32
    np.testing.assert_allclose(small.numpy(), want[:40], atol=1e-6)
    np.testing.assert_allclose(large.numpy(), want, atol=1e-6)
    ug = u[:40].clone().requires_grad_()
    c = sc.clearance(ug)  # torch path: has a gradient
    c.sum().backward()
    assert ug.grad is not None and torch.all(ug.grad.norm(dim=-1) > 0.99)
    np.testing.assert_allclose(c.detach().numpy(), want[:40], atol=1e-6)
    with torch.inference_mode():
        np.testing.assert_allclose(sc.clearance(u[:40]).numpy(), want[:40], atol=1e-6)
    assert calls == [40, 40]  # the no-grad and inference calls; not the large one, not the graded one
    m = _mesh_parts()
    mesh = TriangleMesh(m.vertices * 0.5 + 2.0, m.faces, n_samples=500)
    assert not mesh.torch_exact and TriangleMesh(m.vertices, m.faces, n_samples=500, torch_mode="exact").torch_exact
    sm = Scene(3, [0, 0, 0], [4, 4, 4], [mesh])
    near = torch.tensor(sm.to_unit(rng.uniform(1.4, 2.6, (40, 3))), dtype=torch.float32)
    with torch.no_grad():
        approx = sm.clearance(near).numpy().astype(np.float64)
    exact = sm.exact_clearance(near.double().numpy())
    # nearest samples: never nearer than the exact distance, and farther somewhere
    assert np.all(np.abs(approx) >= np.abs(exact) - 1e-6) and np.abs(approx - exact).max() > 1e-4


def test_distance_speed_100k():
    """Smoke-level speed guard (generous for a loaded CI machine)."""
    import time

    rng = np.random.default_rng(0)
    b = Boxes(rng.uniform(-1, 1, (20, 3)), rng.uniform(0.1, 0.5, (20, 3)))
    x = torch.tensor(rng.uniform(-1, 1, (100_000, 3)), dtype=torch.float32)
    b.distance(x[:10])
    t = time.perf_counter()
    b.distance(x)
    assert time.perf_counter() - t < 1.0


def test_all_kinds_implement_the_protocol():
    m = _mesh_parts()
    obs = [
        Boxes([[0, 0]], [[1, 1]]),
        OccupancyImage(np.eye(4, dtype=bool), [0, 0], [1, 1]),
        TriangleMesh(m.vertices, m.faces, n_samples=1000),
        PointCloud(np.zeros((3, 3)) + np.arange(3)[:, None]),
    ]
    rng = np.random.default_rng(0)
    for ob in obs:
        assert isinstance(ob, Obstacle)
        x = rng.uniform(-1, 1, (7, ob.dim))
        assert ob.distance(torch.tensor(x)).shape == (7,) and ob.exact_distance(x).dtype == np.float64
        assert ob.surface_samples(5, rng).shape == (5, ob.dim)
        lo, hi = ob.bounds()
        assert lo.shape == hi.shape == (ob.dim,) and np.all(lo <= hi)


def test_is_free_agrees_with_the_sign_of_the_exact_clearance():
    from ntrl_core.scene.io import load_scene

    rng = np.random.default_rng(3)
    for name in ("maze_a", "c3d_0", "indoor_0", "example_cloud"):
        scene = load_scene(f"config/scenes/{name}.yaml")
        u = rng.uniform(scene.unit_lower, scene.unit_upper, size=(4000, scene.dim))
        c = scene.exact_clearance(u)
        away = np.abs(c) > 1e-9  # the boundary itself is measure zero
        assert np.array_equal(scene.is_free(u)[away], (c > 0)[away]), name


def test_robot_with_obstacles_adds_points_and_keeps_the_unit_box():
    from ntrl_core.robot import PointRobot

    scene = Scene(3, [0, 0, 0], [2, 2, 2], obstacles=[Boxes(np.array([[1.0, 1.0, 0.5]]), np.array([[0.4, 0.4, 1.0]]))])
    rob = PointRobot(scene)
    pts = np.array([[0.5, 0.5, 1.5], [1.5, 1.5, 1.5]])
    live = rob.with_obstacles(pts, radius=0.1)
    np.testing.assert_allclose(live.lower, rob.lower)
    np.testing.assert_allclose(live.upper, rob.upper)
    assert live.scale == rob.scale and live.joint_names == rob.joint_names
    q = rob.to_unit(np.array([[0.5, 0.5, 1.55], [1.0, 1.0, 0.5], [0.2, 1.8, 0.2]]))
    c0, c1 = rob.exact_clearance(q), live.exact_clearance(q)
    # near a point: its ball (0.05 from the centre, radius 0.1) is 0.05 inside, in unit lengths
    assert c1[0] == pytest.approx(-0.05 / rob.scale, abs=1e-9) and c0[0] > 0
    assert c1[1] == pytest.approx(c0[1])  # inside the box: the box decides
    assert c1[2] == pytest.approx(c0[2])  # far from both points: unchanged
    ct = live.clearance(torch.as_tensor(q)).numpy()
    np.testing.assert_allclose(ct, c1, atol=1e-9)
    assert len(rob.scene.obstacles) == 1  # the original robot is untouched


@pytest.mark.parametrize("k", [1, 2, 3, 7])
def test_column_reductions_match_numpys(k):
    """scene.base's row reductions over a few columns (the clearance's hot path) are numpy's."""
    from ntrl_core.scene.base import all_columns, min_columns

    a = np.random.default_rng(k).normal(size=(50, k))
    a_before = a.copy()
    np.testing.assert_array_equal(min_columns(a), a.min(axis=1))
    b = a > -0.5
    np.testing.assert_array_equal(all_columns(b), b.all(axis=1))
    np.testing.assert_array_equal(a, a_before)  # the inputs stay as they were


# --- exact segment tests (boxes, images) -------------------------------------------------------
def _segment_min_sampled(ob, a, b, n=4001):
    """Least distance to obstacle ob along segments a -> b (N, dim) at n samples each -> (N,),
    and the samples' spacing: the true least distance is within half a spacing below it."""
    s = np.linspace(0.0, 1.0, n)
    out = np.array([ob.exact_distance(p + s[:, None] * (q - p)).min() for p, q in zip(a, b)])
    return out, np.linalg.norm(b - a, axis=1) / (n - 1)


def _grown_box_hits(boxes, a, b, margin):
    """Reference slab test against each box grown by margin along its axes (a superset of the
    points within margin): (N,) bool, by dense sampling of the box-frame coordinates."""
    s = np.linspace(0.0, 1.0, 4001)
    hit = np.zeros(len(a), dtype=bool)
    for m in range(len(boxes)):
        h = 0.5 * boxes.size[m] + margin
        for i, (p, q) in enumerate(zip(a, b)):
            local = (p + s[:, None] * (q - p) - boxes.center[m]) @ boxes.rotation[m]
            hit[i] |= bool(np.all(np.abs(local) < h, axis=1).any())
    return hit


@pytest.mark.parametrize("dim,rotated", [(2, False), (2, True), (3, False), (3, True)])
def test_box_segments_free_is_exact_past_edges_and_corners(dim, rotated):
    """Boxes.segments_free against dense samples: a segment counts free exactly when it keeps
    more than margin from every box, also where it passes a grown corner or edge (the slab test
    alone would call those blocked) and for segments parallel to a face or of zero length."""
    rng = np.random.default_rng(11 + dim + 2 * rotated)
    m = 6
    boxes = _random_boxes(rng, m, dim, rotated, (-1, 1), (0.2, 0.6))
    margin = 0.15  # large, so that many segments pass between the grown and the rounded boxes
    # segments through the region of a random corner, plus axis-parallel and degenerate ones
    k = boxes.corners()[rng.integers(0, m, 300), rng.integers(0, 2 ** dim, 300)]
    a = k + rng.normal(scale=0.3, size=(300, dim))
    b = k + rng.normal(scale=0.3, size=(300, dim))
    b[:40, 0] = a[:40, 0]  # parallel to the first axis' planes (exact in the axis-aligned case)
    b[40:50] = a[40:50]  # zero length: the point's own clearance decides
    # and segments that pass corners across their diagonal, between 0.9 and 1.5 margins out
    # (inside the grown box up to sqrt(dim) margins)
    box, corner = rng.integers(0, m, 100), rng.integers(0, 2 ** dim, 100)
    k = boxes.corners()[box, corner]
    out = (k - boxes.center[box]) / np.linalg.norm(k - boxes.center[box], axis=1, keepdims=True)
    w = rng.normal(size=(100, dim))
    w -= (w * out).sum(1, keepdims=True) * out
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    p0 = k + rng.uniform(0.9, 1.5, (100, 1)) * margin * out
    a = np.concatenate([a, p0 - rng.uniform(0.05, 0.3, (100, 1)) * w])
    b = np.concatenate([b, p0 + rng.uniform(0.05, 0.3, (100, 1)) * w])
    got = boxes.segments_free(a, b, margin)
    least, spacing = _segment_min_sampled(boxes, a, b)
    decided = np.abs(least - margin) > spacing  # (the rest sit on the margin within sampling)
    assert decided.mean() > 0.95
    np.testing.assert_array_equal(got[decided], (least > margin)[decided])
    past_corners = got & _grown_box_hits(boxes, a, b, margin)
    assert past_corners.sum() >= 10  # the exact distance was needed, and it freed them
    assert (got[40:50] == (boxes.exact_distance(a[40:50]) > margin)).all()


def test_segment_box_distance_matches_dense_samples():
    from ntrl_core.scene.segments import segment_box_distance

    rng = np.random.default_rng(5)
    for dim in (2, 3):
        h = rng.uniform(0.1, 0.5, (dim, 200))
        a = rng.uniform(-1.5, 1.5, (dim, 200))
        d = rng.normal(size=(dim, 200))
        d[0, :30] = 0.0  # parallel to the first axis' faces
        d[:, 30:40] = 0.0  # points
        got = segment_box_distance(a, d, h)
        s = np.linspace(0.0, 1.0, 20001)
        for i in range(200):
            p = a[:, i, None] + s * d[:, i, None]  # (dim, samples)
            q = np.maximum(np.abs(p) - h[:, i, None], 0.0)
            out = np.sqrt((q ** 2).sum(0))
            inside = np.all(np.abs(p) <= h[:, i, None], axis=0)
            want = 0.0 if inside.any() else out.min()
            tol = np.linalg.norm(d[:, i]) / 20000
            assert want - tol - 1e-12 <= got[i] <= want + 1e-12, (dim, i)


def test_scene_segments_free_walls_radius_and_kinds():
    """Scene.segments_free: unit coordinates, the walls by the ends, the robot's radius added to
    the margin; scenes with an obstacle kind that has no exact segment test say so."""
    from ntrl_core.robot import PointRobot

    sc = Scene(2, [0, 0], [4, 2], [Boxes([[2.0, 1.0]], [[0.4, 0.4]])])
    assert sc.exact_segments
    u = sc.to_unit(np.array([[0.5, 0.5], [0.5, 0.5], [0.5, 1.0], [0.05, 0.5], [0.5, 1.5]]))
    v = sc.to_unit(np.array([[3.5, 0.5], [3.5, 1.5], [3.5, 1.0], [0.05, 1.5], [3.5, 1.5]]))
    # clear below the box; across it; straight through it; 0.05 from the left wall; above it
    np.testing.assert_array_equal(sc.segments_free(u, v, 0.01 / sc.scale), [True, False, False, True, True])
    np.testing.assert_array_equal(sc.segments_free(u, v, 0.1 / sc.scale), [True, False, False, False, True])
    rob = PointRobot(sc, radius=0.35)  # the box's lower face is 0.2 above the first segment
    np.testing.assert_array_equal(rob.segments_free(u[:1], v[:1], 0.0), [False])
    assert PointRobot(sc, radius=0.15).segments_free(u[:1], v[:1], 0.01 / sc.scale)[0]
    occ = np.zeros((4, 4), dtype=bool)
    mixed = Scene(2, [0, 0], [1, 1], [OccupancyImage(occ, [0, 0], [1, 1]), Boxes([[0.5, 0.5]], [[0.1, 0.1]])])
    assert mixed.exact_segments
    cloud = Scene(2, [0, 0], [4, 2], [Boxes([[2.0, 1.0]], [[0.4, 0.4]]), PointCloud(np.array([[1.0, 1.0]]), 0.1)])
    assert not cloud.exact_segments and not PointRobot(cloud).exact_segments
    with pytest.raises(NotImplementedError):
        cloud.segments_free(u, v, 0.0)


@pytest.mark.parametrize("shape,upper", [((12, 12), (3.0, 3.0)), ((9, 15), (2.0, 5.0))])
def test_image_segments_free_is_exact(shape, upper):
    """OccupancyImage.segments_free against dense samples: segments between random points (some
    inside obstacles), through the region of pixel corners, along pixel edges, of zero length,
    and leaving the image; square and non-square pixels."""
    rng = np.random.default_rng(shape[0])
    occ = rng.uniform(size=shape) < 0.3
    im = OccupancyImage(occ, [0.0, 0.0], upper)
    margin = 0.4 * im.pixel.min()
    a = rng.uniform([-0.3, -0.3], np.add(upper, 0.3), (400, 2))
    b = a + rng.normal(scale=0.6, size=(400, 2))
    corners = np.stack(np.meshgrid(np.arange(shape[1] + 1) * im.pixel[0], np.arange(shape[0] + 1) * im.pixel[1]), -1)
    k = corners.reshape(-1, 2)[rng.integers(0, (shape[0] + 1) * (shape[1] + 1), 150)]
    w = rng.normal(size=(150, 2))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    off = rng.uniform(0.8, 1.5, (150, 1)) * margin * np.sign(rng.normal(size=(150, 2)))
    a[:150], b[:150] = k + off - 0.3 * w, k + off + 0.3 * w  # past corners, about margin out
    b[150:180, 1] = a[150:180, 1] = np.round(a[150:180, 1] / im.pixel[1]) * im.pixel[1]  # along edges
    b[180:190] = a[180:190]  # points
    got = im.segments_free(a, b, margin)
    least, spacing = _segment_min_sampled(im, a, b)
    decided = np.abs(least - margin) > spacing
    assert decided.mean() > 0.95 and 0.1 < got.mean() < 0.9
    np.testing.assert_array_equal(got[decided], (least > margin)[decided])
    empty = OccupancyImage(np.zeros(shape, dtype=bool), [0.0, 0.0], upper)
    assert empty.segments_free(a, b, margin).all()
