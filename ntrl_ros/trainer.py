"""The trainer node's logic, ROS-free: obstacle clouds in, trained ntrl run directories out.

``TrainerLogic.on_cloud(points, stamp)`` crops the cloud to the workspace bounds, voxel-filters
and accumulates it (``CloudAccumulator``); when the voxel set changed by more than
``change_threshold`` since the last training it (re)trains a time field in a background thread.
The callback itself only does numpy work and returns at once; a cloud arriving while a training
runs is remembered and trained on when that one ends (the newest wins).

A training writes the layout ``ntrl train`` writes (checkpoint.pt, config.yaml, log.jsonl,
run.json, scene/scene.yaml with the cloud as a points obstacle) into a hidden temporary
directory beside the output and renames it into place (``out_dir/run_NNN``) only when complete,
then re-points the symlink ``out_dir/latest`` with an atomic replace: a planner that loads
``latest`` never sees half a run. ``status()`` is a dict for ntrl_msgs/TrainingStatus; a
failed training sets FAILED and its message, never raises into the caller.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .conversions import CloudAccumulator, voxel_downsample

IDLE, TRAINING, DONE, FAILED = 0, 1, 2, 3  # ntrl_msgs/TrainingStatus constants
STATE_NAMES = {IDLE: "IDLE", TRAINING: "TRAINING", DONE: "DONE", FAILED: "FAILED"}


@dataclass
class TrainerConfig:
    """Settings of the trainer (the trainer node's parameters)."""

    #: workspace (planning frame, scene units): lower (3,) and upper (3,) corners; also the scene bounds
    lower: tuple[float, float, float] = (0.0, 0.0, 0.0)
    upper: tuple[float, float, float] = (2.0, 2.0, 2.0)
    #: voxel edge for filtering and change detection (scene units)
    voxel: float = 0.05
    #: retrain when (voxels added + removed) / voxels at the last training exceeds this
    change_threshold: float = 0.1
    #: "replace": each cloud is the whole scene (removals show); "add": merge clouds (a sweeping sensor)
    accumulate: str = "replace"
    #: fewer occupied voxels than this: do not train (an empty or nearly empty view)
    min_points: int = 10
    #: radius of the ball each cloud point stands for (scene units; None = 0). The trained scene
    #: has balls at the voxel centres of this radius plus half the voxel diagonal, so they cover
    #: every point of the cloud and a surface seen densely stays closed
    point_radius: float | None = None
    #: start each retraining from the latest run's weights (a scene that changed a little has a
    #: field that changed a little); a model of other settings starts afresh
    warm_start: bool = True
    #: where runs go: out_dir/run_NNN, out_dir/latest -> the newest finished run
    out_dir: str = "ntrl_runs"
    #: scene kind for the training defaults (ntrl_core.config.defaults_for_kind)
    kind: str = "c3d"
    #: RunConfig overrides: a mapping of sections (model, loss, speed, samples, train, roadmap) or a YAML path
    run_config: dict | str | None = None
    #: epochs per training (None = the run config's)
    epochs: int | None = None
    seed: int = 0


    @classmethod
    def from_params(cls, params: dict[str, Any]) -> TrainerConfig:
        """From flat ROS parameters (the trainer node's; unknown keys are ignored).

        ROS parameters cannot be None: point_radius 0 = none, epochs 0 = the run config's,
        run_config '' = none (else a YAML path).
        """
        import dataclasses

        names = {f.name for f in dataclasses.fields(cls)}
        kw = {k: v for k, v in params.items() if k in names}
        for k in ("lower", "upper"):
            if k in kw:
                kw[k] = tuple(float(x) for x in kw[k])
        if "point_radius" in kw:
            kw["point_radius"] = float(kw["point_radius"]) or None
        if "epochs" in kw:
            kw["epochs"] = int(kw["epochs"]) or None
        if "run_config" in kw and not kw["run_config"]:
            kw["run_config"] = None
        return cls(**kw)


def load_node_params(path: str | Path, node: str | None = None) -> dict[str, Any]:
    """Parameters from a ROS parameter YAML (``node: ros__parameters: {...}``) or a flat mapping.

    node None: the first node in the file (or ``/**``).
    """
    d = yaml.safe_load(Path(path).read_text()) or {}
    if not isinstance(d, dict):
        raise ValueError(f"{path}: a parameter file must be a mapping")
    nodes = {k: v for k, v in d.items() if isinstance(v, dict) and "ros__parameters" in v}
    if not nodes:
        return d
    if node is None:
        return dict(next(iter(nodes.values()))["ros__parameters"])
    for key in (node, f"/{node}", "/**"):
        if key in nodes:
            return dict(nodes[key]["ros__parameters"])
    raise ValueError(f"{path} has no parameters for node {node!r} (has {list(nodes)})")


class TrainerLogic:
    """Accumulates clouds, detects scene changes and trains runs in the background. Thread-safe.

    on_run(path) is called (from the training thread) with each finished run directory.
    """

    def __init__(self, config: TrainerConfig | None = None, on_run: Callable[[Path], None] | None = None) -> None:
        self.config = c = config or TrainerConfig()
        lo, hi = np.asarray(c.lower, dtype=np.float64), np.asarray(c.upper, dtype=np.float64)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
            raise ValueError(f"workspace bounds must be 3D corners with upper > lower, got {c.lower}, {c.upper}")
        if c.accumulate not in ("replace", "add"):
            raise ValueError(f"accumulate must be 'replace' or 'add', got {c.accumulate!r}")
        self.lower, self.upper = lo, hi
        self.cloud = CloudAccumulator(c.voxel, c.change_threshold, bounds=(lo, hi))
        self.on_run = on_run
        self.out_dir = Path(c.out_dir)
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._pending: np.ndarray | None = None  # points waiting for the running training to end
        self._state = IDLE
        self._message = ""
        self._epoch, self._epochs = 0, 0
        self._loss, self._error = math.nan, math.nan
        self._tmp: Path | None = None
        self.latest_run: Path | None = None
        latest = self.out_dir / "latest"
        if (latest / "checkpoint.pt").is_file():  # a node restarted on its runs folder warm-starts too
            self.latest_run = latest.resolve()
        self.trainings = 0  # started
        self.last_stamp: float | None = None
        self._last_traceback = ""  # of the last failed training, for logs

    # --- clouds --------------------------------------------------------------------------

    def on_cloud(self, points: np.ndarray, stamp: float | None = None) -> bool:
        """Take one cloud (N, 3) in the planning frame; returns True when it starts or queues a training.

        Never raises for bad data (logged in status' message); never waits for training.
        """
        try:
            p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        except ValueError as e:
            self._message = f"bad cloud: {e}"
            return False
        self.last_stamp = stamp
        with self._lock:
            changed = self.cloud.add(p) if self.config.accumulate == "add" else self.cloud.replace(p)
            if not changed or len(self.cloud) < self.config.min_points:
                return False
            pts = self.cloud.points()
            self.cloud.accept()  # the reference is what we train on now
            if self._thread is not None and self._thread.is_alive():
                self._pending = pts
                return True
            self._start(pts)
            return True

    def _start(self, pts: np.ndarray) -> None:
        """Start a training thread on pts; the caller holds the lock."""
        self.trainings += 1
        self._state, self._message = TRAINING, f"training on {len(pts)} voxels"
        self._epoch, self._loss, self._error = 0, math.nan, math.nan
        try:  # known before the thread starts, so the first status says it
            self._epochs = int(self.run_config().train.epochs)
        except Exception:  # noqa: BLE001 - a bad config fails in the thread, as a status
            self._epochs = 0
        self._thread = threading.Thread(target=self._worker, args=(pts,), name="ntrl-train", daemon=True)
        self._thread.start()

    def _worker(self, pts: np.ndarray) -> None:
        while pts is not None:
            try:
                run = self.train_run(pts)
                with self._lock:
                    self._state, self.latest_run = DONE, run
                    self._message = f"trained {run.name} on {len(pts)} voxels"
                if self.on_run is not None:
                    self.on_run(run)
            except Exception as e:  # noqa: BLE001 - a failed training is a status, not a crash
                with self._lock:
                    self._state = FAILED
                    self._message = f"training failed: {type(e).__name__}: {e}"
                    self._last_traceback = traceback.format_exc()
            with self._lock:
                pts, self._pending = self._pending, None
                if pts is not None:
                    self.trainings += 1
                    self._state, self._message = TRAINING, f"training on {len(pts)} voxels"
                    self._epoch, self._loss, self._error = 0, math.nan, math.nan

    # --- training ------------------------------------------------------------------------

    def run_config(self):
        """The RunConfig a training uses: kind defaults, overlaid with config.run_config, epochs, seed."""
        from ntrl_core.config import RunConfig, defaults_for_kind

        c = self.config
        cfg = defaults_for_kind(c.kind, 3)
        # no roadmap anchors unless run_config asks: on a sensed cloud the roadmap's millions of clearance
        # samples take ~40 s per new cloud, longer than a warm-started retraining, and their gain
        # is measured on exact scenes only (docs/RESULTS.md 3o)
        cfg.roadmap.nodes = 0
        if isinstance(c.run_config, (str, Path)) and str(c.run_config):
            cfg = RunConfig.from_yaml(c.run_config, base=cfg)
        elif isinstance(c.run_config, dict):
            cfg = RunConfig.from_dict(c.run_config, base=cfg)
        if c.epochs is not None:
            cfg.train.epochs = int(c.epochs)
        cfg.train.seed = cfg.samples.seed = cfg.model.seed = int(c.seed)
        return cfg

    def scene(self, pts: np.ndarray):
        """The ntrl_core Scene of obstacle points (M, 3) within the workspace bounds."""
        from ntrl_core.scene.base import Scene
        from ntrl_core.scene.cloud import PointCloud

        c = self.config
        r = self.cloud.spread + (float(c.point_radius) if c.point_radius is not None else 0.0)
        return Scene(3, self.lower, self.upper, [PointCloud(pts, r)], kind=c.kind, name="scene")

    def train_run(self, pts: np.ndarray) -> Path:
        """Train one run on obstacle points (M, 3); returns the finished run directory (blocking)."""
        from ntrl_core.robot import PointRobot
        from ntrl_core.samples import make_samples
        from ntrl_core.scene.io import save_scene
        from ntrl_core.speed import SpeedField
        from ntrl_core.train import train

        self.out_dir.mkdir(parents=True, exist_ok=True)
        n = 0
        while (self.out_dir / f"run_{n:03d}").exists():
            n += 1
        final = self.out_dir / f"run_{n:03d}"
        # same filesystem as final, so the rename is atomic; hidden, so nothing lists it as a run
        tmp = self.out_dir / f".tmp_run_{n:03d}_{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        self._tmp = tmp
        try:
            cfg = self.run_config()
            self._epochs = cfg.train.epochs
            scene = self.scene(pts)
            robot = PointRobot(scene)
            scene_path = save_scene(scene, tmp / "scene" / "scene.yaml")
            (tmp / "config.yaml").write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))
            speed = SpeedField(robot, cfg.speed, scene.kind)
            t0 = time.perf_counter()
            samples = make_samples(robot, speed, cfg.samples)
            meta = {"scene": str(scene_path.relative_to(tmp)), "kind": scene.kind, "dof": robot.dof,
                    "status": "training", "sample_time_s": round(time.perf_counter() - t0, 3),
                    "source": "ntrl_ros.trainer", "obstacle_points": int(len(pts))}
            (tmp / "run.json").write_text(json.dumps(meta, indent=2))
            init = self._warm_model(cfg)
            if init is not None:
                meta["init_from"] = self.latest_run.name
            t1 = time.perf_counter()
            _model, records = train(robot, samples, cfg, tmp, progress=False, model=init, speed=speed)
            meta.update(status="done", epochs_run=len(records), train_time_s=round(time.perf_counter() - t1, 3),
                        final=records[-1] if records else {})
            (tmp / "run.json").write_text(json.dumps(meta, indent=2))
            if not (tmp / "checkpoint.pt").is_file():
                raise RuntimeError("training wrote no checkpoint")
            os.rename(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        finally:
            self._tmp = None
        self._point_latest(final)
        return final

    def _warm_model(self, cfg):
        """The latest run's model to start from, or None (cold start: off, no run yet, a model of
        other settings, or an unreadable checkpoint)."""
        from ntrl_core.checkpoint import CheckpointError, load_checkpoint, model_settings_differ

        run = self.latest_run
        if not self.config.warm_start or run is None:
            return None
        try:
            model, meta = load_checkpoint(run / "checkpoint.pt")
        except CheckpointError:
            return None
        return model if model.dof == 3 and not model_settings_differ(meta, cfg.model) else None

    def _point_latest(self, run: Path) -> None:
        link = self.out_dir / "latest"
        tmp = self.out_dir / f".latest_{os.getpid()}"
        tmp.unlink(missing_ok=True)
        os.symlink(run.name, tmp)  # relative: the runs folder may move
        os.replace(tmp, link)

    # --- status --------------------------------------------------------------------------

    def _progress(self) -> None:
        """Epoch and loss of the running training from the last line of its log.jsonl."""
        tmp = self._tmp
        if tmp is None:
            return
        try:
            lines = (tmp / "log.jsonl").read_text().splitlines()
        except OSError:
            return
        for line in reversed(lines):
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:  # a line being written
                continue
            self._epoch = int(rec.get("epoch", self._epoch))
            self._loss = float(rec.get("loss", math.nan))
            self._error = float(rec.get("rel_error", self._error))
            return

    def status(self) -> dict[str, Any]:
        """{state, state_name, epoch, epochs, loss, error_estimate, checkpoint, message, run, trainings, voxels}."""
        with self._lock:
            if self._state == TRAINING:
                self._progress()
            elif self._state == DONE and self.latest_run is not None and self._epoch < self._epochs:
                self._read_final(self.latest_run)
            run = self.latest_run
            return {"state": self._state, "state_name": STATE_NAMES[self._state], "epoch": self._epoch,
                    "epochs": self._epochs, "loss": self._loss, "error_estimate": self._error,
                    "checkpoint": str(run / "checkpoint.pt") if run is not None else "",
                    "message": self._message, "run": str(run) if run is not None else "",
                    "trainings": self.trainings, "voxels": len(self.cloud)}

    def _read_final(self, run: Path) -> None:
        try:
            final = json.loads((run / "run.json").read_text()).get("final", {})
        except (OSError, json.JSONDecodeError):
            return
        self._epoch = int(final.get("epoch", self._epoch))
        self._loss = float(final.get("loss", self._loss))
        self._error = float(final.get("rel_error", self._error))

    def status_msg(self, stamp: float, factory: Any = None):
        """ntrl_msgs/TrainingStatus of status() at stamp (seconds)."""
        from .conversions import time_msg
        from .interfaces import MsgFactory

        f = factory or MsgFactory()
        s = self.status()
        return f.new("ntrl_msgs/msg/TrainingStatus", stamp=time_msg(stamp, f), state=s["state"],
                     epoch=max(0, s["epoch"]), epochs=max(0, s["epochs"]), loss=float(s["loss"]),
                     error_estimate=float(s["error_estimate"]), checkpoint_path=s["checkpoint"],
                     message=s["message"])

    @property
    def busy(self) -> bool:
        t = self._thread
        return t is not None and t.is_alive()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until no training runs or is queued; returns False on timeout."""
        end = None if timeout is None else time.monotonic() + timeout
        while True:
            t = self._thread
            if t is None or not t.is_alive():
                return True
            t.join(None if end is None else max(0.0, end - time.monotonic()))
            if end is not None and time.monotonic() >= end and t.is_alive():
                return False


def filter_cloud(points: np.ndarray, lower: np.ndarray, upper: np.ndarray, voxel: float) -> np.ndarray:
    """Crop (N, 3) to the bounds and voxel-downsample -> (M, 3) (the same filter as on_cloud, for tools)."""
    from .conversions import crop_to_bounds

    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return voxel_downsample(crop_to_bounds(p[np.isfinite(p).all(axis=1)], lower, upper), voxel)
