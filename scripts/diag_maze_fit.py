"""Diagnostic: is the maze's error the network's capacity or the NTRL loss?

Fits the shipped time-field network to fast marching directly (supervised regression on
T_fmm(x, g) for random free goals g and all reachable cell centres x). That is NOT how ntrl
trains (ntrl learns from the obstacle geometry alone); it only measures how well this network
can represent the maze's field in a given step budget. With ``--then-ntrl N`` it then trains N
epochs with the NTRL loss from the fitted weights, to see whether that loss keeps a correct field.

    python scripts/diag_maze_fit.py config/scenes/maze_a.yaml --steps 500 --then-ntrl 100 --json out.json
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from ntrl_core.baselines.fmm import fmm_travel_time, grid_centres, grid_points  # noqa: E402
from ntrl_core.config import RunConfig, defaults_for_kind  # noqa: E402
from ntrl_core.evaluate import default_eval_goals, fmm_error  # noqa: E402
from ntrl_core.losses import mean_loss  # noqa: E402
from ntrl_core.model.timefield import TimeField  # noqa: E402
from ntrl_core.robot import PointRobot  # noqa: E402
from ntrl_core.samples import make_samples  # noqa: E402
from ntrl_core.scene.io import load_scene  # noqa: E402
from ntrl_core.speed import SpeedField  # noqa: E402
from ntrl_core.train import cosine_scale, train  # noqa: E402


def fmm_pairs(robot: PointRobot, speed: SpeedField, n_goals: int, grid: int, seed: int, same_pde: bool = False
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """-> (x (P, dof), g (P, dof), T_fmm (P,)) over the reachable cells of n_goals free goals.
    same_pde: fast marching on the PDE training sees (obstacles crossed at their slow speed), so
    the cells inside obstacles are fitted too."""
    rng = np.random.default_rng(seed)
    pts = grid_points(grid_centres(robot, grid))
    free = pts[robot.exact_clearance(pts) > 0.005]
    goals = free[rng.choice(len(free), min(n_goals, len(free)), replace=False)]
    xs, gs, ts = [], [], []
    for g in goals:
        t = fmm_travel_time(robot, speed, g, grid, through_obstacles=same_pde).T.reshape(-1)  # axis 0 = x
        ok = np.isfinite(t)
        xs.append(pts[ok])
        gs.append(np.broadcast_to(g, (int(ok.sum()), len(g))))
        ts.append(t[ok])
    return tuple(torch.as_tensor(np.concatenate(v), dtype=torch.float32) for v in (xs, gs, ts))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene")
    ap.add_argument("--steps", type=int, default=500, help="supervised steps (batch = train.batch_size)")
    ap.add_argument("--goals", type=int, default=256)
    ap.add_argument("--grid", type=int, default=64)
    ap.add_argument("--then-ntrl", type=int, default=0, metavar="EPOCHS")
    ap.add_argument("--eval-every", type=int, default=250, help="steps; NTRL epochs are logged every 20")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--same-pde", action="store_true", help="fit fast marching on the trained PDE, walls "
                    "included (can the network hold the steep field inside thin walls?)")
    ap.add_argument("--loss-pairs", type=int, default=0, help="also log the NTRL loss of the fitted field "
                    "on this many pairs drawn as training draws them")
    ap.add_argument("--config", help="a run config overlaid on the scene kind's defaults (e.g. the model's)")
    ap.add_argument("--json")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    scene = load_scene(a.scene)
    robot = PointRobot(scene)
    cfg = defaults_for_kind(scene.kind, robot.dof)
    if a.config:
        cfg = RunConfig.from_yaml(a.config, cfg)
    cfg.train.threads, cfg.train.seed, cfg.model.seed = a.threads, a.seed, a.seed
    speed = SpeedField(robot, cfg.speed, scene.kind)
    goals = default_eval_goals(robot)  # the benchmarks' goals, not among the fitted ones
    x, g, t_ref = fmm_pairs(robot, speed, a.goals, a.grid, a.seed, a.same_pde)
    loss_of = None
    if a.loss_pairs:
        held = make_samples(robot, speed, cfg.samples).rows(slice(-a.loss_pairs, None))
        lo, hi = (torch.as_tensor(v, dtype=torch.float32) for v in (robot.lower, robot.upper))

        def loss_of(m: TimeField) -> dict[str, float]:
            """The loss and its terms' unweighted means (as the training log has them)."""
            out = mean_loss(m, held, cfg.loss, lo, hi, speed=speed)
            return {"ntrl_loss": out.pop("loss"), **out}
    model = TimeField(robot.dof, cfg.model)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    tc = cfg.train
    log: list[dict] = []
    t0 = time.perf_counter()
    for step in range(1, a.steps + 1):
        for group in opt.param_groups:
            group["lr"] = tc.lr * cosine_scale((step - 1) / max(a.steps - 1, 1), tc.lr_final_ratio)
        idx = torch.randint(len(t_ref), (tc.batch_size,))
        loss = ((model(x[idx], g[idx]) - t_ref[idx]) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % a.eval_every == 0 or step == a.steps:
            model.eval()
            err = fmm_error(model, robot, speed, goals, a.grid)
            if loss_of is not None:
                err.update(loss_of(model))
            model.train()
            log.append({"phase": "fit", "step": step, "time_s": round(time.perf_counter() - t0, 1), **err})
            print(f"fit  step {step:5d}  {log[-1]['time_s']:6.0f} s  rel {err['rel_error']:.2%}  same PDE "
                  f"{err['rel_error_same_pde']:.2%}  NTRL loss {err.get('ntrl_loss', float('nan')):.3g}", flush=True)
    if a.then_ntrl:
        ntrl = RunConfig.from_dict({"train": {"epochs": a.then_ntrl, "eval_every": 20}}, cfg)
        samples = make_samples(robot, speed, ntrl.samples)

        def evaluator(m: TimeField) -> dict:
            return fmm_error(m, robot, speed, goals, a.grid)

        _, records = train(robot, samples, ntrl, evaluator=evaluator, progress=False, model=model, speed=speed)
        for r in records:
            if "rel_error" in r:
                log.append({"phase": "ntrl", **r})
                print(f"ntrl epoch {r['epoch']:4d}  rel {r['rel_error']:.2%}  (same PDE {r['rel_error_same_pde']:.2%})",
                      flush=True)
    if a.json:
        meta = {"date": time.strftime("%Y-%m-%d"), "machine": platform.processor() or platform.machine(),
                "threads": a.threads, "torch": torch.__version__, "command": " ".join(sys.argv)}
        Path(a.json).write_text(json.dumps({"meta": meta, "log": log}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
