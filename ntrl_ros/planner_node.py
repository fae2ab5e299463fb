"""ROS 2 node: the PlanPath service over a trained ntrl run (a thin rclpy wrapper of PlanService).

Needs a sourced ROS 2 Jazzy workspace with ntrl_msgs built; nothing else in ntrl imports this
module, so the package stays importable without ROS. Parameters (``ntrl_planner: ros__parameters:``):
run_dir (required), default_planner, default_planning_time, max_velocity (double[] or one value),
max_acceleration (0 = constant velocity), frame_id, voxel, change_threshold, use_obstacles,
obstacle_radius (0 = voxel), compile (torch.compile the field when a run loads), threads (torch's
intra-op threads for this process; 0 = torch's default, one per core), watch_run_s (seconds
between checks whether run_dir, e.g. the trainer's ``latest`` link, points to a new run; 0 = never),
bag_dir ('' = no bag), bag_split_s (documented in config/planner.yaml).
Service ``~/plan`` (ntrl_msgs/srv/PlanPath); publishes ``~/plan_events`` (ntrl_msgs/msg/PlanEvent)
and ``~/path`` (nav_msgs/msg/Path of each successful trajectory, for RViz); subscribes ``obstacles``
(sensor_msgs/msg/PointCloud2) into a CloudAccumulator whose cloud requests without their own
are planned around. Events and paths go to a RunBag too.
Without rclpy ``main()`` prints one line and exits 1; the module itself imports without ROS.
"""
from __future__ import annotations

import os
import time

try:  # guarded: the package must import (and main() explain itself) without ROS
    import rclpy
    from rclpy.node import Node
except ImportError:  # pragma: no cover - exercised on machines without ROS
    rclpy = None
    Node = object

from .bag import EVENTS, PATH, RunBag, new_bag_path, stamp_ns, trajectory_to_path
from .conversions import CloudAccumulator, pointcloud2_to_xyz
from .interfaces import MsgFactory
from .planning import ErrorCode, PlanService, PlanServiceConfig
from .spin import spin

EXE = "planner"  # the console script: ros2 run ntrl_ros planner
NODE = "ntrl_planner"


