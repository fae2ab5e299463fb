"""TrainerLogic: change detection on accumulated clouds, background training, atomic run directories."""
import json
import math
import threading
import time

import numpy as np
import pytest
import torch

from ntrl_core.run import Run
from ntrl_ros.trainer import DONE, FAILED, IDLE, TRAINING, TrainerConfig, TrainerLogic

TINY = {"model": {"n_freq": 16, "width": 32, "blocks": 1, "latent": 64},
        "samples": {"n_pairs": 2000},
        "train": {"batch_size": 256, "steps_per_epoch": 2, "lr": 0.003, "threads": 1}}


def box_cloud(center, size=(0.4, 0.4, 0.8), n=8000, seed=0, noise=0.0):
    """(n, 3) points on the surface of an axis-aligned box (dense: every surface voxel is hit)."""
    rng = np.random.default_rng(seed)
    c, h = np.asarray(center, float), 0.5 * np.asarray(size, float)
    u = rng.uniform(-1, 1, (n, 3))
    ax = rng.integers(0, 3, n)
    u[np.arange(n), ax] = np.sign(rng.uniform(-1, 1, n))
    return c + u * h + rng.normal(0, noise, (n, 3))


def config(tmp_path, **kw):
    base = dict(lower=(0, 0, 0), upper=(2, 2, 2), voxel=0.05, change_threshold=0.1, out_dir=str(tmp_path / "runs"),
                run_config={**TINY, "samples": {**TINY["samples"], "cache_dir": str(tmp_path / "cache")}},
                epochs=2, seed=1)
    base.update(kw)
    return TrainerConfig(**base)


def test_sensed_clouds_train_without_roadmap_anchors_unless_the_run_config_asks(tmp_path):
    # the scene kind's defaults have them (c3d), but a cloud's roadmap costs more than a retraining
    assert TrainerLogic(config(tmp_path)).run_config().roadmap.nodes == 0
    asked = config(tmp_path, run_config={**TINY, "roadmap": {"nodes": 500, "neighbours": 8}})
    rc = TrainerLogic(asked).run_config().roadmap
    assert rc.nodes == 500 and rc.neighbours == 8


