"""The cost-to-go a planner descends: T(x, goal) for a set of goals fixed per planning call.

Planners see only this protocol. ``FieldCostToGo`` (in model/) wraps a trained time field and
caches the goals' embeddings; ``EuclideanCostToGo`` is the free-space field, for tests.
Optional methods the planners use where a cost has them: ``keep_goals(keep)``, ``subset(rows)``,
``hold()`` (a context manager held for a whole plan, e.g. for thread settings) and
``time_np(x)`` (time() on numpy arrays, or None where it does not take the call).
"""
from __future__ import annotations

import copy
from typing import Protocol

import torch
from torch import Tensor


class CostToGo(Protocol):
    dof: int

    def set_goals(self, goals: Tensor) -> None:
        """goals: (P, dof) unit coordinates; later calls refer to goal p by batch index p."""
        ...

    def time(self, x: Tensor) -> Tensor:
        """x: (P, K, dof) -> (P, K): T(x[p, k], goal[p]). No gradient."""
        ...

    def time_and_grad(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """x: (P, dof) -> (T (P,), grad_x T (P, dof)). No graph kept."""
        ...


class EuclideanCostToGo:
    """T = |x - g| / speed: the exact field of an obstacle-free space with constant speed."""

    def __init__(self, dof: int, speed: float = 1.0) -> None:
        self.dof = dof
        self.speed = speed
        self.goals: Tensor | None = None

    def set_goals(self, goals: Tensor) -> None:
        self.goals = goals.detach()

    def keep_goals(self, keep: Tensor) -> None:
        """Keep the goals where keep (P,) is True (planners call it as problems finish)."""
        assert self.goals is not None, "set_goals first"
        self.goals = self.goals[keep]

    def subset(self, rows: Tensor) -> EuclideanCostToGo:
        """A copy over the goals at rows (R,) for a one-off call; this cost is unchanged."""
        assert self.goals is not None, "set_goals first"
        out = copy.copy(self)
        out.goals = self.goals[rows]
        return out

    def time(self, x: Tensor) -> Tensor:
        assert self.goals is not None, "set_goals first"
        return (x - self.goals[:, None, :]).norm(dim=-1) / self.speed

    def time_and_grad(self, x: Tensor) -> tuple[Tensor, Tensor]:
        assert self.goals is not None, "set_goals first"
        d = x - self.goals
        n = d.norm(dim=-1)
        g = d / n.clamp_min(1e-12)[:, None] / self.speed
        return n / self.speed, torch.where(n[:, None] > 0, g, torch.zeros_like(g))
