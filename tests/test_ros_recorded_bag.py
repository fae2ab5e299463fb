"""CI replays the recorded gantry bag (tests/data/gantry_c3d_0: simulated depth-camera clouds of
config/scenes/c3d_0.yaml and 30 plan requests, made by scripts/record_scenario.py) through the
planner logic with the shipped run, and checks every answer against the true scene."""
import json
from pathlib import Path

import numpy as np

from ntrl_core.cli import main
from ntrl_core.robot import PointRobot
from ntrl_core.scene.io import load_scene
from ntrl_core.validate import validate_path
from ntrl_ros.bag import EVENTS, read_bag, read_bag_mcap

ROOT = Path(__file__).resolve().parent.parent
BAG = ROOT / "tests" / "data" / "gantry_c3d_0"


def test_recorded_bag_replays_with_every_success_valid_in_the_true_scene(tmp_path):
    out = tmp_path / "replay"
    assert main(["replay", str(BAG), "--checkpoint", str(ROOT / "pretrained" / "c3d_0"), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["requests"] == 30
    # the success rate must hold (fallback planner: learned first, RRT-Connect behind it)
    assert summary["success_rate"] >= 0.95, summary["failures"]
    assert summary["revalidation_failures"] == 0

    scene = load_scene(ROOT / "config" / "scenes" / "c3d_0.yaml")  # the truth, not the run's copy
    robot = PointRobot(scene)
    events = [m for t, _, m in read_bag(out / "bag", [EVENTS])]
    assert len(events) == 30
    assert len(read_bag_mcap(out / "bag", [EVENTS])) == 30  # the independent reader agrees
    ok = 0
    for ev in events:
        if ev.error_code != 1:
            continue
        traj = ev.trajectory
        assert list(traj.joint_names) == ["x", "y", "z"]
        pts = np.array([p.positions for p in traj.points], dtype=np.float64)
        t = [p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in traj.points]
        assert np.all(np.diff(t) > 0)
        assert np.allclose(pts[0], ev.start.position) and np.allclose(pts[-1], ev.goal.position)
        assert validate_path(robot, scene.to_unit(pts)).valid
        ok += 1
    assert ok == summary["successes"]
