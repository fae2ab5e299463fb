"""Diagnostic: how low is the NTRL loss of the true travel-time field, against a trained one?

The truth here is fast marching on the PDE the network is trained on (|grad T| = 1 / S*, walls
crossed at their slow speed), on a fine grid, with grad T from the grid. Pairs follow the
training distribution: anchors drawn as the training starts are (as many from the band near
the obstacles as uniform, then those inside obstacles dropped: fast marching needs a free
source), and for each anchor goals along random directions at U(0, sqrt(dof)), as
ntrl_core/samples.py draws them. By
T's symmetry one fast-marching solve per anchor gives T and grad T at every goal end; the loss
terms of ntrl_core/losses.py (the run's weights, causality weight included) are evaluated at
the goal ends and doubled, as the half of the pairs that swap ends makes both ends alike. The
trained field is evaluated on the same pairs. Per-term means are split by the goal end's
clearance: inside obstacles, the band within d_max of them, the open space beyond.

    python scripts/diag_loss_at_truth.py pretrained/maze_a --grid 1024 --anchors 16 --json out.json

The grid gradient beside the walls converges slowly (on maze_a the truth's band L_N is 1.66 at
256 cells, 0.29 at 512 and 0.12 at 1024): use 1024 cells or more. 2D scenes only.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import skfmm
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from ntrl_core.baselines.fmm import grid_centres, grid_points, interpolate_grid  # noqa: E402
from ntrl_core.losses import _step_cost  # noqa: E402
from ntrl_core.run import Run  # noqa: E402
from ntrl_core.samples import goals_around, near_band_points, uniform_points  # noqa: E402

REGIONS = ("inside", "band", "open")


def solve_same_pde(S: np.ndarray, pts: np.ndarray, dx: np.ndarray, source: np.ndarray, s_source: float
                   ) -> np.ndarray:
    """Fast marching from ``source`` on speed grid S (cell size dx), obstacles crossed, values kept
    inside them."""
    dist = np.linalg.norm(pts - source, axis=1).reshape(S.shape)
    r = 1.5 * dx.max()
    T = np.asarray(skfmm.travel_time(dist - r, S, dx=dx, order=2)) + r / s_source
    T[dist < r] = dist[dist < r] / s_source
    return T


def loss_terms(run: Run, g: np.ndarray, t: np.ndarray, grad: np.ndarray, field, s: np.ndarray,
               n: np.ndarray) -> dict[str, np.ndarray]:
    """Weighted per-pair terms at the goal end g (M, dof): T (M,), grad_g T (M, dof), field(x) -> T.
    The formulas of ntrl_loss, in numpy on given gradients; the TD step's cost is losses.py's own."""
    lc, speed = run.config.loss, run.speed
    ng = np.linalg.norm(grad, axis=1)
    le = (np.sqrt(s * ng + 1e-12) - 1) ** 2
    h = lc.td_step
    g1 = np.clip(g - h * grad / np.maximum(ng, 1e-8)[:, None], run.robot.lower, run.robot.upper)
    cost = _step_cost(torch.from_numpy(g), torch.from_numpy(g1), torch.from_numpy(s), h, lc, speed).numpy()
    ltd = (t > cost) * (t - cost - field(g1)) ** 2
    ln = (lc.normal_offset - s) * ((s[:, None] * grad + n) ** 2).sum(1)
    w = np.exp(-lc.lambda_c * t) if lc.causality else np.ones_like(t)
    # doubled: the start end contributes as much (half the pairs swap ends)
    return {"eikonal": 2 * w * lc.w_eikonal * le * lc.eikonal, "td": 2 * w * lc.w_td * ltd * lc.td,
            "normal": 2 * w * lc.w_normal * ln * lc.normal}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("--grid", type=int, default=1024)
    ap.add_argument("--anchors", type=int, default=16)
    ap.add_argument("--goals", type=int, default=3000, help="goal ends per anchor")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    run = Run.load(args.run)
    robot, speed = run.robot, run.speed
    if robot.dof != 2:
        print("diag_loss_at_truth: 2D scenes only", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    axes = grid_centres(robot, args.grid)
    dx = np.array([(a[-1] - a[0]) / (len(a) - 1) for a in axes])
    pts = grid_points(axes)
    clear = robot.exact_clearance(pts)
    S = speed.from_distance(torch.from_numpy(clear)).numpy().astype(np.float64).reshape((args.grid,) * 2)
    rng = np.random.default_rng(args.seed)
    anchors = np.concatenate([near_band_points(robot, speed, rng, 4 * args.anchors),
                              uniform_points(rng, robot.lower, robot.upper, 4 * args.anchors)])
    anchors = anchors[robot.exact_clearance(anchors) > 0]
    anchors = anchors[rng.permutation(len(anchors))[: args.anchors]]
    sums = {who: {r: {k: [] for k in ("eikonal", "td", "normal")} for r in REGIONS} for who in ("truth", "model")}
    counts = {r: 0 for r in REGIONS}
    per_anchor: dict[str, list[float]] = {"truth": [], "model": []}
    t_sum, t_n = {"truth": 0.0, "model": 0.0}, {"truth": 0, "model": 0}
    for a in anchors:
        s_a = float(speed(torch.from_numpy(a[None]))[0])
        T = solve_same_pde(S, pts, dx, a, s_a)
        gx, gy = np.gradient(T, *dx)
        g = goals_around(rng, np.repeat(a[None], args.goals, 0), robot.lower, robot.upper, float(np.sqrt(robot.dof)))
        g = g[np.linalg.norm(g - a, axis=1) > 0.01]
        s, n = (x.numpy().astype(np.float64) for x in speed.speed_and_normal(torch.from_numpy(g)))
        d = robot.exact_clearance(g)
        region = np.where(d <= 0, 0, np.where(d < speed.cfg.d_max, 1, 2))
        at = torch.as_tensor(a, dtype=torch.float32)
        gt = torch.from_numpy(g).float().requires_grad_(True)
        tm = run.model(at.expand_as(gt), gt)
        (gm,) = torch.autograd.grad(tm.sum(), gt)

        def model_field(x: np.ndarray, at: torch.Tensor = at) -> np.ndarray:
            with torch.no_grad():
                xt = torch.from_numpy(x).float()
                return run.model(at.expand_as(xt), xt).double().numpy()

        def true_field(x: np.ndarray, T: np.ndarray = T) -> np.ndarray:
            return interpolate_grid(T, axes, x)

        grad_true = np.stack([interpolate_grid(gx, axes, g), interpolate_grid(gy, axes, g)], 1)
        for who, t, grad, field in (("truth", true_field(g), grad_true, true_field),
                                    ("model", tm.detach().double().numpy(), gm.double().numpy(), model_field)):
            terms = loss_terms(run, g, t, grad, field, s, n)
            ok = np.all([np.isfinite(v) for v in terms.values()], axis=0)
            per_anchor[who].append(float(sum(v[ok].sum() for v in terms.values()) / ok.sum()))
            t_sum[who] += float(t[ok].sum())
            t_n[who] += int(ok.sum())
            for ri, r in enumerate(REGIONS):
                m = ok & (region == ri)
                for k, v in terms.items():
                    sums[who][r][k].append(float(v[m].sum()))
        for ri, r in enumerate(REGIONS):
            counts[r] += int((region == ri).sum())
    total = sum(counts.values())
    out = {"run": args.run, "grid": args.grid, "anchors": len(anchors), "goals_per_anchor": args.goals,
           "machine": platform.processor() or platform.machine(), "seconds": round(time.perf_counter() - t0, 1),
           "loss": {who: float(np.mean(v)) for who, v in per_anchor.items()},
           "loss_sd_over_anchors": {who: float(np.std(v)) for who, v in per_anchor.items()},
           "mean_T": {who: t_sum[who] / max(t_n[who], 1) for who in t_sum},
           "share": {r: counts[r] / total for r in REGIONS},
           # each term's contribution to the mean loss, by the goal end's region
           "terms": {who: {r: {k: float(np.sum(v) / total) for k, v in sums[who][r].items()} for r in REGIONS}
                     for who in sums}}
    print(f"loss on the training pair distribution: truth {out['loss']['truth']:.3g}, "
          f"trained field {out['loss']['model']:.3g}; mean T {out['mean_T']['truth']:.3f} / "
          f"{out['mean_T']['model']:.3f} "
          f"({len(anchors)} anchors, grid {args.grid})")
    for r in REGIONS:
        row = " ".join(f"{k} {out['terms']['truth'][r][k]:.2g} / {out['terms']['model'][r][k]:.2g}"
                       for k in ("eikonal", "td", "normal"))
        print(f"  {r:6s} ({out['share'][r]:.0%} of goal ends), truth / trained: {row}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
