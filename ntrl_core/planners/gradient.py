"""The paper's Ours-G: normalised gradient descent on the cost-to-go, batched over problems.

x <- x - step * grad_x T / |grad_x T| with step = clamp(gain * clearance, min_step, max_step),
so free space takes long steps; a problem ends once the straight segment to its goal is
certified free, then the path is shortcut and validated. Near obstacles the clearance bound
makes steps short; a step of up to long_gain times the clearance is taken instead where
clearance samples along it certify it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from ..robot import Robot
from .base import PlanResult
from .common import MarchConfig, plan_by_march, plan_one, safe_step, segments_certified, step_limit
from .cost import CostToGo
from .shortcut import ShortcutConfig


@dataclass
class GradientConfig:
    """Gradient-descent settings, unit coordinates."""

    max_step: float = 0.1
    min_step: float = 0.005
    step_gain: float = 0.9
    #: try a step of clamp(long_gain * clearance, ..., long_max_step) first, certified by
    #: long_samples clearance samples along it, ends included (one batched call); 0: never.
    #: Gradient descent hugs obstacles, where the clearance bound alone makes its steps short:
    #: 3x cuts the iterations by 35-40 % (docs/RESULTS.md 2f)
    long_gain: float = 3.0
    long_max_step: float = 0.15
    long_samples: int = 9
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
        to_goal = (g - x).norm(dim=-1)
        r = step_limit(free, cfg.step_gain, cfg.min_step, cfg.max_step, to_goal)
        gn = gr.norm(dim=-1)
        u = -gr / gn.clamp_min(1e-12)[:, None]
        x_new = x + r[:, None] * u
        m = cfg.march.margin
        stuck = gn == 0
        long = torch.zeros_like(stuck)
        if cfg.long_gain > 0:
            r_long = torch.minimum(torch.clamp(cfg.long_gain * free, max=cfg.long_max_step), to_goal)
            try_long = (r_long > 1.01 * r) & ~stuck
            if bool(try_long.any()):
                x_long = x + r_long[:, None] * u
                long = try_long & segments_certified(self.robot, x, x_long, m, cfg.long_samples)
                x_new = torch.where(long[:, None], x_long, x_new)
        # A step into the margin means descent hit an obstacle (typically on a ridge of T, where
        # the gradient points straight at it): take a random step instead to break the symmetry.
        # Steps shorter than free - margin are safe by the Lipschitz bound and are not checked.
        risky = (r > free - m) & ~long
        if not bool((risky | stuck).any()):
            return x_new
        bad = stuck | (risky & ~safe_step(self.robot, x_new, r, free, m))
        if bool(bad.any()):
            z = torch.randn(x.shape, generator=self.gen, dtype=x.dtype, device=x.device)
            x_rand = x + r[:, None] * z / z.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            x_new = torch.where(bad[:, None], x_rand, x_new)
            bad = ~safe_step(self.robot, x_new, r, free, m) & ~long
        return torch.where(bad[:, None], x, x_new)
