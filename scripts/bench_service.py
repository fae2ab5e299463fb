"""Benchmark (issue 3): plan-service latency on the gantry scene, with and without run logging.

Latency = PlanService.handle: request checks, planning, whole-path validation and time
parameterisation. "logged" adds what the node does per request: the PlanEvent and the path
written to the MCAP run bag. Requests are the 30 of tests/data/gantry_c3d_0, answered with
pretrained/c3d_0; the two variants alternate request by request so drift hits both alike.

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
from ntrl_ros.bag import EVENTS, PATH, RunBag, read_bag, trajectory_to_path  # noqa: E402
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
    lat = {"plain": [], "logged": []}
    codes = []
    with tempfile.TemporaryDirectory() as tmp, RunBag(Path(tmp) / "bag", split_s=5.0) as log:
        service.handle(reqs[0])  # warm-up
        for rnd in range(a.rounds):
            for i, req in enumerate(reqs):
                order = ("plain", "logged") if (i + rnd) % 2 == 0 else ("logged", "plain")
                for variant in order:
                    t0 = time.perf_counter()
                    resp = service.handle(req)
                    if variant == "logged":
                        stamp = time.time_ns()
                        log.write(EVENTS, service.event(req, resp, (stamp // 10**9, stamp % 10**9),
                                                        service.last_latency), stamp)
                        if resp.error_code == 1:
                            log.write(PATH, trajectory_to_path(resp.trajectory, f), stamp)
                    lat[variant].append(time.perf_counter() - t0)
                    codes.append(int(resp.error_code))
    med = {k: float(np.median(v)) for k, v in lat.items()}
    out = {"meta": {"date": time.strftime("%Y-%m-%d"), "machine": platform.machine(),
                    "threads": torch.get_num_threads(), "command": " ".join(sys.argv)},
           "planner": a.planner, "requests": len(reqs) * a.rounds,
           "success_rate": float(np.mean(np.array(codes) == 1)),
           "median_latency_s": med, "p95_latency_s": {k: float(np.percentile(v, 95)) for k, v in lat.items()},
           "logging_overhead": med["logged"] / med["plain"] - 1}
    print(json.dumps(out, indent=1))
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
