"""ROS 2 node: trains ntrl time fields from an obstacle cloud (a thin rclpy shell over TrainerLogic).

Needs a sourced ROS 2 Jazzy workspace with ntrl_msgs built; without rclpy ``main()`` prints one
line and exits 1, and the module still imports (nothing else in ntrl imports it).
Parameters (``ntrl_trainer: ros__parameters:``, documented in config/trainer.yaml):
cloud_topic, qos (sensor_data | reliable), qos_depth, frame_id, cloud_translation, cloud_rotation,
lower, upper, voxel, change_threshold, accumulate, min_points, point_radius, warm_start, out_dir, kind,
run_config, epochs, seed, status_rate, bag_dir, bag_split_s, bag_cloud_every.
Subscribes ``cloud_topic`` (sensor_msgs/msg/PointCloud2); publishes ``training_status``
(ntrl_msgs/msg/TrainingStatus) at status_rate Hz; logs both to a RunBag under bag_dir.
"""
from __future__ import annotations

import time

try:  # guarded: the package must import (and this module's main() explain itself) without ROS
    import rclpy
    from rclpy.node import Node
except ImportError:  # pragma: no cover - exercised on machines without ROS
    rclpy = None
    Node = object

from .bag import STATUS, RunBag, new_bag_path, stamp_ns
from .conversions import StaticTransform, pointcloud2_to_xyz
from .interfaces import MsgFactory
from .spin import spin
from .trainer import FAILED, STATE_NAMES, TrainerConfig, TrainerLogic

EXE = "trainer"  # the console script: ros2 run ntrl_ros trainer
NODE = "ntrl_trainer"
DEFAULTS: dict = {
    "cloud_topic": "points", "qos": "sensor_data", "qos_depth": 5, "frame_id": "world",
    "cloud_translation": [0.0, 0.0, 0.0], "cloud_rotation": [0.0, 0.0, 0.0, 1.0],
    "lower": [0.0, 0.0, 0.0], "upper": [2.0, 2.0, 2.0], "voxel": 0.05, "change_threshold": 0.1,
    "accumulate": "replace", "min_points": 10, "point_radius": 0.0, "warm_start": True,
    "out_dir": "ntrl_runs", "kind": "c3d",
    "run_config": "", "epochs": 0, "seed": 0, "status_rate": 1.0,
    "bag_dir": "", "bag_split_s": 5.0, "bag_cloud_every": 5,
}


class TrainerNode(Node):
    def __init__(self) -> None:
        super().__init__(NODE)
        from ntrl_msgs.msg import TrainingStatus
        from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
        from rclpy.serialization import serialize_message
        from sensor_msgs.msg import PointCloud2

        for k, v in DEFAULTS.items():
            self.declare_parameter(k, v)
        self.params = g = {k: self.get_parameter(k).value for k in DEFAULTS}
        self._serialize = serialize_message
        self.factory = MsgFactory("rclpy")
        self.logic = TrainerLogic(TrainerConfig.from_params(g))
        tr = StaticTransform(tuple(g["cloud_translation"]), tuple(g["cloud_rotation"]))
        identity = tr == StaticTransform()
        self.transform = None if identity else tr
        self.frame_id = str(g["frame_id"])
        self._warned_frames: set[str] = set()
        if g["qos"] == "sensor_data":  # best effort, small queue: what camera drivers offer
            qos = qos_profile_sensor_data
        elif g["qos"] == "reliable":
            qos = QoSProfile(depth=int(g["qos_depth"]), reliability=ReliabilityPolicy.RELIABLE)
        else:
            raise ValueError(f"qos must be 'sensor_data' or 'reliable', got {g['qos']!r}")
        self.bag = None
        if g["bag_dir"]:
            path = new_bag_path(g["bag_dir"], NODE)
            self.bag = RunBag(path, split_s=float(g["bag_split_s"]), cloud_every=int(g["bag_cloud_every"]),
                              background=True)
            self.bag.write_parameters(g)
            self.get_logger().info(f"logging to bag {path}")
        self.status_pub = self.create_publisher(TrainingStatus, "training_status", 10)
        self.create_subscription(PointCloud2, g["cloud_topic"], self._on_cloud, qos)
        self.create_timer(1.0 / max(float(g["status_rate"]), 1e-3), self._tick)
        self._last_state = None
        self.get_logger().info(f"training on {g['cloud_topic']} ({g['qos']}) into {g['out_dir']}")

    def _on_cloud(self, msg) -> None:
        # runs in the executor: only numpy work here; TrainerLogic trains in its own thread
        frame = str(msg.header.frame_id)
        if self.transform is None and frame and frame != self.frame_id and frame not in self._warned_frames:
            self._warned_frames.add(frame)
            self.get_logger().warning(f"cloud in frame {frame!r}, planning frame is {self.frame_id!r} and no "
                                      "cloud_translation/cloud_rotation is set: using it as is")
        try:
            pts = pointcloud2_to_xyz(msg, self.transform)
        except ValueError as e:
            self.get_logger().warning(f"bad cloud: {e}")
            return
        t = stamp_ns(msg.header.stamp)
        if self.logic.on_cloud(pts, t * 1e-9):
            self.get_logger().info(f"scene changed ({len(self.logic.cloud)} voxels): training")
        if self.bag is not None:
            self._log(lambda: self.bag.write_cloud(self._serialize(msg), t))

    def _tick(self) -> None:
        msg = self.logic.status_msg(time.time(), self.factory)
        self.status_pub.publish(msg)
        if msg.state != self._last_state:
            self._last_state = msg.state
            log = self.get_logger().error if msg.state == FAILED else self.get_logger().info
            log(f"training {STATE_NAMES[msg.state]}: {msg.message}")
        if self.bag is not None:
            self._log(lambda: self.bag.write(STATUS, self._serialize(msg), time.time_ns()))
            self._log(self.bag.poll)

    def _log(self, fn) -> None:
        try:
            fn()
        except Exception as e:  # noqa: BLE001 - a full disk must not stop training
            self.get_logger().warning(f"bag write failed: {e}")

    def destroy_node(self) -> None:
        if self.bag is not None:
            self._log(self.bag.close)
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    spin(EXE, rclpy, TrainerNode, args)


if __name__ == "__main__":
    main()
