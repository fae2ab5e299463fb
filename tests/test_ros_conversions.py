"""PointCloud2 / JointState / time conversions and the cloud filters (ROS-free)."""
import array
import struct
from types import SimpleNamespace as NS

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ntrl_ros.conversions import (
    FLOAT32,
    FLOAT64,
    CloudAccumulator,
    StaticTransform,
    crop_to_bounds,
    joint_positions,
    joint_state_msg,
    pointcloud2_to_xyz,
    seconds,
    split_seconds,
    voxel_downsample,
    voxel_downsample_with_spread,
    xyz_to_pointcloud2,
)
from ntrl_ros.interfaces import typestore

FMT = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}
SIZE = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 8: 8}


def field(name, offset, datatype, count=1):
    return NS(name=name, offset=offset, datatype=datatype, count=count)


def cloud(fields, data, height, width, point_step, row_step, big=False):
    return NS(header=None, height=height, width=width, fields=fields, is_bigendian=big, point_step=point_step,
              row_step=row_step, data=data, is_dense=False)


# --- round trips -----------------------------------------------------------------------------


@pytest.mark.parametrize("datatype", [FLOAT32, FLOAT64])
@pytest.mark.parametrize("big", [False, True])
@pytest.mark.parametrize("pad", [0, 5])
def test_round_trip_layouts(datatype, big, pad):
    rng = np.random.default_rng(0)
    p = rng.normal(size=(12, 3))
    size = 4 if datatype == FLOAT32 else 8
    msg = xyz_to_pointcloud2(p, "map", 1.5, datatype=datatype, point_step=3 * size + pad, big_endian=big, height=3)
    assert (msg.height, msg.width, msg.point_step) == (3, 4, 3 * size + pad)
    out = pointcloud2_to_xyz(msg)
    assert out.dtype == np.float64 and out.shape == (12, 3)
    np.testing.assert_allclose(out, p, rtol=1e-6 if size == 4 else 0)


def test_all_three_data_backends_and_cdr():
    p = np.arange(30.0).reshape(10, 3)
    msg = xyz_to_pointcloud2(p, "map", (3, 4))
    raw = bytes(msg.data)
    for data in (msg.data, raw, array.array("B", raw), bytearray(raw), memoryview(raw), list(raw)):
        msg.data = data
        np.testing.assert_array_equal(pointcloud2_to_xyz(msg), p)
    msg.data = np.frombuffer(raw, dtype=np.uint8)
    store = typestore()
    back = store.deserialize_cdr(bytes(store.serialize_cdr(msg, msg.__msgtype__)), msg.__msgtype__)
    assert back.header.frame_id == "map" and (back.header.stamp.sec, back.header.stamp.nanosec) == (3, 4)
    np.testing.assert_array_equal(pointcloud2_to_xyz(back), p)


def test_organised_cloud_with_row_padding_extra_fields_and_nans():
    # fields in the order rgb, z, x, intensity, y; 3 rows of 2 points, 7 bytes of row padding
    fields = [field("rgb", 0, 6), field("z", 4, 7), field("x", 8, 8), field("intensity", 16, 2), field("y", 17, 7)]
    step, w, h = 24, 2, 3
    row = w * step + 7
    data = bytearray(row * h)
    pts = np.arange(18.0).reshape(6, 3)
    pts[4, 1] = np.nan
    pts[1, 2] = np.inf
    for r in range(h):
        for c in range(w):
            x, y, z = pts[r * w + c]
            o = r * row + c * step
            struct.pack_into(">IfdBf", data, o, 0xFFAA00, z, x, 200, y)
    out = pointcloud2_to_xyz(cloud(fields, bytes(data), h, w, step, row, big=True))
    np.testing.assert_allclose(out, pts[[0, 2, 3, 5]])
    keep = pointcloud2_to_xyz(cloud(fields, bytes(data), h, w, step, row, big=True), keep_invalid=True)
    assert keep.shape == (6, 3) and np.isnan(keep[4, 1]) and np.isinf(keep[1, 2])


def test_empty_clouds():
    assert pointcloud2_to_xyz(xyz_to_pointcloud2(np.zeros((0, 3)))).shape == (0, 3)
    assert pointcloud2_to_xyz(cloud([], b"", 0, 0, 0, 0)).shape == (0, 3)  # a default message
    all_nan = xyz_to_pointcloud2(np.full((4, 3), np.nan))
    assert pointcloud2_to_xyz(all_nan).shape == (0, 3)