class PlannerNode(Node):
    def __init__(self) -> None:
        super().__init__(NODE)
        from nav_msgs.msg import Path as PathMsg
        from ntrl_msgs.msg import PlanEvent
        from ntrl_msgs.srv import PlanPath
        from rclpy.serialization import serialize_message
        from sensor_msgs.msg import PointCloud2

        from ntrl_core.run import Run

        p = {
            "run_dir": "", "default_planner": "fallback", "default_planning_time": 5.0, "max_velocity": [0.5],
            "max_acceleration": 0.0, "frame_id": "world", "voxel": 0.02, "change_threshold": 0.05,
            "use_obstacles": True, "obstacle_radius": 0.0, "compile": False, "threads": 1,
            "watch_run_s": 2.0, "bag_dir": "", "bag_split_s": 5.0,
        }
        for k, v in p.items():
            self.declare_parameter(k, v)
        g = {k: self.get_parameter(k).value for k in p}
        if int(g["threads"]) > 0:  # the node owns its process, so the process-wide setting is its own
            import torch

            torch.set_num_threads(int(g["threads"]))
        vel = list(g["max_velocity"])
        cfg = PlanServiceConfig(default_planner=g["default_planner"],
                                default_planning_time=float(g["default_planning_time"]),
                                max_velocity=vel[0] if len(vel) == 1 else tuple(vel),
                                max_acceleration=float(g["max_acceleration"]) or None, frame_id=g["frame_id"],
                                use_obstacles=bool(g["use_obstacles"]), obstacle_voxel=float(g["voxel"]),
                                obstacle_radius=float(g["obstacle_radius"]) or None)
        self._Run = Run
        self._serialize = serialize_message
        self.run_dir = str(g["run_dir"])
        self._compile = bool(g["compile"])
        self._loaded = ""  # resolved path of the run being served
        self.factory = MsgFactory("rclpy")
        self.service = PlanService(None, config=cfg, factory=self.factory)
        if self.run_dir:
            self._check_run()
            if not self._loaded:
                self.get_logger().warning(f"no run at {self.run_dir} yet: NO_MODEL until one appears")
        else:
            self.get_logger().warning("no run_dir parameter: every request will get NO_MODEL")
        self.bag = None
        if g["bag_dir"]:
            path = new_bag_path(g["bag_dir"], NODE)
            self.bag = RunBag(path, split_s=float(g["bag_split_s"]), background=True)
            self.bag.write_parameters(g)
            self.get_logger().info(f"logging to bag {path}")
        self.cloud = CloudAccumulator(float(g["voxel"]), float(g["change_threshold"]))
        self.events = self.create_publisher(PlanEvent, "~/plan_events", 10)
        self.paths = self.create_publisher(PathMsg, "~/path", 10)
        self.create_service(PlanPath, "~/plan", self._on_plan)
        self.create_subscription(PointCloud2, "obstacles", self._on_cloud, 1)
        if self.run_dir and float(g["watch_run_s"]) > 0:
            self.create_timer(float(g["watch_run_s"]), self._check_run)
        if self.bag is not None:
            self.create_timer(1.0, lambda: self._log(self.bag.poll))

    def _check_run(self) -> None:
        """(Re)load run_dir when it resolves to a different run (the trainer re-points ``latest``)."""
        target = os.path.realpath(self.run_dir)
        if target == self._loaded or not os.path.isfile(os.path.join(target, "run.json")):
            return
        try:
            run = self._Run.load(target)
        except Exception as e:  # noqa: BLE001 - serve the old run (or NO_MODEL) rather than die
            self.get_logger().error(f"cannot load run {target}: {e}")
            self._loaded = target  # do not retry a broken run every tick
            return
        if self._compile:
            try:
                self.get_logger().info(f"compiled the field in {run.compile_inference():.1f} s")
            except Exception as e:  # noqa: BLE001 - eager still works
                self.get_logger().warning(f"cannot compile the field, serving it eager: {e}")
        self.service.set_source(run)
        self._loaded = target
        warm = self.service.warm_up()  # the first request would pay for the lazy set-up
        self.get_logger().info(f"serving run {target} (warm-up plan {warm * 1e3:.0f} ms)")

    def _log(self, fn) -> None:
        try:
            fn()
        except Exception as e:  # noqa: BLE001 - a full disk must not stop the service
            self.get_logger().warning(f"bag write failed: {e}")

    def _on_plan(self, request, response):
        stamp = time.time()
        response = self.service.handle(request, response)
        ok = response.error_code == ErrorCode.SUCCESS
        (self.get_logger().info if ok else self.get_logger().warning)(
            f"plan {response.planner or getattr(request, 'planner', '') or '-'}: code {response.error_code} in "
            f"{self.service.last_latency * 1e3:.1f} ms: {response.message}")
        try:
            ev = self.service.event(request, response, stamp, self.service.last_latency)
            self.events.publish(ev)
            t = stamp_ns(ev.stamp)
            if self.bag is not None:
                self._log(lambda: self.bag.write(EVENTS, self._serialize(ev), t))
            if ok:
                path = trajectory_to_path(response.trajectory, self.factory, self.service.config.frame_id)
                self.paths.publish(path)
                if self.bag is not None:
                    self._log(lambda: self.bag.write(PATH, self._serialize(path), t))
        except Exception as e:  # noqa: BLE001 - logging must not break the service
            self.get_logger().warning(f"cannot publish PlanEvent/Path: {e}")
        return response

    def _on_cloud(self, msg) -> None:
        try:
            if self.cloud.replace(pointcloud2_to_xyz(msg)):
                self.get_logger().info(f"scene changed: {self.cloud.change():.1%} of voxels")
                self.cloud.accept()
                # requests without a cloud of their own plan around this one
                self.service.set_obstacles(self.cloud.points(), self.cloud.spread)
        except ValueError as e:
            self.get_logger().warning(f"bad obstacle cloud: {e}")


    def destroy_node(self) -> None:
        if self.bag is not None:
            self._log(self.bag.close)
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    spin(EXE, rclpy, PlannerNode, args)


if __name__ == "__main__":
    main()
