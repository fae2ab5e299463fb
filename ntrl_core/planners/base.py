"""What every planner returns, and the planner protocol."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


@dataclass
class PlanResult:
    """One planning problem's answer, in unit coordinates (the CLI converts to scene units).

    success is True only after the whole path passed validate_path.
    """

    success: bool
    path: np.ndarray  # (N, dof); first = start, last = goal when successful
    planning_time_s: float
    planner: str  # the planner that produced the path (e.g. "mppi", or "rrtconnect" via fallback)
    error: str | None = None
    length: float = float("nan")  # unit lengths
    info: dict = field(default_factory=dict)


class Planner(Protocol):
    name: str

    def plan(self, start: np.ndarray, goal: np.ndarray, time_limit: float | None = None) -> PlanResult:
        """start, goal: (dof,) unit coordinates."""
        ...

    def plan_batch(self, starts: np.ndarray, goals: np.ndarray, time_limit: float | None = None) -> list[PlanResult]:
        """starts, goals: (P, dof). Planners that batch natively override the default loop."""
        ...