@pytest.mark.parametrize("mutate, match", [
    (lambda m: setattr(m, "fields", m.fields[:2]), "lacks field"),
    (lambda m: setattr(m, "fields", m.fields + [field("x", 0, 7)]), "two 'x'"),
    (lambda m: setattr(m.fields[1], "datatype", 5), "datatype 5"),
    (lambda m: setattr(m.fields[1], "datatype", 42), "datatype 42"),
    (lambda m: setattr(m.fields[2], "offset", 10), "does not fit"),
    (lambda m: setattr(m, "point_step", 8), "does not fit"),
    (lambda m: setattr(m, "row_step", 11), "row_step"),
    (lambda m: setattr(m, "data", m.data[:-1]), "needs row_step"),
    (lambda m: setattr(m, "data", np.zeros(48, dtype=np.float32)), "uint8"),
    (lambda m: setattr(m, "data", object()), "byte buffer"),
    (lambda m: setattr(m, "width", -1), ">= 0"),
    (lambda m: delattr(m, "fields"), "not a PointCloud2"),
])
def test_malformed_clouds_raise_clean_value_errors(mutate, match):
    m = xyz_to_pointcloud2(np.ones((4, 3)))
    m = cloud([field(f.name, f.offset, f.datatype) for f in m.fields], bytes(m.data), m.height, m.width,
              m.point_step, m.row_step)
    mutate(m)
    with pytest.raises(ValueError, match=match):
        pointcloud2_to_xyz(m)


def test_message_builder_checks():
    with pytest.raises(ValueError):
        xyz_to_pointcloud2(np.ones((4, 3)), datatype=5)
    with pytest.raises(ValueError):
        xyz_to_pointcloud2(np.ones((4, 3)), point_step=8)
    with pytest.raises(ValueError):
        xyz_to_pointcloud2(np.ones((4, 3)), height=3)


# --- hypothesis: random layouts, paddings, endianness, truncation, corruption ----------------


@st.composite
def layouts(draw):
    names = ["x", "y", "z"] + draw(st.lists(st.sampled_from(["rgb", "intensity", "ring", "t"]), max_size=3,
                                            unique=True))
    order = draw(st.permutations(names))
    fields, off = [], 0
    for n in order:
        dt = draw(st.sampled_from([7, 8])) if n in "xyz" else draw(st.sampled_from(list(FMT)))
        off += draw(st.integers(0, 3))  # padding before the field (unaligned on purpose)
        fields.append((n, off, dt))
        off += SIZE[dt]
    step = off + draw(st.integers(0, 6))
    h, w = draw(st.integers(0, 3)), draw(st.integers(0, 4))
    row = w * step + draw(st.integers(0, 9))
    big = draw(st.booleans())
    vals = draw(st.lists(st.one_of(st.floats(width=32), st.sampled_from([np.nan, np.inf, -np.inf, 0.0])),
                         min_size=h * w * 3, max_size=h * w * 3))
    corruption = draw(st.sampled_from(["none"] * 4 + ["truncate", "drop", "int", "offset", "row", "step"]))
    backend = draw(st.sampled_from(["bytes", "numpy", "array"]))
    return fields, step, h, w, row, big, vals, corruption, backend


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(layouts(), st.data())
def test_random_layouts_give_the_right_points_or_a_value_error(layout, data):
    fields, step, h, w, row, big, vals, corruption, backend = layout
    e = ">" if big else "<"
    buf = bytearray(row * h)
    xyz = np.array(vals, dtype=np.float64).reshape(h * w, 3)
    k = 0
    for r in range(h):
        for c in range(w):
            for name, off, dt in fields:
                o = r * row + c * step + off
                if name in "xyz":
                    struct.pack_into(e + FMT[dt], buf, o, xyz[k, "xyz".index(name)])
                else:
                    struct.pack_into(e + FMT[dt], buf, o, 1)
            k += 1
    fl = [field(*f) for f in fields]
    valid = True
    if corruption == "truncate" and h * w:
        buf = buf[: data.draw(st.integers(0, len(buf) - 1))]
        valid = False
    elif corruption == "drop":
        fl = [f for f in fl if f.name != data.draw(st.sampled_from("xyz"))]
        valid = h * w == 0
    elif corruption == "int":
        target = data.draw(st.sampled_from("xyz"))
        for f in fl:
            if f.name == target:
                f.datatype = data.draw(st.sampled_from([1, 2, 3, 4, 5, 6, 0, 9, 255]))
        valid = h * w == 0
    elif corruption == "offset":
        fl[0].offset = step - data.draw(st.integers(0, SIZE[fl[0].datatype] - 1)) + data.draw(st.integers(0, 3))
        valid = h * w == 0 or fl[0].name not in "xyz" or fl[0].offset + SIZE[fl[0].datatype] <= step
    elif corruption == "row" and w * step > 0:
        row = data.draw(st.integers(0, w * step - 1))
        valid = h * w == 0
    elif corruption == "step" and step > 0:
        step = data.draw(st.integers(0, step - 1))
        valid = False if h * w else True
    payload = {"bytes": bytes(buf), "numpy": np.frombuffer(bytes(buf), dtype=np.uint8),
               "array": array.array("B", bytes(buf))}[backend]
    msg = cloud(fl, payload, h, w, step, row, big)
    try:
        out = pointcloud2_to_xyz(msg)
    except ValueError:
        assert not valid, "a well-formed cloud was refused"
        return
    assert out.dtype == np.float64 and out.ndim == 2 and out.shape[1] == 3
    if valid:
        # reference: the float32/64 values as written, NaN/inf rows dropped
        ref = np.empty_like(xyz)
        for name, _, dt in fields:
            if name in "xyz":
                i = "xyz".index(name)
                ref[:, i] = xyz[:, i].astype(np.float32) if dt == 7 else xyz[:, i]
        ref = ref[np.isfinite(ref).all(axis=1)]
        np.testing.assert_array_equal(out, ref)


