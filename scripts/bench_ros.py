"""Benchmark the ROS conversions: PointCloud2 -> clean (N, 3) array, for each data backend.

Usage: python scripts/bench_ros.py [--points 300000] [--repeat 20]
Target: 300k points in under 5 ms (a depth camera at 30 Hz must not starve the planner).
"""
from __future__ import annotations

import argparse
import array
import time

import numpy as np

from ntrl_ros.conversions import FLOAT32, pointcloud2_to_xyz, voxel_downsample, xyz_to_pointcloud2


def best_ms(fn, repeat: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * min(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=300_000)
    ap.add_argument("--repeat", type=int, default=20)
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    p = rng.uniform(-2, 2, (a.points, 3))
    p[rng.random(a.points) < 0.05] = np.nan  # depth cameras emit NaN for missing returns
    # a realistic layout: x y z + padding + rgb at 16 (point_step 32, as the RealSense driver)
    msg = xyz_to_pointcloud2(p, "camera", datatype=FLOAT32, point_step=32)
    raw = bytes(msg.data)
    for label, data in (("numpy uint8 (rosbags)", msg.data), ("bytes (mcap-ros2)", raw),
                        ("array.array('B') (rclpy)", array.array("B", raw))):
        msg.data = data
        ms = best_ms(lambda: pointcloud2_to_xyz(msg), a.repeat)
        print(f"PointCloud2 -> xyz, {a.points} pts, {label:26s}: {ms:6.2f} ms (best of {a.repeat})")
    msg.data = np.frombuffer(raw, dtype=np.uint8)
    pts = pointcloud2_to_xyz(msg)
    print(f"voxel_downsample 0.02, {len(pts)} pts: {best_ms(lambda: voxel_downsample(pts, 0.02), 3):.1f} ms")
    print(f"xyz -> PointCloud2, {a.points} pts: {best_ms(lambda: xyz_to_pointcloud2(p), 3):.1f} ms")


if __name__ == "__main__":
    main()
