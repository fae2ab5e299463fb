"""Planners over a learned time field, plus the classical planners used as fallback and baselines."""
from .base import Planner, PlanResult
from .cost import CostToGo, EuclideanCostToGo
from .fallback import FallbackPlanner, TGuidedRRT, TGuidedRRTConfig
from .gradient import GradientConfig, GradientPlanner
from .march import MarchConfig
from .mppi import MPPIConfig, MPPIPlanner
from .problem import check_problem
from .shortcut import ShortcutConfig, resample_path, segments_clear, shortcut_path

__all__ = [
    "CostToGo",
    "EuclideanCostToGo",
    "FallbackPlanner",
    "GradientConfig",
    "GradientPlanner",
    "MPPIConfig",
    "MPPIPlanner",
    "MarchConfig",
    "PlanResult",
    "Planner",
    "ShortcutConfig",
    "TGuidedRRT",
    "TGuidedRRTConfig",
    "check_problem",
    "resample_path",
    "segments_clear",
    "shortcut_path",
]