# --- frames and filters ------------------------------------------------------------------------


def test_static_transform():
    s = np.sqrt(0.5)
    tf = StaticTransform((1.0, 2.0, 3.0), (0.0, 0.0, s, s))  # 90 degrees about z
    np.testing.assert_allclose(tf.apply(np.array([[1.0, 0, 0]])), [[1.0, 3.0, 3.0]], atol=1e-12)
    msg = xyz_to_pointcloud2(np.array([[1.0, 0, 0], [0, 1.0, 0]]), datatype=FLOAT64)
    np.testing.assert_allclose(pointcloud2_to_xyz(msg, transform=tf), [[1, 3, 3], [0, 2, 3]], atol=1e-12)
    with pytest.raises(ValueError, match="normalised"):
        StaticTransform((0, 0, 0), (0, 0, 0, 2))
    with pytest.raises(ValueError):
        StaticTransform((0, 0), (0, 0, 0, 1))


def test_crop_and_voxel_downsample():
    p = np.array([[0.01, 0.01, 0.01], [0.02, 0.03, 0.04], [0.5, 0.5, 0.5], [2.0, 0, 0], [-0.01, 0, 0]])
    np.testing.assert_array_equal(crop_to_bounds(p, np.zeros(3), np.ones(3)), p[:3])
    with pytest.raises(ValueError):
        crop_to_bounds(p, np.zeros(2), np.ones(2))
    d = voxel_downsample(p, 0.1)
    assert d.shape == (4, 3)  # the first two share a voxel; -0.01 falls in the voxel below 0
    assert any(np.allclose(r, [0.015, 0.02, 0.025]) for r in d)
    assert voxel_downsample(np.zeros((0, 3)), 0.1).shape == (0, 3)
    for bad in (0.0, -1.0, np.nan):
        with pytest.raises(ValueError):
            voxel_downsample(p, bad)
    with pytest.raises(ValueError, match="too far"):
        voxel_downsample(np.array([[1e9, 0, 0]]), 0.001)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31), st.integers(1, 400), st.floats(0.01, 0.5))
