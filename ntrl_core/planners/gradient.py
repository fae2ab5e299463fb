"""The paper's Ours-G: normalised gradient descent on the cost-to-go, batched over problems.

x <- x - step * grad_x T / |grad_x T| with step = clamp(gain * clearance, min_step, max_step),
so free space takes long steps; a problem ends once the straight segment to its goal is
certified free, then the path is shortcut and validated.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from ..robot import Robot
from .base import PlanResult
from .common import MarchConfig, plan_by_march, plan_one, safe_step, step_limit
from .cost import CostToGo
from .shortcut import ShortcutConfig


@dataclass
class GradientConfig:
    """Gradient-descent settings, unit coordinates."""

    max_step: float = 0.1
    min_step: float = 0.005
    step_gain: float = 0.9
    march: MarchConfig = field(default_factory=MarchConfig)
    shortcut: ShortcutConfig | None = field(default_factory=ShortcutConfig)
    #: seconds per batch when plan_batch gets no time limit
    time_limit: float = 5.0
    seed: int = 0


class GradientPlanner:
    """Follow -grad T from each start. plan_batch plans P problems together."""

    name = "gradient"

    def __init__(self, robot: Robot, cost: CostToGo, cfg: GradientConfig | None = None) -> None:
        self.robot = robot
        self.cost = cost
        self.cfg = cfg or GradientConfig()
        self.gen = torch.Generator(device=self.cfg.march.device)
        self.gen.manual_seed(self.cfg.seed)

    def plan(self, start: np.ndarray, goal: np.ndarray, time_limit: float | None = None) -> PlanResult:
        """start, goal: (dof,) unit coordinates."""
        return plan_one(self, start, goal, time_limit)

    def plan_batch(self, starts: np.ndarray, goals: np.ndarray, time_limit: float | None = None) -> list[PlanResult]:
        """starts, goals: (P, dof). time_limit: seconds for the whole batch."""
        cfg = self.cfg
        limit = cfg.time_limit if time_limit is None else time_limit
        return plan_by_march(self.name, self.robot, self.cost, starts, goals, limit, self._step,
                             lambda S, G: ({}, False), cfg.march, cfg.shortcut)

    def _step(self, x: Tensor, g: Tensor, state: dict[str, Tensor], free: Tensor) -> Tensor:
        """x, g: (A, dof); free: (A,) clearance / L -> x_new (A, dof)."""
        cfg = self.cfg
        with torch.enable_grad():
            _, gr = self.cost.time_and_grad(x)
        gr = torch.nan_to_num(gr.detach())
        r = step_limit(free, cfg.step_gain, cfg.min_step, cfg.max_step, (g - x).norm(dim=-1))
        x_new = x - r[:, None] * gr / gr.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        # A step into the margin means descent hit an obstacle (typically on a ridge of T, where
        # the gradient points straight at it): take a random step instead to break the symmetry.
        # Steps shorter than free - margin are safe by the Lipschitz bound and are not checked.
        m = cfg.march.margin
        stuck = gr.norm(dim=-1) == 0
        risky = r > free - m
        if not bool((risky | stuck).any()):
            return x_new
        bad = stuck | (risky & ~safe_step(self.robot, x_new, r, free, m))
        if bool(bad.any()):
            z = torch.randn(x.shape, generator=self.gen, dtype=x.dtype, device=x.device)
            x_rand = x + r[:, None] * z / z.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            x_new = torch.where(bad[:, None], x_rand, x_new)
            bad = ~safe_step(self.robot, x_new, r, free, m)
        return torch.where(bad[:, None], x, x_new)
