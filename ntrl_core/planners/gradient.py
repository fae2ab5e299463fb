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

from ..robot import Robot
from .base import PlanResult
from .cost import CostToGo
from .march import MarchConfig, cost_tensor, host, long_step, plan_by_march, safe_step, step_limit
from .problem import plan_one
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
        #: the random steps that break a ridge's symmetry (host side, as the step's arithmetic)
        self.rng = np.random.default_rng(self.cfg.seed)

    def plan(self, start: np.ndarray, goal: np.ndarray, time_limit: float | None = None) -> PlanResult:
        """start, goal: (dof,) unit coordinates."""
        return plan_one(self, start, goal, time_limit)

    def plan_batch(self, starts: np.ndarray, goals: np.ndarray, time_limit: float | None = None) -> list[PlanResult]:
        """starts, goals: (P, dof). time_limit: seconds for the whole batch."""
        cfg = self.cfg
        limit = cfg.time_limit if time_limit is None else time_limit
        return plan_by_march(self.name, self.robot, self.cost, starts, goals, limit, self._step,
                             lambda S, G: ({}, False), cfg.march, cfg.shortcut)

    def _step(self, xn: np.ndarray, gn: np.ndarray, state: dict[str, np.ndarray], fr: np.ndarray) -> np.ndarray:
        """Heads xn, goals gn (A, dof); free radii fr (A,) = clearance / L, float64 -> x_new (A, dof).

        The arithmetic runs in numpy on the host, whatever the device: on the one or two heads a
        plan steps, torch's dispatch of these ~35 small ops cost 0.3 ms a step, more than the
        field's own pass (docs/RESULTS.md 2h). Only the cost-to-go sees tensors.
        """
        cfg = self.cfg
        dev = cfg.march.device
        with torch.enable_grad():
            _, gr = self.cost.time_and_grad(cost_tensor(xn, cfg.march))
        gr = host(gr)
        if not np.isfinite(gr).all():  # (np.nan_to_num itself costs 0.03 ms)
            gr = np.nan_to_num(gr)
        to_goal = np.linalg.norm(gn - xn, axis=-1)
        r = step_limit(fr, cfg.step_gain, cfg.min_step, cfg.max_step, to_goal)
        gnorm = np.linalg.norm(gr, axis=-1)
        u = -gr / np.maximum(gnorm, 1e-12)[:, None]
        x_new = xn + r[:, None] * u
        m = cfg.march.margin
        stuck = gnorm == 0
        long = np.zeros_like(stuck)
        if cfg.long_gain > 0:
            long, x_long = long_step(self.robot, xn, u, r, fr, to_goal, cfg.long_gain, cfg.long_max_step,
                                     cfg.long_samples, m, dev, eligible=~stuck)
            x_new = np.where(long[:, None], x_long, x_new)
        # A step into the margin means descent hit an obstacle (typically on a ridge of T, where
        # the gradient points straight at it): take a random step instead to break the symmetry.
        # Steps shorter than free - margin are safe by the Lipschitz bound and are not checked.
        risky = (r > fr - m) & ~long
        if (risky | stuck).any():
            bad = stuck | (risky & ~safe_step(self.robot, x_new, r, fr, m, dev))
            if bad.any():
                z = self.rng.standard_normal(xn.shape)
                x_rand = xn + r[:, None] * z / np.maximum(np.linalg.norm(z, axis=-1, keepdims=True), 1e-12)
                x_new = np.where(bad[:, None], x_rand, x_new)
                bad = ~safe_step(self.robot, x_new, r, fr, m, dev) & ~long
            x_new = np.where(bad[:, None], xn, x_new)
        return x_new

