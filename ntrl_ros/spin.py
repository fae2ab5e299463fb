"""The one main() both nodes share: explain a missing rclpy in one line, else spin until Ctrl-C."""
from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any


def spin(exe: str, rclpy: Any, make_node: Callable[[], Any], args: list[str] | None = None) -> None:
    """rclpy: the node module's guarded import (None without ROS); make_node: the node class."""
    if rclpy is None:
        print(f"ntrl_ros {exe}: rclpy is not available; source a ROS 2 Jazzy workspace", file=sys.stderr)
        sys.exit(1)
    rclpy.init(args=args)
    node = make_node()
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
