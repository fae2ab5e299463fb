"""Primary planner first, a backup (e.g. OMPL RRT-Connect) for the problems it failed; and a
cost-to-go guided RRT-Connect that can serve as that backup."""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..robot import Robot
from .base import Planner, PlanResult
from .cost import CostToGo
from .problem import check_batch, check_problem, error_result, finish_path, plan_one
from .shortcut import ShortcutConfig, segments_clear


class FallbackPlanner:
    """Runs ``primary`` on all problems, then ``backup`` on each failed one in the time left.

    The result's ``planner`` names whichever planner produced the path; info["fallback"] is True
    when the backup was run (info["primary_error"] keeps why the primary failed). Input errors
    (bad shapes, start in collision, ...) are not retried. time_limit is per problem: the primary
    may use ``primary_fraction`` of it (a learned planner that has not arrived by then is stuck in
    a local minimum), the backup gets what the primary left (at least ``min_backup_time``).
    """

    def __init__(self, primary: Planner, backup: Planner, min_backup_time: float = 0.05,
                 default_time_limit: float = 5.0, primary_fraction: float = 0.25) -> None:
        if not 0 < primary_fraction <= 1:
            raise ValueError("primary_fraction must be in (0, 1]")
        self.primary = primary
        self.backup = backup
        self.min_backup_time = min_backup_time
        self.primary_fraction = primary_fraction
        self.default_time_limit = default_time_limit
        self.name = f"{primary.name}+{backup.name}"

    def plan(self, start: np.ndarray, goal: np.ndarray, time_limit: float | None = None) -> PlanResult:
        """start, goal: (dof,) unit coordinates."""
        return plan_one(self, start, goal, time_limit)

    def plan_batch(self, starts: np.ndarray, goals: np.ndarray, time_limit: float | None = None) -> list[PlanResult]:
        """starts, goals: (P, dof)."""
        limit = self.default_time_limit if time_limit is None else time_limit
        prim = self.primary.plan_batch(starts, goals, limit * self.primary_fraction)
        out: list[PlanResult] = []
        for p, r in enumerate(prim):
            if r.success or r.info.get("input_error"):
                out.append(r)
                continue
            spent = float(r.info.get("latency_s", r.planning_time_s))
            left = max(limit - spent, self.min_backup_time)
            t0 = time.perf_counter()
            try:
                s, g = np.asarray(starts[p], dtype=np.float64), np.asarray(goals[p], dtype=np.float64)
                b = self.backup.plan(s, g, left)
            except Exception as e:  # noqa: BLE001 - a backup must never turn a failure into a crash
                b = PlanResult(False, r.path, time.perf_counter() - t0, self.backup.name, error=f"backup raised: {e}")
            info = dict(b.info)
            info.update(fallback=True, primary=self.primary.name, primary_error=r.error,
                        primary_time_s=r.planning_time_s)
            b.info = info
            b.planning_time_s = r.planning_time_s + b.planning_time_s
            if not b.success:
                b.error = f"{self.primary.name}: {r.error}; {self.backup.name}: {b.error}"
            out.append(b)
        return out


@dataclass
class TGuidedRRTConfig:
    """RRT-Connect in unit coordinates whose start tree also descends the cost-to-go."""

    step: float = 0.05  # extension length
    #: probability that an iteration descends -grad T from the best unexhausted start-tree node
    guide_prob: float = 0.5
    max_iters: int = 5000
    time_limit: float = 5.0
    shortcut: ShortcutConfig | None = field(default_factory=lambda: ShortcutConfig(random_passes=5))
    #: clearance a new tree edge must keep (unit lengths)
    min_clearance: float = 1e-3
    seed: int = 0


class _Tree:
    def __init__(self, root: np.ndarray, cap: int) -> None:
        self.q = np.empty((cap, len(root)))
        self.parent = np.full(cap, -1, dtype=np.int64)
        self.q[0] = root
        self.n = 1

    def add(self, q: np.ndarray, parent: int) -> int:
        self.q[self.n], self.parent[self.n] = q, parent
        self.n += 1
        return self.n - 1

    def nearest(self, q: np.ndarray) -> int:
        return int(np.argmin(((self.q[: self.n] - q) ** 2).sum(axis=1)))

    def branch(self, i: int) -> np.ndarray:
        out = []
        while i >= 0:
            out.append(self.q[i])
            i = int(self.parent[i])
        return np.array(out[::-1])


