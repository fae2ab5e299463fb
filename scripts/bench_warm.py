"""Benchmark: retraining after the scene changed, from random weights (cold) or from the old
field's weights (warm, what `ntrl train --init` and the trainer node's warm_start do).

The old run's scene has one box moved; both trainings then run the same epochs on the same
samples of the new scene, and the error of T against fast marching on the new scene is logged
every --eval-every epochs (3 fixed goals, grid^dim cells).

    python scripts/bench_warm.py pretrained/c3d_0 --box 1 --move 0.3 0 0 --epochs 50 --json out.json
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from ntrl_core.config import RunConfig  # noqa: E402
from ntrl_core.evaluate import default_eval_goals, fmm_error  # noqa: E402
from ntrl_core.robot import PointRobot  # noqa: E402
from ntrl_core.run import Run  # noqa: E402
from ntrl_core.samples import make_samples  # noqa: E402
from ntrl_core.scene.io import load_scene  # noqa: E402
from ntrl_core.speed import SpeedField  # noqa: E402
from ntrl_core.train import train  # noqa: E402


def moved_scene(run: Run, box: int, delta: list[float], out: Path) -> Path:
    """The run's scene YAML with box ``box`` moved by ``delta`` (scene units), written to out/."""
    src = run.path / json.loads((run.path / "run.json").read_text())["scene"]
    d = yaml.safe_load(src.read_text())
    boxes = d.get("boxes") or []
    if not 0 <= box < len(boxes):
        raise SystemExit(f"the scene has {len(boxes)} boxes; --box {box} does not exist")
    boxes[box]["center"] = [c + m for c, m in zip(boxes[box]["center"], delta)]
    d["name"] = f"{d.get('name', 'scene')}_moved"
    path = out / "moved.yaml"
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("--box", type=int, default=1)
    ap.add_argument("--move", type=float, nargs="+", default=[0.3, 0.0, 0.0])
    ap.add_argument("--epochs", type=int, default=50)
    ap.add_argument("--eval-every", type=int, default=10)
    ap.add_argument("--grid", type=int, default=32)
    ap.add_argument("--lr", type=float, default=None, help="both trainings' learning rate (default: the run's)")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json")
    a = ap.parse_args()
    old = Run.load(a.run)
    if len(a.move) != old.robot.dof:
        raise SystemExit(f"--move needs {old.robot.dof} numbers")
    with tempfile.TemporaryDirectory() as tmp:
        scene = load_scene(moved_scene(old, a.box, a.move, Path(tmp)))
    robot = PointRobot(scene)
    cfg = RunConfig.from_dict(old.config.to_dict())
    cfg.train.epochs, cfg.train.eval_every, cfg.train.time_budget_s = a.epochs, a.eval_every, None
    cfg.train.target_rel_error = None
    cfg.train.threads = a.threads
    if a.lr:
        cfg.train.lr = a.lr
    speed = SpeedField(robot, cfg.speed, scene.kind)
    samples = make_samples(robot, speed, cfg.samples)
    goals = default_eval_goals(robot)

    def evaluator(m):
        return fmm_error(m, robot, speed, goals, a.grid)

    before = fmm_error(old.model, robot, speed, goals, a.grid)  # the old field on the new scene
    report = {"meta": {"date": time.strftime("%Y-%m-%d"), "machine": platform.processor() or platform.machine(),
                       "threads": a.threads or torch.get_num_threads(), "torch": torch.__version__,
                       "command": " ".join(sys.argv)},
              "old_field_on_new_scene": before["rel_error"], "curves": {}}
    print(f"old field on the moved scene: rel error {before['rel_error']:.2%}", flush=True)
    for name in ("cold", "warm"):
        init = Run.load(a.run).model if name == "warm" else None
        t0 = time.perf_counter()
        _, records = train(robot, samples, cfg, evaluator=evaluator, progress=False, model=init, speed=speed)
        curve = [{"epoch": r["epoch"], "time_s": r["time_s"], "rel_error": r["rel_error"]}
                 for r in records if "rel_error" in r]
        report["curves"][name] = curve
        print(name, " ".join(f"{c['epoch']}:{c['rel_error']:.2%}" for c in curve),
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
        if a.json:
            Path(a.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
