"""Scenes: obstacle geometry, exact clearance, scene files and generators."""
from .base import Obstacle, Scene, SceneError
from .boxes import Boxes
from .cloud import PointCloud
from .generators import (
    braided_maze,
    cluttered_3d,
    free_space_components,
    indoor_floorplan,
    perfect_maze,
    write_scene,
)
from .image import OccupancyImage
from .io import load_scene, save_scene, scene_from_dict, scene_to_dict
from .mesh import TriangleMesh

__all__ = [
    "Boxes",
    "Obstacle",
    "OccupancyImage",
    "PointCloud",
    "Scene",
    "SceneError",
    "TriangleMesh",
    "braided_maze",
    "cluttered_3d",
    "free_space_components",
    "indoor_floorplan",
    "load_scene",
    "perfect_maze",
    "save_scene",
    "scene_from_dict",
    "scene_to_dict",
    "write_scene",
]