class TGuidedRRT:
    """RRT-Connect whose start tree, with probability guide_prob, grows along -grad T from its
    node of lowest cost-to-go (a node whose descent step is blocked is not picked again), so a good
    field gives a near-greedy descent and a bad one degrades to plain RRT-Connect. Every new edge
    passes the certified segment check; the path is shortcut and validated. planner="tguided_rrt".
    """

    name = "tguided_rrt"

    def __init__(self, robot: Robot, cost: CostToGo | None = None, cfg: TGuidedRRTConfig | None = None) -> None:
        self.robot = robot
        self.cost = cost
        self.cfg = cfg or TGuidedRRTConfig()
        self.rng = np.random.default_rng(self.cfg.seed)

    def plan_batch(self, starts: np.ndarray, goals: np.ndarray, time_limit: float | None = None) -> list[PlanResult]:
        """starts, goals: (P, dof); time_limit per problem."""
        errors, S, G = check_batch(self.robot, starts, goals)
        return [error_result(self.name, e, S[p], time.perf_counter()) if e else self.plan(S[p], G[p], time_limit)
                for p, e in enumerate(errors)]

    def plan(self, start: np.ndarray, goal: np.ndarray, time_limit: float | None = None) -> PlanResult:
        """start, goal: (dof,) unit coordinates."""
        t0 = time.perf_counter()
        err, s, g = check_problem(self.robot, start, goal)
        if err:
            return error_result(self.name, err, start, t0)
        cfg, rob = self.cfg, self.robot
        deadline = t0 + (cfg.time_limit if time_limit is None else time_limit)
        lo, hi = rob.lower, rob.upper

        def clear(a: np.ndarray, b: np.ndarray) -> bool:
            return bool(segments_clear(rob, a[None], b[None], cfg.min_clearance)[0])

        if clear(s, g):
            return finish_path(rob, np.stack([s, g]), self.name, time.perf_counter() - t0, None, {"iterations": 0})
        cap = cfg.max_iters + 2
        ta, tb = _Tree(s, cap), _Tree(g, cap)
        tval = np.full(cap, np.inf)  # T(node, goal) of start-tree nodes; inf once exhausted
        if self.cost is not None:
            self.cost.set_goals(torch.as_tensor(g[None], dtype=torch.float32))
            tval[0] = self._T(s)
        it = 0
        for it in range(1, cfg.max_iters + 1):
            if time.perf_counter() > deadline:
                break
            guided = self.cost is not None and self.rng.random() < cfg.guide_prob and np.isfinite(tval[: ta.n]).any()
            if guided:
                i = int(np.argmin(tval[: ta.n]))
                d = -self._grad(ta.q[i])
                q_new = np.clip(ta.q[i] + cfg.step * d, lo, hi)
                if not clear(ta.q[i], q_new):
                    tval[i] = np.inf
                    continue
                tval[i] = np.inf  # descend from the new node next time
            else:
                q_rand = self.rng.uniform(lo, hi)
                i = ta.nearest(q_rand)
                v = q_rand - ta.q[i]
                n = np.linalg.norm(v)
                q_new = ta.q[i] + v * min(1.0, cfg.step / max(n, 1e-12))
                if not clear(ta.q[i], q_new):
                    continue
            k = ta.add(q_new, i)
            if self.cost is not None:
                tval[k] = self._T(q_new)
            # connect: the other tree's nearest node by one certified straight segment
            j = tb.nearest(q_new)
            if clear(q_new, tb.q[j]):
                path = np.concatenate([ta.branch(k), tb.branch(j)[::-1]])
                info = {"iterations": it, "nodes": ta.n + tb.n}
                return finish_path(rob, path, self.name, time.perf_counter() - t0, cfg.shortcut, info, self.rng)
            # grow the goal tree too (uniform), RRT-Connect style
            q_rand = self.rng.uniform(lo, hi)
            j = tb.nearest(q_rand)
            v = q_rand - tb.q[j]
            q_b = tb.q[j] + v * min(1.0, cfg.step / max(np.linalg.norm(v), 1e-12))
            if clear(tb.q[j], q_b):
                jb = tb.add(q_b, j)
                if clear(q_b, ta.q[k]):
                    path = np.concatenate([ta.branch(k), tb.branch(jb)[::-1]])
                    info = {"iterations": it, "nodes": ta.n + tb.n}
                    return finish_path(rob, path, self.name, time.perf_counter() - t0, cfg.shortcut, info, self.rng)
        why = "time limit" if it < cfg.max_iters else "max iterations"
        return PlanResult(False, s[None], time.perf_counter() - t0, self.name, error=f"no path found ({why})",
                          info={"iterations": it, "nodes": ta.n + tb.n})

    def _T(self, q: np.ndarray) -> float:
        with torch.no_grad():
            v = self.cost.time(torch.as_tensor(q[None, None], dtype=torch.float32))
        return float(torch.nan_to_num(v, nan=np.inf).reshape(-1)[0])

    def _grad(self, q: np.ndarray) -> np.ndarray:
        with torch.enable_grad():
            _, gr = self.cost.time_and_grad(torch.as_tensor(q[None], dtype=torch.float32))
        d = torch.nan_to_num(gr.detach()).double().numpy()[0]
        n = np.linalg.norm(d)
        return d / n if n > 0 else self.rng.standard_normal(len(q)) / np.sqrt(len(q))
