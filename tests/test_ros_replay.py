"""Replay: a small recorded bag (clouds of a wall + plan requests) through trainer and planner."""
import json

import numpy as np
import pytest

from ntrl_core.cli import main
from ntrl_ros.bag import CLOUD, EVENTS, PATH, STATUS, RunBag, read_bag, read_bag_mcap
from ntrl_ros.conversions import joint_state_msg, xyz_to_pointcloud2
from ntrl_ros.interfaces import MsgFactory
from ntrl_ros.planning import ErrorCode
from ntrl_ros.replay import ReplayError, replay
from ntrl_ros.trainer import TrainerConfig, TrainerLogic

NAMES = ["x", "y", "z"]
TINY = {"model": {"n_freq": 16, "width": 32, "blocks": 1, "latent": 64}, "samples": {"n_pairs": 2000},
        "train": {"batch_size": 256, "steps_per_epoch": 2, "lr": 0.003, "threads": 1}}
# (start, goal, planner, expected code): the wall (x 0.86..1.16, all y, z up to 1.41) is between
REQUESTS = [
    ([0.4, 1.0, 0.5], [1.6, 1.0, 0.5], "rrtconnect", ErrorCode.SUCCESS),
    ([0.3, 0.5, 0.3], [1.7, 1.5, 0.8], "", ErrorCode.SUCCESS),  # the default planner
    ([0.4, 1.0, 1.8], [1.6, 0.3, 1.8], "rrtconnect", ErrorCode.SUCCESS),
    ([2.5, 1.0, 0.5], [1.6, 1.0, 0.5], "rrtconnect", ErrorCode.START_STATE_INVALID),
    ([0.4, 1.0, 0.5], [0.875, 1.025, 0.725], "rrtconnect", ErrorCode.GOAL_IN_COLLISION),  # a face voxel
]


def wall_cloud(rng, n=30000):
    """(n, 3) points on the surface of the wall box (dense enough to hit every 5 cm voxel)."""
    lo, hi = np.array([0.86, 0.0, 0.0]), np.array([1.16, 2.0, 1.41])  # faces mid-voxel
    u = rng.uniform(lo, hi, (n, 3))
    ax = rng.choice(3, n, p=[0.6, 0.05, 0.35])  # by face area
    side = rng.integers(0, 2, n)
    u[np.arange(n), ax] = np.where(side, hi[ax], lo[ax])
    return u


def config(tmp_path):
    return TrainerConfig(lower=(0, 0, 0), upper=(2, 2, 2), voxel=0.05, change_threshold=0.1,
                         out_dir=str(tmp_path / "runs"), epochs=2, seed=1,
                         run_config={**TINY, "samples": {**TINY["samples"], "cache_dir": str(tmp_path / "cache")}})


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("replay")
    f = MsgFactory()
    rng = np.random.default_rng(0)
    with RunBag(d / "in", split_s=0) as bag:
        bag.write_parameters({"scene": "wall"}, 0)
        for i in range(3):  # the same wall seen 3 times: one training
            t = 1.0 + 0.5 * i
            bag.write_cloud(xyz_to_pointcloud2(wall_cloud(rng), "world", t), int(t * 1e9))
        for i, (s, g, planner, _) in enumerate(REQUESTS):
            t = 3.0 + i
            ev = f.new("ntrl_msgs/msg/PlanEvent", start=joint_state_msg(NAMES, s), goal=joint_state_msg(NAMES, g),
                       requested_planner=planner, allowed_planning_time=5.0)
            bag.write(EVENTS, ev, int(t * 1e9))
    return d


def check_output(out, summary):
    assert summary["requests"] == 5 and summary["successes"] == 3 and summary["success_rate"] == pytest.approx(0.6)
    assert summary["failures"] == {"START_STATE_INVALID": 1, "GOAL_IN_COLLISION": 1}
    assert summary["revalidated"] == 3 and summary["revalidation_failures"] == 0
    lat = summary["latency_s"]
    assert 0 < lat["median"] <= lat["p95"] and lat["mean"] > 0
    assert [r["error_code"] for r in summary["results"]] == [r[3] for r in REQUESTS]
    assert json.loads((out / "summary.json").read_text())["successes"] == 3
    for reader in (read_bag, read_bag_mcap):
        msgs = reader(out / "bag")
        events = [m for t, _, m in msgs if t == EVENTS]
        assert [e.error_code for e in events] == [r[3] for r in REQUESTS]
        assert sum(t == PATH for t, _, _ in msgs) == 3
        ok = events[0]
        assert len(ok.trajectory.points) >= 2 and list(ok.trajectory.joint_names) == NAMES
        assert max(p.positions[2] for p in ok.trajectory.points) > 1.41  # over the wall
    return msgs


