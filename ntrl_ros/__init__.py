"""ntrl_ros: ROS 2 nodes over ntrl_core."""
