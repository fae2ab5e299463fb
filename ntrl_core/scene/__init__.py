"""Scenes: obstacle geometry, exact clearance, scene files and generators."""
from .base import Obstacle, Scene, SceneError

__all__ = ["Obstacle", "Scene", "SceneError"]
