"""ROS 2 node: the PlanPath service over a trained ntrl run (a thin rclpy wrapper of PlanService).

Needs a sourced ROS 2 Jazzy workspace with ntrl_msgs built; nothing else in ntrl imports this
module, so the package stays importable without ROS. Parameters (``ntrl_planner: ros__parameters:``):
run_dir (required), default_planner, default_planning_time, max_velocity (double[] or one value),
max_acceleration (0 = constant velocity), frame_id, voxel, change_threshold.
Service ``plan_path`` (ntrl_msgs/srv/PlanPath); publishes ``plan_events`` (ntrl_msgs/msg/PlanEvent);
subscribes ``obstacles`` (sensor_msgs/msg/PointCloud2) into a CloudAccumulator.
"""
from __future__ import annotations

import time

import rclpy
from rclpy.node import Node

from .conversions import CloudAccumulator, pointcloud2_to_xyz
from .interfaces import MsgFactory
from .planning import PlanService, PlanServiceConfig


class PlannerNode(Node):
    def __init__(self) -> None:
        super().__init__("ntrl_planner")
        from ntrl_msgs.msg import PlanEvent
        from ntrl_msgs.srv import PlanPath
        from sensor_msgs.msg import PointCloud2

        from ntrl_core.run import Run

        p = {
            "run_dir": "", "default_planner": "fallback", "default_planning_time": 5.0, "max_velocity": [0.5],
            "max_acceleration": 0.0, "frame_id": "world", "voxel": 0.02, "change_threshold": 0.05,
        }
        for k, v in p.items():
            self.declare_parameter(k, v)
        g = {k: self.get_parameter(k).value for k in p}
        vel = list(g["max_velocity"])
        cfg = PlanServiceConfig(default_planner=g["default_planner"],
                                default_planning_time=float(g["default_planning_time"]),
                                max_velocity=vel[0] if len(vel) == 1 else tuple(vel),
                                max_acceleration=float(g["max_acceleration"]) or None, frame_id=g["frame_id"])
        run = None
        if g["run_dir"]:
            try:
                run = Run.load(g["run_dir"])
            except Exception as e:  # noqa: BLE001 - serve NO_MODEL rather than die
                self.get_logger().error(f"cannot load run {g['run_dir']}: {e}")
        else:
            self.get_logger().warning("no run_dir parameter: every request will get NO_MODEL")
        self.factory = MsgFactory("rclpy")
        self.service = PlanService(run, config=cfg, factory=self.factory)
        self.cloud = CloudAccumulator(float(g["voxel"]), float(g["change_threshold"]))
        self.events = self.create_publisher(PlanEvent, "plan_events", 10)
        self.create_service(PlanPath, "plan_path", self._on_plan)
        self.create_subscription(PointCloud2, "obstacles", self._on_cloud, 1)

    def _on_plan(self, request, response):
        stamp = time.time()
        response = self.service.handle(request, response)
        try:
            self.events.publish(self.service.event(request, response, stamp, self.service.last_latency))
        except Exception as e:  # noqa: BLE001 - logging must not break the service
            self.get_logger().warning(f"cannot publish PlanEvent: {e}")
        return response

    def _on_cloud(self, msg) -> None:
        try:
            if self.cloud.replace(pointcloud2_to_xyz(msg)):
                self.get_logger().info(f"scene changed: {self.cloud.change():.1%} of voxels")
                self.cloud.accept()
        except ValueError as e:
            self.get_logger().warning(f"bad obstacle cloud: {e}")


def main(args: list[str] | None = None) -> None:
    rclpy.init(args=args)
    node = PlannerNode()
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
