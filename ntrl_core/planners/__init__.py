"""Planners over a learned time field, plus the classical planners used as fallback and baselines."""
from .base import Planner, PlanResult

__all__ = ["Planner", "PlanResult"]
