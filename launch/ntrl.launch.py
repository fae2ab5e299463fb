"""Start the ntrl trainer and planner nodes with config/trainer.yaml and config/planner.yaml.

    ros2 launch ntrl_ros ntrl.launch.py runs_dir:=/data/ntrl_runs bag_dir:=/data/bags cloud_topic:=/camera/points

The trainer writes runs to runs_dir; the planner serves runs_dir/latest and reloads it when the
trainer finishes a new run. Launch arguments override the YAML files' values.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    config = os.path.join(get_package_share_directory("ntrl_ros"), "config")
    runs_dir = LaunchConfiguration("runs_dir")
    bag_dir = LaunchConfiguration("bag_dir")
    return LaunchDescription([
        DeclareLaunchArgument("runs_dir", default_value=os.path.expanduser("~/.ntrl/runs"),
                              description="where the trainer writes runs (the planner serves runs_dir/latest)"),
        DeclareLaunchArgument("bag_dir", default_value="", description="rosbag2 log directory ('' = no bags)"),
        DeclareLaunchArgument("cloud_topic", default_value="points", description="obstacle PointCloud2 topic"),
        Node(package="ntrl_ros", executable="trainer", name="ntrl_trainer", output="screen",
             parameters=[os.path.join(config, "trainer.yaml"),
                         {"out_dir": runs_dir, "bag_dir": bag_dir,
                          "cloud_topic": LaunchConfiguration("cloud_topic")}]),
        Node(package="ntrl_ros", executable="planner", name="ntrl_planner", output="screen",
             parameters=[os.path.join(config, "planner.yaml"),
                         {"run_dir": PathJoinSubstitution([runs_dir, "latest"]), "bag_dir": bag_dir}]),
    ])