def test_replay_trains_on_the_clouds_and_answers(recorded, tmp_path):
    out = tmp_path / "out"
    from ntrl_ros.planning import PlanServiceConfig

    s = replay(recorded / "in", out, trainer_config=config(tmp_path),
               service_config=PlanServiceConfig(default_planner="rrtconnect"))
    msgs = check_output(out, s)
    assert s["clouds"] == 3 and s["trainings"] == 1 and s["training_state"] == "DONE" and len(s["runs"]) == 1
    states = [m.state for t, _, m in msgs if t == STATUS]
    assert states[0] == 1 and states[-1] == 2  # TRAINING ... DONE
    assert all(r["run"] for r in s["results"])


def test_cli_replay_with_checkpoint(recorded, tmp_path, capsys):
    run = TrainerLogic(config(tmp_path)).train_run(wall_cloud(np.random.default_rng(1)))
    out = tmp_path / "out"
    rc = main(["replay", str(recorded / "in"), "--checkpoint", str(run), "--out", str(out),
               "--planner", "rrtconnect"])
    assert rc == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["successes"] == 3 and printed["trainings"] == 0
    s = json.loads((out / "summary.json").read_text())
    check_output(out, s)
    assert s["runs"] == [str(run)]


def test_replay_user_errors(recorded, tmp_path, capsys):
    with pytest.raises(ReplayError, match="not a rosbag2 bag"):
        replay(tmp_path / "nothing", tmp_path / "o")
    (tmp_path / "exists").mkdir()
    assert main(["replay", str(recorded / "in"), "--out", str(tmp_path / "exists")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ntrl replay: error:") and "exists" in err and "\n" not in err
    assert main(["replay", str(recorded / "in"), "--checkpoint", str(tmp_path / "norun"),
                 "--out", str(tmp_path / "o2")]) == 2
    assert "cannot load checkpoint" in capsys.readouterr().err


def test_record_scenario_script_makes_a_small_replayable_bag(tmp_path):
    import importlib.util
    from pathlib import Path

    from ntrl_core.scene.io import load_scene
    from ntrl_ros.conversions import pointcloud2_to_xyz

    root = Path(__file__).resolve().parent.parent
    spec = importlib.util.spec_from_file_location("record_scenario", root / "scripts" / "record_scenario.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    scene_path = root / "config" / "scenes" / "c3d_0.yaml"
    s = mod.record(str(scene_path), str(tmp_path / "scn"), clouds=2, requests=3, width=32, height=24, views=2,
                   noise=0.0, dropout=0.1)
    assert s["bytes"] < 3_000_000 and s["points_per_cloud"] > 50
    scene = load_scene(scene_path)
    m = mod.Mapping(scene, np.zeros(3), np.full(3, 2.0))
    for reader in (read_bag, read_bag_mcap):
        msgs = reader(tmp_path / "scn")
        clouds = [m_ for t, _, m_ in msgs if t == CLOUD]
        events = [m_ for t, _, m_ in msgs if t == EVENTS]
        assert len(clouds) == 2 and len(events) == 3
        assert clouds[0].height == 24 and clouds[0].width == 32 and not clouds[0].is_dense  # organised, NaNs
        pts = pointcloud2_to_xyz(clouds[0])
        assert np.abs(m.distance(pts)).max() < 5e-3  # noise-free returns lie on obstacle surfaces
        for e in events:  # free starts and goals inside the workspace
            for js in (e.start, e.goal):
                q = np.asarray(js.position)
                assert list(js.name) == NAMES and np.all((q >= 0) & (q <= 2)) and m.distance(q[None])[0] > 0
