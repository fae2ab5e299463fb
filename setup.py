"""Packaging for ntrl: ships ntrl_core (ROS-free) and ntrl_ros (ROS 2 nodes) as one ament_python package."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "ntrl_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    description="Physics-informed temporal-difference metric learning (NTRL) for robot motion planning",
    license="Apache-2.0",
    python_requires=">=3.10",
    packages=find_packages(include=["ntrl_core", "ntrl_core.*", "ntrl_ros", "ntrl_ros.*"]),
    package_data={"ntrl_core": ["data/*", "data/**/*"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/launch", glob("launch/*.py")),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/config/scenes", glob("config/scenes/*")),
    ],
    # torch is left to the user's install (CPU or CUDA build); any 2.2+ works, which covers
    # the Python 3.12 wheels a ROS 2 Jazzy machine gets.
    install_requires=[
        "torch>=2.2",
        "numpy>=1.24",
        "scipy>=1.10",
        "pyyaml>=6.0",
        "pillow>=9.0",
        "trimesh>=4.0",
        "python-fcl>=0.7",
        "scikit-fmm>=2023.4",
        "matplotlib>=3.7",
        "tqdm>=4.60",
        "threadpoolctl>=3.1",
    ],
    extras_require={
        "ompl": ["ompl>=2.0"],
        "ros": ["rosbags>=0.10", "mcap>=1.1", "mcap-ros2-support>=0.5"],
        "test": [
            "pytest>=7",
            "hypothesis>=6",
            "ruff>=0.5",
            "ompl>=2.0",
            "rosbags>=0.10",
            "mcap>=1.1",
            "mcap-ros2-support>=0.5",
            "colcon-common-extensions>=0.3",
        ],
    },
    zip_safe=True,
    entry_points={
        "console_scripts": [
            "ntrl = ntrl_core.cli:main",
            "planner = ntrl_ros.planner_node:main",
            "trainer = ntrl_ros.trainer_node:main",
        ],
    },
)
