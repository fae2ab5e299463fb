"""The batched march towards the goals that both field planners (MPPI, gradient) run.

``march`` is the loop: all problems advance together, one batched step per iteration; each
iteration also tries to join the goal with a straight segment that the clearance certifies, and
finished problems leave the batch so the cost does not grow. A head that stops making way (a
local minimum of the learned field) jumps, along a certified segment, to a nearby point of
lower T.
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..robot import Robot, lipschitz_bound
from ..scene.base import EXACT_NUMPY_MAX
from .base import PlanResult
from .cost import CostToGo
from .problem import check_batch, error_result, finish_path
from .shortcut import ShortcutConfig, unit_fractions


@dataclass
class MarchConfig:
    """Settings shared by the field planners' batched loop (unit coordinates)."""

    #: the demo's MPPI ran 200; indoors a few problems need more (docs/RESULTS.md 2f)
    max_iters: int = 400
    #: try the straight join to the goal only within this distance (inf: always)
    connect_radius: float = math.inf
    #: clearance samples along a join; a join counts when every sample's clearance exceeds
    #: connect_margin plus half the sample spacing (times L), which keeps connect_margin along the
    #: whole segment (a bare half spacing would certify it, but let it graze an obstacle)
    connect_samples: int = 33
    connect_margin: float = 2e-3
    #: every connect_stride-th join sample first; the rest only where those leave the join
    #: undecided (see segments_certified_np)
    connect_stride: int = 4
    #: march from both ends (T is symmetric, so the same field serves the reverse problem) and
    #: join the heads when they meet: a local minimum stops a problem only if it traps both ends
    bidirectional: bool = True
    #: the reverse problem starts after this many iterations (so that problems the forward
    #: march solves at once cost nothing extra). 0, since a second head costs little more than
    #: one (a certificate call joins both heads to their goals and to each other): the marches
    #: meet halfway, 9-24 % less time on average and medians as low or lower (docs/RESULTS.md 2g)
    reverse_after: int = 0
    #: a head whose net move over stall_window iterations is below stall_distance or below
    #: stall_ratio of the way it travelled (it stopped, or it oscillates) sits in a local minimum
    #: of the field; it then jumps, along a certified straight segment, to the point of lowest T
    #: among escape_samples random points within escape_radius, if that is lower than its own T
    #: (stall_window 0: never)
    stall_window: int = 10
    stall_distance: float = 0.02
    stall_ratio: float = 0.25
    escape_samples: int = 64
    escape_radius: float = 0.4
    #: a stalled head that finds no lower certified point jumps to a random certified one: a
    #: minimum of the learned field wider than escape_radius would hold it for good otherwise
    escape_uphill: bool = True
    #: clearance below which a rollout / step is penalised or refused
    margin: float = 2e-3
    #: the tensors the cost-to-go sees (the loop itself computes in float64 numpy on the host)
    dtype: torch.dtype = torch.float32
    device: str = "cpu"


StepFn = Callable[[np.ndarray, np.ndarray, dict[str, np.ndarray], np.ndarray], np.ndarray]


def cost_tensor(a: np.ndarray, cfg: MarchConfig) -> Tensor:
    """A host array as the tensor the cost-to-go sees (cfg's dtype, on cfg's device)."""
    return torch.from_numpy(np.ascontiguousarray(a)).to(device=cfg.device, dtype=cfg.dtype)


