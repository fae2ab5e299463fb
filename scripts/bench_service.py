"""Benchmark (issue 3): plan-service latency on the gantry scene, with and without run logging.

Latency = PlanService.handle: request checks, planning, whole-path validation and time
parameterisation. "logged" adds what the node does per request: the PlanEvent and the path
handed to the MCAP run bag (RunBag(background=True), as the nodes use it: a worker thread
serialises and writes them, and the bag is closed, so everything is written, before the
numbers are taken). "cloud" plans around the bag's last depth-camera cloud as well
(PlanService.set_obstacles, as the node does with its obstacles topic), unlogged. Requests are
the 30 of tests/data/gantry_c3d_0, answered with pretrained/c3d_0; the variants take turns
going first, request by request, so drift hits all alike.

    python scripts/bench_service.py [--planner mppi] [--rounds 3] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from ntrl_core.run import Run  # noqa: E402
from ntrl_ros.bag import CLOUD, EVENTS, PATH, RunBag, read_bag, trajectory_to_path  # noqa: E402
from ntrl_ros.conversions import pointcloud2_to_xyz  # noqa: E402
from ntrl_ros.interfaces import MsgFactory  # noqa: E402
from ntrl_ros.planning import PlanService, PlanServiceConfig  # noqa: E402
from ntrl_ros.replay import request_from_event  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bag", default=str(ROOT / "tests" / "data" / "gantry_c3d_0"))
    ap.add_argument("--run", default=str(ROOT / "pretrained" / "c3d_0"))
    ap.add_argument("--planner", default="mppi")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json")
    a = ap.parse_args()
    run = Run.load(a.run)
    f = MsgFactory()
    service = PlanService(run, config=PlanServiceConfig(default_planner=a.planner), factory=f)
    names = list(run.robot.joint_names)
    reqs = [request_from_event(m, names, f) for _, _, m in read_bag(a.bag, [EVENTS])]
    for r in reqs:
        r.planner = a.planner
    clouds = read_bag(a.bag, [CLOUD])
    with_cloud = PlanService(run, config=PlanServiceConfig(default_planner=a.planner), factory=f)
    cloud_pts = pointcloud2_to_xyz(clouds[-1][2]) if clouds else np.zeros((0, 3))
    with_cloud.set_obstacles(cloud_pts)
    services = {"plain": service, "logged": service, "cloud": with_cloud}
    lat: dict[str, list[float]] = {k: [] for k in services}
    codes: dict[str, list[int]] = {k: [] for k in services}
    with tempfile.TemporaryDirectory() as tmp, RunBag(Path(tmp) / "bag", split_s=5.0, background=True) as log:
        service.handle(reqs[0])  # warm-up
        with_cloud.handle(reqs[0])
        names_v = list(services)
        for rnd in range(a.rounds):
            for i, req in enumerate(reqs):
                k = (i + rnd) % len(names_v)
                for variant in names_v[k:] + names_v[:k]:
                    t0 = time.perf_counter()
                    resp = services[variant].handle(req)
                    if variant == "logged":
                        stamp = time.time_ns()
                        log.write(EVENTS, service.event(req, resp, (stamp // 10**9, stamp % 10**9),
                                                        service.last_latency), stamp)
                        if resp.error_code == 1:
                            log.write(PATH, trajectory_to_path(resp.trajectory, f), stamp)
                    lat[variant].append(time.perf_counter() - t0)
                    codes[variant].append(int(resp.error_code))
    med = {k: float(np.median(v)) for k, v in lat.items()}
    out = {"meta": {"date": time.strftime("%Y-%m-%d"), "machine": platform.machine(),
                    "threads": torch.get_num_threads(), "command": " ".join(sys.argv)},
           "planner": a.planner, "requests": len(reqs) * a.rounds, "cloud_points": len(cloud_pts),
           "success_rate": {k: float(np.mean(np.array(v) == 1)) for k, v in codes.items()},
           "error_codes_cloud": {str(c): codes["cloud"].count(c) for c in sorted(set(codes["cloud"]))},
           "median_latency_s": med, "p95_latency_s": {k: float(np.percentile(v, 95)) for k, v in lat.items()},
           "logging_overhead": med["logged"] / med["plain"] - 1}
    print(json.dumps(out, indent=1))
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
