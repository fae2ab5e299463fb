"""Benchmark 1: the paper's maze table redone. Each variant trains from the same samples with
the same budget, then its T is compared with fast marching on a grid (3 fixed goals).

Variants: ours, the four ablations (-L_E, -L_TD, -L_N, -L_C), the metric alternatives (IQE, PQE,
MRN, Deep Norm, Euclidean) with everything else ours, and NTFields / P-NTFields as configurations
(factorised T = |q_s - q_g| / tau, Eikonal loss only; P-NTF adds the viscosity term).

    python scripts/bench_maze.py config/scenes/maze_a.yaml --epochs 100 --json out.json [--variants=ours,-L_E,NTF]
    # the fixed-epoch protocol of docs/RESULTS.md 3q: 250 epochs, the converged reference
    python scripts/bench_maze.py config/scenes/maze_c.yaml --epochs 250 --ref-grid 1024 --eval-every 50 \
        --threads 1 --seed 2 --variants=ours,NTF --json out.json
    python scripts/bench_maze.py --merge a.json b.json ...     # one table from several partial runs
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from ntrl_core.config import RunConfig, defaults_for_kind  # noqa: E402
from ntrl_core.evaluate import default_eval_goals, fmm_error  # noqa: E402
from ntrl_core.robot import PointRobot  # noqa: E402
from ntrl_core.samples import make_samples  # noqa: E402
from ntrl_core.scene.io import load_scene  # noqa: E402
from ntrl_core.speed import SpeedField  # noqa: E402
from ntrl_core.train import train  # noqa: E402

#: NTFields' own loss: ours' other terms off, and L_E at its constant weight (the mazes ease
#: ours' since docs/RESULTS.md 3y; NTF and P-NTF stay as measured before)
OFF = {"td": False, "normal": False, "causality": False, "w_eikonal_end": None}
#: NTF's best weight average: longer ones cost it 0.01-0.07 points on maze_c (docs/RESULTS.md
#: 3z); the mazes' default again since 3af, kept explicit so that NTF's runs do not move with it
NTF_EMA = {"ema_decay": 0.9}
VARIANTS: dict[str, dict] = {
    "ours": {},
    "-L_E": {"loss": {"eikonal": False}},
    "-L_TD": {"loss": {"td": False}},
    "-L_N": {"loss": {"normal": False}},
    "-L_C": {"loss": {"causality": False}},
    "IQE": {"model": {"metric": "iqe"}},
    "PQE": {"model": {"metric": "pqe"}},
    "MRN": {"model": {"metric": "mrn"}},
    "DN": {"model": {"metric": "deepnorm"}},
    "Euclidean": {"model": {"metric": "euclidean"}},
    "NTF": {"model": {"kind": "ntf"}, "loss": OFF, "train": NTF_EMA},
    "P-NTF": {"model": {"kind": "ntf"}, "loss": {**OFF, "viscosity": 1e-3}, "train": NTF_EMA},
    # not in the paper: ours with the arms' smaller L_N weight (narrow corridors, where the
    # normal points across the corridor and the optimal direction runs along it); the mazes'
    # default since docs/RESULTS.md 3x, where "ours w_N=1e-3" is the demo's weight instead
    "ours w_N/5": {"loss": {"w_normal": 2e-4}},
    "ours w_N=1e-3": {"loss": {"w_normal": 1e-3}},
    # the mazes' L_E weight eases from 0.01 to 0.003 since docs/RESULTS.md 3y; this keeps it at 0.01
    "ours w_E const": {"loss": {"w_eikonal_end": None}},
    # the mazes' weight average was 0.97 from docs/RESULTS.md 3z to 3af (0.9 since, with the
    # anchors divided by the graph's stretch); this keeps 0.97's
    "ours ema 0.97": {"train": {"ema_decay": 0.97}},
    # not in the paper: ours with T = |q_s - q_g| + D (learns open 3D space faster, RESULTS 3b)
    "ours +prior": {"model": {"euclidean_prior": True}},
    # not in the paper: ours with a TD step 2.5x the paper's (information travels further per step)
    "ours h=0.05": {"loss": {"td_step": 0.05}},
}


def run_variant(scene_path: str, name: str, epochs: int, grid: int, seed: int, threads: int | None = None,
                ref_grid: int | None = None, eval_every: int = 0, goals: int = 3) -> dict:
    """Train one variant and compare its T with fast marching on ``grid`` cells (solved on
    ``ref_grid`` cells where given) for ``goals`` goals (default_eval_goals). eval_every > 0:
    also every that many epochs, in ``curve`` (the evaluation's time is not counted in
    train_time_s)."""
    scene = load_scene(scene_path)
    robot = PointRobot(scene)
    base = defaults_for_kind(scene.kind, robot.dof)
    base.train.epochs = epochs
    base.train.seed = base.samples.seed = base.model.seed = seed
    base.train.threads = threads  # train() sets torch's threads from this (None: all cores)
    cfg = RunConfig.from_dict(VARIANTS[name], base)
    speed = SpeedField(robot, cfg.speed, scene.kind)
    samples = make_samples(robot, speed, cfg.samples)
    cfg.train.eval_goals = goals
    goals = default_eval_goals(robot, goals)
    refs: dict = {}  # fast marching per goal, solved once for every evaluation
    spent = {"s": 0.0, "last": None}

    def evaluate(m) -> dict:
        t = time.perf_counter()
        spent["last"] = fmm_error(m, robot, speed, goals, grid, ref_grid=ref_grid, refs=refs)
        spent["s"] += time.perf_counter() - t
        return spent["last"]

    cfg.train.eval_every = eval_every
    t0 = time.perf_counter()
    model, records = train(robot, samples, cfg, progress=False, speed=speed,
                           evaluator=evaluate if eval_every else None)
    t_train = time.perf_counter() - t0 - spent["s"]
    # the last epoch is always evaluated, the returned model last of all (the average, if any)
    err = spent["last"] if eval_every else evaluate(model)
    # with a weight average (train.ema_decay) rel_error is the average's, raw_rel_error the trained weights'
    keys = ("rel_error", "spurious_minima", "rel_error_per_goal", "raw_rel_error", "raw_spurious_minima",
            "raw_rel_error_per_goal")
    curve = [{"epoch": r["epoch"], **{k: r[k] for k in keys if k in r}} for r in records if "rel_error" in r]
    return {"scene": scene.name, "variant": name, "seed": seed, "epochs": len(records), "train_time_s": t_train,
            "grid": grid, "ref_grid": ref_grid or grid, "abs_error_scene_units": err["abs_error"] * scene.scale,
            **err, **({"curve": curve} if curve else {})}


def table(rows: list[dict]) -> str:
    scenes = sorted({r["scene"] for r in rows})
    names = [v for v in VARIANTS if any(r["variant"] == v for r in rows)]
    cell = {(r["scene"], r["variant"]): r for r in rows}
    out = ["| maze | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for s in scenes:
        vals = []
        for v in names:
            r = cell.get((s, v))
            vals.append(f"{r['abs_error_scene_units']:.2f} ({r['rel_error']:.1%})" if r else "-")
        out.append(f"| {s} | " + " | ".join(vals) + " |")
    return "\n".join(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenes", nargs="*")
    ap.add_argument("--variants", default=",".join(VARIANTS),
                    help="comma-separated, e.g. --variants=ours,-L_E (with '=': names start with '-')")
    ap.add_argument("--epochs", type=int, default=100)
    ap.add_argument("--grid", type=int, default=128)
    ap.add_argument("--ref-grid", type=int, default=None,
                    help="solve fast marching on this many cells, read at --grid's (RESULTS 3h: 1024)")
    ap.add_argument("--eval-every", type=int, default=0, help="also evaluate every N epochs (the JSON's curve)")
    ap.add_argument("--goals", type=int, default=3,
                    help="evaluation goals (the first three are always the same; RESULTS 3r used 10 at the end)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json")
    ap.add_argument("--merge", nargs="+", help="merge JSON outputs of earlier runs into one table")
    a = ap.parse_args()
    variants = [v.strip() for v in a.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        ap.error(f"unknown variant(s) {unknown}; choose from {', '.join(VARIANTS)}")
    if a.merge:
        rows = [r for f in a.merge for r in json.loads(Path(f).read_text())["rows"]]
        print(table(rows))
        return 0
    if a.threads:
        torch.set_num_threads(a.threads)
    meta = {"date": time.strftime("%Y-%m-%d"), "machine": platform.processor() or platform.machine(),
            "threads": torch.get_num_threads(), "torch": torch.__version__, "command": " ".join(sys.argv)}
    rows = []
    for s in a.scenes:
        for v in variants:
            r = run_variant(s, v, a.epochs, a.grid, a.seed, a.threads, a.ref_grid, a.eval_every, a.goals)
            rows.append(r)
            print(f"{r['scene']:8s} {v:10s} abs {r['abs_error_scene_units']:.3f}  rel {r['rel_error']:.2%}  "
                  f"(same PDE {r['rel_error_same_pde']:.2%})  train {r['train_time_s']:.0f} s", flush=True)
            if a.json:
                Path(a.json).write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