class FakeTrainer(TrainerLogic):
    """Training replaced by a wait on an event, to test the bookkeeping fast."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.trained: list[np.ndarray] = []
        self.release = threading.Event()
        self.fail = False

    def train_run(self, pts):
        self.release.wait(10)
        if self.fail:
            raise RuntimeError("out of memory (fake)")
        self.trained.append(pts)
        return self.out_dir / f"run_{len(self.trained):03d}"


def test_change_detection_and_queueing(tmp_path):
    t = FakeTrainer(config(tmp_path))
    assert t.status()["state"] == IDLE
    assert t.on_cloud(box_cloud([1.025, 1.025, 0.425], seed=0), 0.0)  # first scene: train
    assert t.status()["state"] == TRAINING
    assert not t.on_cloud(box_cloud([1.025, 1.025, 0.425], seed=1, noise=0.003), 0.1)  # same box resampled: no retrain
    assert t.on_cloud(box_cloud([0.525, 1.225, 0.425]), 0.2)  # moved: queued behind the running training
    assert t.on_cloud(box_cloud([0.525, 0.525, 0.425]), 0.3)  # moved again: replaces the queued one
    t.release.set()
    assert t.wait(10)
    assert len(t.trained) == 2 and t.trainings == 2
    # the queued training used the newest cloud, cropped and voxelised
    np.testing.assert_allclose(t.trained[1].mean(axis=0)[:2], [0.5, 0.5], atol=0.06)
    s = t.status()
    assert s["state"] == DONE and s["run"].endswith("run_002") and s["voxels"] > 0
    assert not t.on_cloud(box_cloud([0.525, 0.525, 0.425], seed=3), 0.4)


def test_crop_min_points_and_failure_is_a_status(tmp_path):
    t = FakeTrainer(config(tmp_path, min_points=5))
    assert not t.on_cloud(box_cloud([5, 5, 5]), 0.0)  # all outside the workspace
    assert not t.on_cloud(np.zeros((0, 3)), 0.0)
    assert not t.on_cloud(np.array([[1.0, 2.0]]), 0.0)  # bad shape: refused, no raise
    assert "bad cloud" in t.status()["message"]
    t.fail = True
    t.release.set()
    assert t.on_cloud(box_cloud([1.025, 1.025, 0.425]), 0.0)
    assert t.wait(10)
    s = t.status()
    assert s["state"] == FAILED and "out of memory" in s["message"]
    with pytest.raises(ValueError, match="bounds"):
        TrainerLogic(config(tmp_path, upper=(0, 2, 2)))


def test_tiny_training_gives_a_loadable_run(tmp_path):
    runs = []
    t = TrainerLogic(config(tmp_path), on_run=runs.append)
    t0 = time.perf_counter()
    assert t.on_cloud(box_cloud([1.025, 1.025, 0.425]), 1.0)
    assert time.perf_counter() - t0 < 0.5  # the callback does not train
    s = t.status()
    assert s["state"] == TRAINING and s["epochs"] == 2
    seen = {TRAINING}
    t0 = time.perf_counter()
    assert not t.on_cloud(box_cloud([1.025, 1.025, 0.425], seed=2), 1.1)  # returns at once while training runs
    assert time.perf_counter() - t0 < 0.5
    assert list((tmp_path / "runs").glob("run_*")) == []  # nothing visible before it is complete
    assert t.wait(300)
    seen.add(t.status()["state"])
    assert seen == {TRAINING, DONE}
    s = t.status()
    assert s["epoch"] == 2 and math.isfinite(s["loss"]) and s["checkpoint"].endswith("checkpoint.pt")
    assert runs == [tmp_path / "runs" / "run_000"]
    run = Run.load(tmp_path / "runs" / "latest")
    assert run.robot.joint_names == ["x", "y", "z"] and run.scene.obstacles[0].points.shape[1] == 3
    assert [p.name for p in (tmp_path / "runs").iterdir() if p.name.startswith(".")] == []
    # the box's surface is an obstacle of the trained scene (a point on its top face), a far corner is free
    c = run.robot.exact_clearance(run.scene.to_unit(np.array([[1.025, 1.025, 0.825], [0.2, 0.2, 1.8]])))
    assert c[0] <= 0 < c[1]
    msg = t.status_msg(2.0)
    assert msg.state == DONE and msg.epoch == 2 and msg.checkpoint_path == s["checkpoint"]
    # the box moves: the next training starts from run_000's weights
    warm = t._warm_model(t.run_config())
    assert warm is not None and all(torch.equal(a, b) for a, b in zip(warm.state_dict().values(),
                                                                       run.model.state_dict().values()))
    moved = box_cloud([0.5, 1.2, 0.4])  # faces on voxel boundaries: points up to a half diagonal off
    assert t.on_cloud(moved, 3.0) and t.wait(300)
    assert json.loads((tmp_path / "runs" / "run_001" / "run.json").read_text())["init_from"] == "run_000"
    # every point of the cloud lies inside the trained scene's obstacles (filtering lost none)
    run1 = Run.load(tmp_path / "runs" / "run_001")
    assert np.all(run1.robot.exact_clearance(run1.scene.to_unit(moved)) <= 0)
    other = t.run_config()
    other.model.width = 48  # weights of another shape cannot seed it
    assert t._warm_model(other) is None
    t.config.warm_start = False
    assert t._warm_model(t.run_config()) is None
    # a trainer started again on the same runs folder knows its latest run and starts from it
    again = TrainerLogic(config(tmp_path))
    assert again.latest_run == (tmp_path / "runs" / "run_001").resolve()
    assert again.status()["run"].endswith("run_001") and again._warm_model(again.run_config()) is not None


ROOT = __import__("pathlib").Path(__file__).resolve().parent.parent


def test_config_files_match_the_nodes_parameters():
    import re

    import yaml

    from ntrl_ros import trainer_node
    from ntrl_ros.trainer import load_node_params

    params = load_node_params(ROOT / "config" / "trainer.yaml", "ntrl_trainer")
    assert params.keys() == trainer_node.DEFAULTS.keys()
    for k, v in params.items():  # ROS refuses a parameter whose type differs from its declaration
        assert type(v) is type(trainer_node.DEFAULTS[k]), k
    cfg = TrainerConfig.from_params(params)
    assert cfg.upper == (2.0, 2.0, 2.0) and cfg.point_radius is None and cfg.run_config is None
    TrainerLogic(cfg)
    planner = yaml.safe_load((ROOT / "config" / "planner.yaml").read_text())["ntrl_planner"]["ros__parameters"]
    src = (ROOT / "ntrl_ros" / "planner_node.py").read_text()
    declared = set(re.findall(r'"(\w+)": ', src[src.index("p = {"):src.index("}", src.index("p = {"))]))
    assert set(planner) == declared


def test_launch_file_starts_both_nodes_with_their_configs(monkeypatch):
    import sys
    import types

    made = []

    def mod(name, **attrs):
        m = types.ModuleType(name)
        m.__dict__.update(attrs)
        monkeypatch.setitem(sys.modules, name, m)

    rec = lambda kind: lambda *a, **kw: made.append((kind, a, kw)) or (kind, a, kw)  # noqa: E731
    mod("launch", LaunchDescription=lambda items: list(items))
    mod("launch.actions", DeclareLaunchArgument=rec("arg"))
    mod("launch.substitutions", LaunchConfiguration=lambda n: f"$({n})", PathJoinSubstitution=lambda p: "/".join(p))
    mod("launch_ros"), mod("launch_ros.actions", Node=rec("node"))
    mod("ament_index_python"), mod("ament_index_python.packages", get_package_share_directory=lambda p: str(ROOT))
    ns: dict = {}
    exec(compile((ROOT / "launch" / "ntrl.launch.py").read_text(), "ntrl.launch.py", "exec"), ns)
    ns["generate_launch_description"]()
    nodes = {kw["executable"]: kw for kind, _, kw in made if kind == "node"}
    assert set(nodes) == {"trainer", "planner"}
    for exe, node in nodes.items():
        f = node["parameters"][0]
        assert __import__("os").path.isfile(f) and f.endswith(f"{exe}.yaml")
        assert node["name"] == f"ntrl_{exe}"
    assert nodes["planner"]["parameters"][1]["run_dir"] == "$(runs_dir)/latest"


def test_node_mains_explain_missing_rclpy(capsys):
    try:
        import rclpy  # noqa: F401
        pytest.skip("rclpy is installed here")
    except ImportError:
        pass
    from ntrl_ros import planner_node, trainer_node

    for m, exe in ((planner_node, "planner"), (trainer_node, "trainer")):
        with pytest.raises(SystemExit) as e:
            m.main()
        assert e.value.code == 1
        err = capsys.readouterr().err
        assert err == f"ntrl_ros {exe}: rclpy is not available; source a ROS 2 Jazzy workspace\n"