def joins_goal(robot: Robot, x: np.ndarray, g: np.ndarray, cfg: MarchConfig,
               pairs: tuple[np.ndarray, np.ndarray] | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """x, g: (P, dof) -> (joined (P,) bool, clearance at x (P,), heads joined (K,) bool or None).

    joined: the straight segment x->g is certified by clearance samples (one clearance call).
    pairs: (a, b) (K,) positions in x of heads to join to each other in the same call.
    """
    P = len(x)
    if pairs is not None:
        a, b = pairs
        x, g = np.concatenate([x, x[a]]), np.concatenate([g, x[b]])
    ok, c = segments_certified_np(robot, x, g, cfg.connect_margin, cfg.connect_samples, cfg.device,
                                  cfg.connect_stride)
    if math.isfinite(cfg.connect_radius):
        ok &= np.linalg.norm(g - x, axis=-1) <= cfg.connect_radius
    return ok[:P], c[:P, 0], None if pairs is None else ok[P:]


def host(t: Tensor) -> np.ndarray:
    """A tensor as a float64 numpy array on the host (the planners' steps compute there)."""
    return t.detach().to("cpu", torch.float64).numpy()


def clearance_np(robot: Robot, x: np.ndarray, device: str = "cpu") -> np.ndarray:
    """x: (A, dof) numpy -> (A,) float64 robot clearance: the exact one where it is cheap (up to
    Scene.clearance's own numpy limit: beyond, torch's threads are faster), else the robot's
    torch clearance on ``device``."""
    if getattr(robot, "exact_is_cheap", False) and len(x) <= EXACT_NUMPY_MAX:
        return robot.exact_clearance(x)
    with torch.no_grad():
        c = robot.clearance(torch.as_tensor(x, dtype=torch.float32, device=device))
    return c.double().cpu().numpy()


def segments_certified_np(robot: Robot, x: np.ndarray, y: np.ndarray, margin: float, n: int = 9,
                          device: str = "cpu", stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Segments x -> y (A, dof) certified by n clearance samples each, ends included: -> (clear
    (A,) bool, clearance at the samples (A, n) float64, the first at x). A segment is clear when
    every sample clears margin plus L times half the sample spacing, which keeps margin along
    the whole segment; unlike safe_step this certifies steps along a wall, far longer than the
    clearance.

    stride > 1 ((n - 1) divisible by it): every stride-th sample first. A segment they decide
    skips the rest: one of them misses the n-sample bound (blocked), or all clear the bound of
    their own, wider spacing (that certifies it alone, as soundly). Undrawn samples are NaN.
    Most of a march's goal joins are decided so (docs/RESULTS.md 2i).
    """
    L = lipschitz_bound(robot)
    s = unit_fractions(n)
    d = y - x
    half = L * np.linalg.norm(d, axis=-1) / 2
    need = half / (n - 1) + margin
    if stride <= 1 or (n - 1) % stride:
        c = _clearance_along(robot, x, d, s, device)
        return (c > need[:, None]).all(axis=1), c
    sc = s[::stride]
    cc = _clearance_along(robot, x, d, sc, device)  # (A, n_coarse)
    ok = (cc > (half / (len(sc) - 1) + margin)[:, None]).all(axis=1)
    rest = ~ok & (cc > need[:, None]).all(axis=1)  # neither certified nor blocked yet
    c = np.full((len(x), n), np.nan)
    c[:, ::stride] = cc
    if rest.any():
        fine = np.ones(n, dtype=bool)
        fine[::stride] = False
        cf = _clearance_along(robot, x[rest], d[rest], s[fine], device)
        c[np.ix_(rest, fine)] = cf
        ok[rest] = (cf > need[rest, None]).all(axis=1)
    return ok, c


def _clearance_along(robot: Robot, x: np.ndarray, d: np.ndarray, s: np.ndarray, device: str) -> np.ndarray:
    """Clearance at x + s_j d: x, d (A, dof), s (m,) -> (A, m), one call."""
    pts = x[:, None, :] + s[None, :, None] * d[:, None, :]
    return clearance_np(robot, pts.reshape(-1, x.shape[1]), device).reshape(len(x), len(s))


def march(
    robot: Robot,
    cost: CostToGo,
    starts: np.ndarray,
    goals: np.ndarray,
    step: StepFn,
    state: dict[str, np.ndarray],
    cfg: MarchConfig,
    deadline: float,
    goals_set: bool = False,
    partners: np.ndarray | None = None,
    dormant: np.ndarray | None = None,
    wake_after: int = 0,
) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Run the batched loop. starts, goals: (P, dof) float64 (already checked).

    step(x (A, dof), g (A, dof), state (arrays (A, ...)), free radius (A,) = clearance / L) -> x_new (A, dof)
    advances the A active problems, all float64 numpy arrays; ``state`` (e.g. MPPI's mean
    actions) is compacted with them. The loop runs in numpy on the host whatever the device:
    on a plan's one or two heads torch's per-op dispatch cost more than its arithmetic
    (docs/RESULTS.md 2s); only the cost-to-go sees tensors (``cost_tensor``).
    goals_set: the caller already called cost.set_goals(goals) (saves re-embedding the goals).
    partners: (P,) int, optional: problem partners[p] solves the same task the other way round;
    each iteration tries to join the two heads with a certified segment, and a pair ends as soon
    as either problem reaches its goal or the heads meet.
    dormant: (P,) bool, optional: these problems join the batch only after ``wake_after``
    iterations, and only if their partner is still marching. ``state`` covers all P problems.
    Returns (paths [P] of (N_p, dof) float64, reached (P,) bool, iterations (P,), seconds (P,),
    met (P,) bool). A reached path ends at its goal; a met path ends at its head, which the
    certified segment joins to its partner's head.
    """
    t0 = time.perf_counter()
    P, dof = starts.shape
    X0 = np.asarray(starts, dtype=np.float64)
    G = np.asarray(goals, dtype=np.float64)
    # visited states, one record per iteration (no (P, max_iters) buffer: max_iters may be huge)
    rec_idx: list[np.ndarray] = []
    rec_x: list[np.ndarray] = []
    reached = np.zeros(P, dtype=bool)
    met = np.zeros(P, dtype=bool)
    seconds = np.zeros(P)
    idx = np.arange(P)
    part = None if partners is None else np.asarray(partners, dtype=np.int64)
    x, g = X0.copy(), G
    sleeping = None
    if dormant is not None and bool(np.any(dormant)):
        sleeping = {"idx": idx[dormant], "state": state}
        awake = ~np.asarray(dormant, dtype=bool)
        idx, x, g = idx[awake], x[awake], g[awake]
        state = {k: v[awake] for k, v in state.items()}
        if goals_set:
            _keep_goals(cost, awake, g, cfg)
    if not goals_set:
        cost.set_goals(cost_tensor(g, cfg))
    lo, hi = np.asarray(robot.lower, dtype=np.float64), np.asarray(robot.upper, dtype=np.float64)
    L = lipschitz_bound(robot)
    # where each problem was when the stall window began and how far it travelled since (by
    # problem id; a reverse problem woken in mid-window starts from its start)
    anchor, travel = X0.copy(), np.zeros(P)
    rng = np.random.default_rng(0)
    pairs, pairs_of = None, None  # the heads' pairs among the active problems, for which idx
    # no_grad, not inference_mode: goal embeddings made here may enter a gradient step later
    with torch.no_grad():
        for it in range(cfg.max_iters + 1):
            # Try the straight join first: in free space this ends the problem at once. Pairs
            # march together only once awake; their heads' join shares the certificate call.
            if part is not None and sleeping is None and idx is not pairs_of:  # the active set changed
                pairs, pairs_of = _pairs(idx, part), idx
            done, c, joined = joins_goal(robot, x, g, cfg, pairs)
            reached[idx[done]] = True
            if pairs is not None:
                done = done | _meets_partner(idx, pairs, joined, done, met)
            if done.any():
                seconds[idx[done]] = time.perf_counter() - t0
                keep = ~done
                idx, x, g = idx[keep], x[keep], g[keep]
                state = {k: v[keep] for k, v in state.items()}
                c = c[keep]
                if len(idx) == 0:
                    break
                _keep_goals(cost, keep, g, cfg)
            if it == cfg.max_iters or time.perf_counter() > deadline:
                break
            if sleeping is not None and it >= wake_after:
                idx, x, g, state, c = _wake(robot, sleeping, idx, x, g, state, c, X0, G, part, cfg)
                sleeping = None
                cost.set_goals(cost_tensor(g, cfg))
            x_new = np.minimum(np.maximum(step(x, g, state, c / L), lo), hi)
            if cfg.stall_window > 0:
                travel[idx] += np.linalg.norm(x_new - x, axis=-1)  # idx has no repeats
                if (it + 1) % cfg.stall_window == 0:
                    x_new = _escape_stalls(robot, cost, x, x_new, g, idx, anchor, travel, cfg, rng, lo, hi)
            x = x_new
            rec_idx.append(idx)
            rec_x.append(x)
    seconds[~(reached | met)] = time.perf_counter() - t0
    if rec_idx:
        I = np.concatenate(rec_idx)
        Xs = np.concatenate(rec_x)
        order = np.argsort(I, kind="stable")  # per problem, in iteration order
        counts = np.bincount(I, minlength=P)
        per = np.split(Xs[order], np.cumsum(counts)[:-1])
    else:
        counts = np.zeros(P, dtype=np.int64)
        per = [np.zeros((0, dof))] * P
    paths = []
    for p in range(P):
        path = np.concatenate([starts[p][None], per[p]])
        if reached[p]:
            path = np.concatenate([path, goals[p][None]], axis=0)
        paths.append(path)
    return paths, reached, counts, seconds, met


def _escape_stalls(robot: Robot, cost: CostToGo, x: np.ndarray, x_new: np.ndarray, g: np.ndarray,
                   idx: np.ndarray, anchor: np.ndarray, travel: np.ndarray, cfg: MarchConfig,
                   rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """At the end of a stall window: the heads after this iteration, x_new (A, dof), except that a
    head that stalled jumps out of its local minimum instead (see MarchConfig), along a segment
    certified from its position x (A, dof) before the step (the last state of its path).

    anchor (P, dof), travel (P,) are indexed by problem id idx (A,) and updated in place. Costs
    with ``subset(rows)`` evaluate the stalled problems' goals through it; others have their
    goals swapped for one call and then restored.
    """
    net = np.linalg.norm(x_new - anchor[idx], axis=-1)
    stalled = (net < cfg.stall_distance) | (net < cfg.stall_ratio * travel[idx])
    anchor[idx] = x_new
    travel[idx] = 0.0
    if not stalled.any():
        return x_new
    rows = np.nonzero(stalled)[0]  # positions among the active problems
    h = x[rows]
    R, dof = h.shape
    M = cfg.escape_samples
    u = rng.standard_normal((R, M, dof))
    u /= np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-12)
    rad = cfg.escape_radius * np.sqrt(rng.uniform(size=(R, M, 1)))
    cand = np.concatenate([h[:, None], np.minimum(np.maximum(h[:, None] + rad * u, lo), hi)], axis=1)
    subset = getattr(cost, "subset", None)
    if subset is not None:  # the stalled problems' goals, without embedding them again
        T = subset(torch.from_numpy(rows).to(cfg.device)).time(cost_tensor(cand, cfg))
    else:
        cost.set_goals(cost_tensor(g[rows], cfg))
        try:
            T = cost.time(cost_tensor(cand, cfg))
        finally:
            cost.set_goals(cost_tensor(g, cfg))
    T = np.nan_to_num(host(T), nan=1e6, posinf=1e6)  # (R, M + 1); column 0: the head
    ok, _, _ = joins_goal(robot, np.repeat(h, M, axis=0), cand[:, 1:].reshape(R * M, dof),
                          dataclasses.replace(cfg, connect_radius=math.inf))
    okm = ok.reshape(R, M)
    T_c = np.where(okm, T[:, 1:], np.inf)
    best = T_c.argmin(axis=1)
    move = T_c[np.arange(R), best] < T[:, 0]
    if cfg.escape_uphill:
        some = okm.any(axis=1)
        # a random certified candidate (rows with none do not move anyway)
        pick = np.array([rng.choice(np.nonzero(r)[0]) if r.any() else 0 for r in okm], dtype=np.int64)
        best = np.where(move, best, pick)
        move = move | some
    if not move.any():
        return x_new
    x_new = x_new.copy()
    jump = rows[move]
    x_new[jump] = cand[move, 1 + best[move]]
    anchor[idx[jump]] = x_new[jump]
    return x_new


def _keep_goals(cost: CostToGo, keep: np.ndarray, g: np.ndarray, cfg: MarchConfig) -> None:
    """Drop the goals of finished problems: keep (A,) bool; g: the kept goals. Costs that can
    select among their goals' embeddings (``keep_goals``) avoid embedding them again."""
    fn = getattr(cost, "keep_goals", None)
    if fn is not None:
        fn(torch.from_numpy(keep).to(cfg.device))
    else:
        cost.set_goals(cost_tensor(g, cfg))


def _wake(robot: Robot, sleeping: dict, idx: np.ndarray, x: np.ndarray, g: np.ndarray,
          state: dict[str, np.ndarray], c: np.ndarray, X0: np.ndarray, G: np.ndarray,
          part: np.ndarray | None, cfg: MarchConfig):
    """Add the sleeping problems whose partner is still active to the batch."""
    w = sleeping["idx"]
    if part is not None:
        active = np.zeros(len(X0), dtype=bool)
        active[idx] = True
        w = w[active[part[w]]]
    if len(w) == 0:
        return idx, x, g, state, c
    full = sleeping["state"]
    xw = X0[w]
    cw = clearance_np(robot, xw, cfg.device)
    state = {k: np.concatenate([v, full[k][w]]) for k, v in state.items()}
    return (np.concatenate([idx, w]), np.concatenate([x, xw]), np.concatenate([g, G[w]]), state,
            np.concatenate([c, cw]))


def _pairs(idx: np.ndarray, part: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions (a, b) among the active problems idx (A,) of each pair whose two problems are
    both active, a the one with the smaller id."""
    pos = np.full(len(part), -1, dtype=np.int64)
    pos[idx] = np.arange(len(idx))
    pp = pos[part[idx]]  # the partner's position among the active problems, -1 if asleep
    a = np.nonzero((pp >= 0) & (idx < part[idx]))[0]
    return a, pp[a]


def _meets_partner(idx: np.ndarray, pairs: tuple[np.ndarray, np.ndarray], joined: np.ndarray,
                   done: np.ndarray, met: np.ndarray) -> np.ndarray:
    """(A,) bool: active problems whose pair ends now, because the partner just reached its goal
    or the two heads joined (joined (K,) over ``pairs``; then both are marked in ``met``)."""
    a, b = pairs
    ends = np.zeros_like(done)
    if not (joined.any() or done.any()):  # most iterations: nothing to end
        return ends
    ends[a] = done[b]
    ends[b] = done[a]
    hit = joined & ~done[a] & ~done[b]
    if hit.any():
        ha, hb = a[hit], b[hit]
        ends[ha] = True
        ends[hb] = True
        met[idx[ha]] = True
        met[idx[hb]] = True
    return ends


def safe_step(robot: Robot, x_new: np.ndarray, step: np.ndarray, free: np.ndarray, margin: float,
              device: str = "cpu") -> np.ndarray:
    """(A,) bool: the step of length ``step`` from a point of free radius ``free`` to x_new (A, dof)
    is certified: x_new keeps the margin and the two free balls together cover the segment."""
    L = lipschitz_bound(robot)
    return balls_cover(step, free, clearance_np(robot, x_new, device), margin, L)


def balls_cover(step: np.ndarray, free: np.ndarray, c_end: np.ndarray, margin: float, L: float) -> np.ndarray:
    """safe_step's test on a known end clearance c_end (any shape broadcasting with step): the end
    keeps the margin and the free balls of radius ``free`` at the start and c_end / L at the end
    together cover a straight step of length ``step``."""
    return (c_end > margin) & (step <= free + c_end / L)


def long_step(robot: Robot, x: np.ndarray, u: np.ndarray, step: np.ndarray, free: np.ndarray,
              to_goal: np.ndarray, gain: float, max_step: float, samples: int, margin: float,
              device: str = "cpu", eligible: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The gradient planner's long steps (MPPI certifies long_target's candidates together with
    its other segments): from x (A, dof) along unit directions u (A, dof), a step of
    min(gain * free, max_step, to_goal) instead of ``step`` (A,) where that is over 1 % longer,
    the row is ``eligible`` and ``samples`` clearance samples certify it (segments_certified_np).
    Near obstacles the clearance bound alone makes steps short; along a wall these are far longer.
    -> (taken (A,) bool, the long steps' ends (A, dof))."""
    want, x_long = long_target(x, u, step, free, to_goal, gain, max_step, eligible)
    if not want.any():
        return want, x
    return want & segments_certified_np(robot, x, x_long, margin, samples, device)[0], x_long


def long_target(x: np.ndarray, u: np.ndarray, step: np.ndarray, free: np.ndarray, to_goal: np.ndarray,
                gain: float, max_step: float, eligible: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """long_step's candidates, not yet certified: -> (wanted (A,) bool, their ends (A, dof))."""
    r_long = np.minimum(np.minimum(gain * free, max_step), to_goal)
    want = r_long > 1.01 * step
    if eligible is not None:
        want &= eligible
    return want, x + r_long[:, None] * u


def step_limit(free: np.ndarray, gain: float, min_step: float, max_step: float,
               to_goal: np.ndarray | None = None) -> np.ndarray:
    """Free radius (A,) -> per-problem step bound (A,).

    A step shorter than the free radius cannot collide, so free space takes long steps and tight
    spots short ones; near the goal the bound shrinks to the distance left (no overshoot).
    """
    r = np.minimum(np.maximum(gain * free, min_step), max_step)  # (np.clip: 5x the overhead)
    return r if to_goal is None else np.minimum(r, np.maximum(to_goal, 1e-6))


def plan_by_march(
    name: str,
    robot: Robot,
    cost: CostToGo,
    starts,
    goals,
    limit: float,
    step: StepFn,
    init_state: Callable[[np.ndarray, np.ndarray], tuple[dict[str, np.ndarray], bool]],
    cfg: MarchConfig,
    shortcut: ShortcutConfig | None,
    rng: np.random.Generator | None = None,
) -> list[PlanResult]:
    """What both field planners do around ``march``: check the inputs, march the valid problems
    together, then shortcut and certify each path. init_state(starts, goals) -> (state, goals_set).

    planning_time_s of each result is the batch's time divided by P (amortised);
    info["latency_s"] is the batch's wall time.
    """
    t0 = time.perf_counter()
    errors, S, G = check_batch(robot, starts, goals)
    ok = [p for p, e in enumerate(errors) if e is None]
    results: list[PlanResult | None] = [None] * len(errors)
    for p, e in enumerate(errors):
        if e is not None:
            results[p] = error_result(name, e, S[p], t0)
    if ok:
        hold = getattr(cost, "hold", None)  # e.g. the numpy field's BLAS threads, once per plan
        try:
            with hold() if hold is not None else contextlib.nullcontext():
                paths, reached, iters, how = _march_ok(robot, cost, S[ok], G[ok], step, init_state, cfg,
                                                       t0 + limit)
        except (RuntimeError, ValueError, IndexError) as e:  # a broken cost: report, don't crash
            return [r or PlanResult(False, S[p][None], time.perf_counter() - t0, name,
                                    error=f"planner failed: {e}") for p, r in enumerate(results)]
        march_time = time.perf_counter() - t0
        for j, p in enumerate(ok):
            info = {"iterations": int(iters[j]), "reached": bool(reached[j]), "batch_size": len(errors),
                    "direction": how[j]}
            if not reached[j]:
                why = "time limit" if iters[j] < cfg.max_iters else "max iterations"
                results[p] = PlanResult(False, paths[j], march_time / len(errors), name,
                                        error=f"goal not reached ({why})", info=info)
                continue
            results[p] = finish_path(robot, paths[j], name, 0.0, shortcut, info, rng)
    total = time.perf_counter() - t0
    out = []
    for r in results:
        assert r is not None
        r.info["latency_s"] = total if not r.info.get("input_error") else r.planning_time_s
        r.planning_time_s = total / len(results)
        out.append(r)
    return out


def _march_ok(robot: Robot, cost: CostToGo, S: np.ndarray, G: np.ndarray, step: StepFn, init_state,
              cfg: MarchConfig, deadline: float) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, list[str]]:
    """March the checked problems S, G: (P, dof), one way or both. -> (paths [P], reached (P,),
    iterations (P,), how [P]: "forward", "backward", "met" or "none"); a reached path runs from
    S[p] to G[p]."""
    P = len(S)
    if not cfg.bidirectional:
        state, goals_set = init_state(S, G)
        paths, reached, iters, _, _ = march(robot, cost, S, G, step, state, cfg, deadline, goals_set=goals_set)
        return paths, reached, iters, ["forward" if r else "none" for r in reached]
    # problems P..2P-1 run from the goals back to the starts
    S2, G2 = np.concatenate([S, G]), np.concatenate([G, S])
    partners = np.concatenate([np.arange(P, 2 * P), np.arange(P)])
    dormant = np.arange(2 * P) >= P if cfg.reverse_after > 0 else None
    state, goals_set = init_state(S2, G2)
    paths2, reached2, iters2, _, met = march(robot, cost, S2, G2, step, state, cfg, deadline,
                                             goals_set=goals_set, partners=partners, dormant=dormant,
                                             wake_after=cfg.reverse_after)
    paths, how = [], []
    reached, iters = np.zeros(P, dtype=bool), np.maximum(iters2[:P], iters2[P:])
    for p in range(P):
        fwd, bwd = paths2[p], paths2[P + p]
        if reached2[p]:
            path, h = fwd, "forward"
        elif reached2[P + p]:
            path, h = bwd[::-1].copy(), "backward"
        elif met[p]:
            path, h = np.concatenate([fwd, bwd[::-1]]), "met"
        else:
            path, h = fwd, "none"
        reached[p] = h != "none"
        paths.append(path)
        how.append(h)
    return paths, reached, iters, how