def test_voxel_filters_report_how_far_points_moved(seed, n, voxel):
    from scipy.spatial import cKDTree

    p = np.random.default_rng(seed).uniform(-1, 1, (n, 3)).astype(np.float32).astype(np.float64)
    c, spread = voxel_downsample_with_spread(p, voxel)
    np.testing.assert_array_equal(c, voxel_downsample(p, voxel))
    d = cKDTree(c).query(p)[0]
    assert d.max() <= spread + 1e-12 and spread <= np.sqrt(3) * voxel
    # and it is tight: the largest distance of a point to the mean of its own voxel, by brute force
    groups: dict = {}
    for q in p:
        groups.setdefault(tuple(np.floor(q / voxel).astype(int)), []).append(q)
    worst = max(np.linalg.norm(np.array(g) - np.mean(g, axis=0), axis=1).max() for g in groups.values())
    assert spread == pytest.approx(worst, abs=1e-12)
    acc = CloudAccumulator(voxel)
    acc.add(p)
    assert cKDTree(acc.points()).query(p)[0].max() <= acc.spread + 1e-9


def test_cloud_accumulator_merges_and_detects_change():
    rng = np.random.default_rng(1)
    wall = np.stack([np.full(2000, 0.5), rng.uniform(0, 1, 2000), rng.uniform(0, 1, 2000)], axis=1)
    acc = CloudAccumulator(0.1, threshold=0.05, bounds=(np.zeros(3), np.ones(3)))
    assert acc.add(wall[:1000]) and len(acc) > 0  # everything is new against an empty reference
    acc.accept()
    assert not acc.add(wall[1000:])  # the same wall seen again: same voxels
    assert acc.change() == 0.0
    assert not acc.add(np.array([[5.0, 5, 5], [np.nan, 0, 0]]))  # cropped away / invalid
    box = np.stack([rng.uniform(0.1, 0.3, 500), rng.uniform(0.1, 0.3, 500), rng.uniform(0.1, 0.3, 500)], axis=1)
    assert acc.add(box) and acc.change() > 0.05
    acc.accept()
    assert acc.replace(wall)  # the box went away: removals count too
    acc.accept()
    pts = acc.points()
    assert pts.shape == (len(acc), 3) and np.allclose(pts[:, 0], 0.55)
    acc.clear()
    assert len(acc) == 0 and acc.changed
    tf = StaticTransform((1.0, 0, 0))
    acc2 = CloudAccumulator(0.1, transform=tf)
    acc2.add(np.zeros((1, 3)))
    np.testing.assert_allclose(acc2.points(), [[1.05, 0.05, 0.05]])


# --- joint states and times ------------------------------------------------------------------------

NAMES = ["x", "y", "z"]


def test_joint_positions_reorders_by_name():
    js = joint_state_msg(["z", "x", "y"], [3.0, 1.0, 2.0])
    np.testing.assert_array_equal(joint_positions(js, NAMES), [1.0, 2.0, 3.0])
    js = NS(name=("y", "z", "x"), position=array.array("d", [2.0, 3.0, 1.0]))  # rclpy's types
    np.testing.assert_array_equal(joint_positions(js, NAMES), [1.0, 2.0, 3.0])


@pytest.mark.parametrize("names, pos, match", [
    (["x", "y"], [1.0, 2.0], "missing"),
    (["x", "y", "z", "w"], [1.0, 2.0, 3.0, 4.0], "unknown"),
    (["x", "x", "z"], [1.0, 2.0, 3.0], "duplicate"),
    (["x", "y", "z"], [1.0, 2.0], "3 names but 2 positions"),
    (["x", "y", "z"], [1.0, np.nan, 3.0], "non-finite position for joint.* y"),
    (["x", "y", "z"], [1.0, 2.0, np.inf], "non-finite"),
    ([], [], "missing"),
])
def test_joint_positions_errors(names, pos, match):
    with pytest.raises(ValueError, match=match):
        joint_positions(NS(name=names, position=pos), NAMES)
    with pytest.raises(ValueError):
        joint_positions(NS(name=["x"]), NAMES)


def test_times():
    assert split_seconds(1.5) == (1, 500_000_000)
    assert split_seconds(2.9999999999) == (3, 0)
    assert split_seconds((1, 2_500_000_000)) == (3, 500_000_000)
    assert split_seconds(-0.25) == (-1, 750_000_000)  # ROS convention: nanosec always >= 0
    assert seconds(NS(sec=3, nanosec=250_000_000)) == 3.25
    with pytest.raises(ValueError):
        split_seconds(float("nan"))
