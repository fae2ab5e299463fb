"""Sampling MPC (MPPI) over a cost-to-go, as in the NTRL demo, batched over problems.

Per iteration and problem: K action sequences of horizon H around the mean (along evenly spread
directions under a random rotation by default, or from N(mean, sigma) as the demo), each action
clamped to a step bound that grows with the clearance of the current state (a step shorter than
the clearance cannot collide); rollouts x_{t+1} = x_t + u_t; cost
w_first T(x_1, g) + w_last T(x_H, g) + a barrier on rollout states whose clearance is below a
margin; weights softmax(-cost / temperature); the weighted mean sequence is the new mean, its
first action is applied (stretched along its direction where clearance samples certify a
longer step; where it fails its certificate, the cheapest rollout step that is certified takes
its place) and the mean shifts by one (warm start). A problem ends once the
straight segment to its goal is certified free (always within ``connect_radius``); then the path
is shortcut and validated.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import torch

from ..robot import Robot, lipschitz_bound
from .base import PlanResult
from .cost import CostToGo
from .march import (
    MarchConfig,
    balls_cover,
    clearance_np,
    cost_tensor,
    host,
    long_target,
    plan_by_march,
    segments_certified_np,
    step_limit,
)
from .problem import plan_one
from .shortcut import ShortcutConfig


@dataclass
class MPPIConfig:
    """MPPI settings, unit coordinates. The demo used K=50, H=5, sigma=max_step=0.015, 200 iters.

    K=32 instead of 50: as many successes on 300 unseen problems per scene (c3d_0, c3d_1, c3d_3,
    c3d_4, two indoor plans), 10-20 % less time. A zero initial mean instead of -grad T: as many
    successes on c3d_0 and c3d_4, one model call less per problem (docs/RESULTS.md 2c). K=24
    instead of 32: every problem solved on indoor_0, indoor_1, c3d_0, c3d_4 and maze_a,
    0.91-0.97x the median time, paths within 0.1 % (maze_a +0.9 %) (2q; level on another
    machine in 2n). K=20 spread directions (``spread``) instead of 24 Gaussian draws: 0.89-0.99x
    the median time on indoor_0, indoor_1, c3d_0, c3d_4 and maze_a, every problem solved, paths
    within 0.2 % (2r).
    """

    samples: int = 20  # K
    #: 1 instead of the demo's 5: each rollout is one certified step scored by T beyond it (the
    #: cost-to-go is the terminal value). Against horizon 3, once a refused step takes a covered
    #: rollout step (rollout_fallback), 0.86-0.88x the median time indoors, 0.77x on maze_a,
    #: level on C3D, paths as long, every problem solved (docs/RESULTS.md 2l; before that
    #: fallback, horizon 1 took more iterations, 2i)
    horizon: int = 1  # H
    #: step bound = clamp(step_gain * clearance, min_step, max_step) per problem and iteration;
    #: an applied step longer than the clearance is certified by clearance samples along it.
    #: 1.8 and 0.15 instead of 0.9 and 0.1: c3d_0 7.6 -> 4.2 iterations per problem, paths as
    #: long, as many successes (docs/RESULTS.md 2f)
    max_step: float = 0.15
    min_step: float = 0.01
    step_gain: float = 1.8
    #: a first action that uses long_saturation of its bound or more is stretched along its
    #: direction to clamp(long_gain * clearance, ..., long_max_step) where long_samples
    #: clearance samples certify it, as the gradient planner's long steps; 0: never. With
    #: horizon 3, median iterations indoors 10.5 / 8.5 -> 6.5 / 5 (docs/RESULTS.md 2i)
    long_gain: float = 4.0
    long_max_step: float = 0.15
    long_samples: int = 9
    long_saturation: float = 0.9
    #: a weighted-mean step that fails its certificate (about a third of them indoors: the mean
    #: of free rollouts can cut a corner) takes the cheapest rollout's first step whose two end
    #: balls cover it, instead of standing still: indoors 0.84-0.96x the time, a third fewer
    #: iterations on average, paths within 0.3 % (docs/RESULTS.md 2j)
    rollout_fallback: bool = True
    #: sampling noise as a fraction of the step bound (demo: sigma = step = 0.015)
    noise: float = 1.0
    #: draw the rollouts' actions as mean + noise * step bound * spread_radius * u, u from a set
    #: of K - 1 directions spread evenly over the sphere and turned by a random rotation per
    #: problem and step, instead of Gaussian draws (the spread: spread_directions). The best of
    #: evenly spread directions lies nearer the best direction than the best of as many random
    #: ones, and a radius over 1 puts most candidates at the full step bound: 20 such rollouts
    #: took 0.92 / 0.97x the median time of 24 Gaussian ones on indoor_0 / indoor_1 and 0.89x
    #: in maze_a, with fewer iterations and paths as long (docs/RESULTS.md 2r)
    spread: bool = True
    spread_radius: float = 2.5
    #: cost = w_first T(x_1) + w_last T(x_H) (+ barrier); softmax(-cost / temperature).
    #: w_last 0 instead of the demo's 1: beside w_first 10 the last states' values changed
    #: nothing but the time (as many iterations; half the field values: 8-20 % faster, paths
    #: 0.3-0.5 % longer, docs/RESULTS.md 2i). The later states still pay the barrier.
    w_first: float = 10.0
    w_last: float = 0.0
    temperature: float = 0.02
    #: barrier_weight * relu(margin - clearance) / margin per rollout state (T is O(1))
    barrier_weight: float = 100.0
    #: the batched loop: iterations, joins, margins, dtype
    march: MarchConfig = field(default_factory=MarchConfig)
    #: None: no shortcutting
    shortcut: ShortcutConfig | None = field(default_factory=ShortcutConfig)
    #: start the mean along -grad T (one time_and_grad call) instead of zeros
    grad_init: bool = False
    #: seconds per batch when plan_batch gets no time limit
    time_limit: float = 5.0
    seed: int = 0


class MPPIPlanner:
    """MPPI over a CostToGo. plan_batch plans P problems together, one cost call per iteration."""

    name = "mppi"

    def __init__(self, robot: Robot, cost: CostToGo, cfg: MPPIConfig | None = None) -> None:
        self.robot = robot
        self.cost = cost
        self.cfg = cfg or MPPIConfig()
        #: the rollouts' noise (host side, as the step's arithmetic)
        self.rng = np.random.default_rng(self.cfg.seed)
        if self.cfg.spread and self.cfg.samples > 1:
            spread_bank(self.cfg.samples - 1, robot.dof)  # once, here rather than in a first plan
        self._bounds = (np.asarray(robot.lower, dtype=np.float64), np.asarray(robot.upper, dtype=np.float64))

    def plan(self, start: np.ndarray, goal: np.ndarray, time_limit: float | None = None) -> PlanResult:
        """start, goal: (dof,) unit coordinates."""
        return plan_one(self, start, goal, time_limit)

    def plan_batch(self, starts: np.ndarray, goals: np.ndarray, time_limit: float | None = None) -> list[PlanResult]:
        """starts, goals: (P, dof). time_limit: seconds for the whole batch (all advance together)."""
        cfg = self.cfg

        def init(S: np.ndarray, G: np.ndarray) -> tuple[dict[str, np.ndarray], bool]:
            return {"mean": self._init_mean(S, G)}, cfg.grad_init

        limit = cfg.time_limit if time_limit is None else time_limit
        return plan_by_march(self.name, self.robot, self.cost, starts, goals, limit, self._step, init,
                             cfg.march, cfg.shortcut, np.random.default_rng(cfg.seed))

    def _init_mean(self, S: np.ndarray, G: np.ndarray) -> np.ndarray:
        """S, G: (A, dof) -> initial mean actions (A, H, dof): zeros, or min_step along -grad T."""
        cfg = self.cfg
        mean = np.zeros((len(S), cfg.horizon, self.robot.dof))
        if cfg.grad_init:
            self.cost.set_goals(cost_tensor(G, cfg.march))
            with torch.enable_grad():
                _, gr = self.cost.time_and_grad(cost_tensor(S, cfg.march))
            gr = np.nan_to_num(host(gr))
            mean[:] = (-gr / np.maximum(np.linalg.norm(gr, axis=-1, keepdims=True), 1e-12) * cfg.min_step)[:, None, :]
        return mean

    def _step(self, xn: np.ndarray, gn: np.ndarray, state: dict[str, np.ndarray], fr: np.ndarray) -> np.ndarray:
        """One MPPI iteration for A active problems: heads xn, goals gn (A, dof), free radii fr
        (A,), state["mean"] (A, H, dof), float64 -> the heads' next states (A, dof).

        The rollouts' arithmetic runs in numpy on the host (a plan's one or two heads make
        arrays of a few hundred numbers, where torch's per-op dispatch costs more than the
        arithmetic, docs/RESULTS.md 2h); the cost-to-go sees tensors (or numpy, time_np).
        """
        cfg = self.cfg
        mean = state["mean"]
        A, H, dof = mean.shape
        K = cfg.samples
        to_goal = np.linalg.norm(gn - xn, axis=-1)
        r = step_limit(fr, cfg.step_gain, cfg.min_step, cfg.max_step, to_goal)  # (A,)
        rr = r[:, None, None, None]
        if cfg.spread and K > 1:
            bank = spread_bank(K - 1, dof)  # (rotations, K - 1, dof)
            eps = np.zeros((A, K, H, dof))
            turn = self.rng.integers(0, len(bank), (A, H))
            eps[:, 1:] = cfg.spread_radius * np.moveaxis(bank[turn], 2, 1)  # (A, K - 1, H, dof)
        else:
            eps = self.rng.standard_normal((A, K, H, dof))
            eps[:, 0] = 0.0  # keep the current mean as one candidate
        U = mean[:, None] + cfg.noise * rr * eps
        n = np.linalg.norm(U, axis=-1, keepdims=True)
        U *= np.minimum(rr / np.maximum(n, 1e-12), 1.0)
        X = xn[:, None, None, :] + U.cumsum(axis=2)  # (A, K, H, dof)
        at = [0, H - 1] if cfg.w_last and H > 1 else [0]  # (w_last 0: the last states cost nothing)
        ends = X[:, :, at].reshape(A, len(at) * K, dof)
        time_np = getattr(self.cost, "time_np", None)  # the cost in numpy, where it has one
        T = None if time_np is None else time_np(ends)
        if T is None:
            T = host(self.cost.time(cost_tensor(ends, cfg.march)))
        T = T.reshape(A, K, len(at))
        if not np.isfinite(T).all():  # (np.nan_to_num itself costs 0.03-0.04 ms)
            T = np.nan_to_num(T, nan=1e6, posinf=1e6)
        cost = cfg.w_first * T[..., 0] + cfg.w_last * T[..., -1]
        m = cfg.march.margin
        c = clearance_np(self.robot, X.reshape(-1, dof), cfg.march.device).reshape(A, K, H)
        cost += cfg.barrier_weight * (np.maximum(m - c, 0.0) / m).sum(axis=-1)
        lo, hi = self._bounds
        out = (np.maximum(lo - X, 0.0) + np.maximum(X - hi, 0.0)).sum(axis=(-1, -2))
        cost += cfg.barrier_weight * out / m
        z = -(cost - cost.min(axis=1, keepdims=True)) / cfg.temperature
        w = np.exp(z - z.max(axis=1, keepdims=True))
        w /= w.sum(axis=1, keepdims=True)  # softmax over the K rollouts, (A, K)
        new_mean = np.einsum("ak,akhd->ahd", w, U)  # (A, H, dof)
        u0 = new_mean[:, 0]
        x_new = self._certified(xn, xn + u0, u0, np.linalg.norm(u0, axis=-1), fr, to_goal, r,
                                (U[:, :, 0], c[:, :, 0], cost))
        shifted = np.concatenate([new_mean[:, 1:], new_mean[:, -1:]], axis=1)  # receding horizon
        state["mean"] = shifted
        return x_new

    def _certified(self, x: np.ndarray, x_new: np.ndarray, u0: np.ndarray, step: np.ndarray, free: np.ndarray,
                   to_goal: np.ndarray, r: np.ndarray,
                   rollouts: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """The applied step, certified: x, x_new, u0 (A, dof); step, free, to_goal, r (A,) -> (A, dof).
        rollouts: the rollouts' first actions (A, K, dof), their ends' clearances (A, K) and
        costs (A, K), for the fallback of a step that fails its certificate (rollout_fallback).

        A step shorter than free - margin is safe by the Lipschitz bound (no check); a longer one
        needs the two end balls to cover it or, along a wall, long_samples clearance samples all
        the way. A saturated step is stretched (long_gain) where its samples certify the longer
        one. Every segment to check goes through one clearance call: the three separate calls
        this took (long steps, end balls, samples) cost more in overhead than their points.
        """
        cfg = self.cfg
        m = cfg.march.margin
        risky = step > free - m
        want, x_long = np.zeros_like(risky), x_new
        if cfg.long_gain > 0:
            want, x_long = long_target(x, u0 / np.maximum(step, 1e-12)[:, None], step, free, to_goal,
                                       cfg.long_gain, cfg.long_max_step, eligible=step >= cfg.long_saturation * r)
        li, pi = np.nonzero(want)[0], np.nonzero(risky)[0]
        if len(li) + len(pi) == 0:
            return x_new
        ok, c = segments_certified_np(self.robot, x[np.concatenate([li, pi])],
                                      np.concatenate([x_long[li], x_new[pi]]), m, cfg.long_samples, cfg.march.device)
        long = np.zeros_like(want)
        long[li] = ok[: len(li)]
        out = np.where(long[:, None], x_long, x_new)
        L = lipschitz_bound(self.robot)
        end = c[len(li):, -1]  # the plain step's end: its free ball and the start's may cover it
        ball = balls_cover(step[pi], free[pi], end, m, L)
        bad = pi[~(ok[len(li):] | ball) & ~long[pi]]
        out[bad] = x[bad]
        if cfg.rollout_fallback and len(bad) and rollouts is not None:
            # the cheapest rollout whose first step the two end balls cover (its end's clearance
            # is known from the rollouts' barrier): progress without another clearance call
            U1, c1, cost = (a[bad] for a in rollouts)
            n1 = np.linalg.norm(U1, axis=-1)
            cb = np.where(balls_cover(n1, free[bad, None], c1, m, L) & (n1 > 0), cost, np.inf)
            k = cb.argmin(axis=1)
            has = np.isfinite(cb[np.arange(len(bad)), k])
            out[bad[has]] = x[bad[has]] + U1[has, k[has]]
        return out


@functools.cache
def spread_directions(m: int, dof: int, rounds: int = 400) -> np.ndarray:
    """m unit vectors spread evenly over the sphere in R^dof -> (m, dof), read-only: in 2D evenly
    spaced on the circle; beyond, a seeded start moved apart along the sphere by the gradient of
    the Riesz energy sum |x_i - x_j|^-(dof - 1) (15 in 3D: 49 degrees apart at least, where 15
    random ones came within 10). Computed once per (m, dof), in tens of milliseconds."""
    if dof == 2:
        a = 2 * np.pi * np.arange(m) / m
        x = np.stack([np.cos(a), np.sin(a)], axis=1)
    else:
        x = np.random.default_rng(0).standard_normal((m, dof))
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        for i in range(rounds if m > 1 and dof > 2 else 0):
            d = x[:, None] - x[None]  # (m, m, dof)
            r2 = (d * d).sum(-1) + np.eye(m)
            force = (d / r2[..., None] ** ((dof + 1) / 2)).sum(1)  # Riesz exponent s = dof - 1
            force -= (force * x).sum(1, keepdims=True) * x  # along the sphere
            step = 0.5 / (1 + i) ** 0.5 / np.abs(force).max() / m  # a fraction of the spacing
            x += step * force
            x /= np.linalg.norm(x, axis=1, keepdims=True)
    x.flags.writeable = False
    return x


@functools.cache
def spread_bank(m: int, dof: int, rotations: int = 256) -> np.ndarray:
    """spread_directions(m, dof) under ``rotations`` seeded random orthogonal maps (rotations
    and reflections, uniform over the orthogonal group: every map keeps the set's angles) ->
    (rotations, m, dof), read-only: a step picks one per problem (one integer draw, no matrix
    to build)."""
    g = np.random.default_rng(1).standard_normal((rotations, dof, dof))
    q, r = np.linalg.qr(g)
    q *= np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]  # (the sign fix makes it uniform)
    out = np.einsum("md,bde->bme", spread_directions(m, dof), q)
    out.flags.writeable = False
    return out
