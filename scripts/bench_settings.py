"""Benchmark: two settings of one learned planner, alternated problem by problem in one process.

The machine's speed drifts by 2x between sessions and with load, so a planner change is judged
by the ratio of its time to the old setting's on the same problems, interleaved (old, new on
even problems; new, old on odd ones), not by lone times.

    python scripts/bench_settings.py pretrained/indoor_0 --planner mppi --new horizon=3 \
        [--old horizon=1] [--problems 300] [--json out.json]

``--new`` / ``--old`` set fields of the planner's config (dotted for nested ones:
``shortcut.random_passes=2``, ``march.connect_samples=17``); unset fields keep the defaults.
Problems are bench_planning.py's. Torch runs on one thread, as the planner node runs it.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_planning import problems  # noqa: E402

from ntrl_core.run import Run  # noqa: E402


def apply_settings(cfg, settings: list[str]) -> None:
    """Set ``key=value`` fields (dotted paths into nested dataclasses) on cfg, in place, each
    parsed as the type of the field's current value."""
    for kv in settings:
        key, sep, raw = kv.partition("=")
        if not sep:
            raise SystemExit(f"setting {kv!r} is not key=value")
        *path, last = key.split(".")
        obj = cfg
        for p in path:
            obj = getattr(obj, p, None)
            if obj is None or not dataclasses.is_dataclass(obj):
                raise SystemExit(f"setting {kv!r}: {p!r} is not a nested config")
        if not hasattr(obj, last):
            raise SystemExit(f"setting {kv!r}: {type(obj).__name__} has no field {last!r}")
        cur = getattr(obj, last)
        try:
            if raw.lower() == "none":  # e.g. shortcut=none: no shortcutting
                val = None
            elif dataclasses.is_dataclass(cur) or cur is None:
                raise ValueError
            elif isinstance(cur, bool):
                val = raw.lower() in ("1", "true", "yes")
            else:
                val = type(cur)(raw)
        except ValueError:
            raise SystemExit(f"setting {kv!r}: {raw!r} is not a {type(cur).__name__}") from None
        setattr(obj, last, val)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("--planner", default="mppi", choices=["mppi", "gradient"])
    ap.add_argument("--new", nargs="+", required=True, metavar="KEY=VALUE")
    ap.add_argument("--old", nargs="*", default=[], metavar="KEY=VALUE")
    ap.add_argument("--problems", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-limit", type=float, default=30.0)
    ap.add_argument("--json")
    a = ap.parse_args()
    torch.set_num_threads(1)
    run = Run.load(a.run)
    starts, goals = problems(run, a.problems, a.seed)
    planners = [run.planner(a.planner), run.planner(a.planner)]
    apply_settings(planners[0].cfg, a.old)
    apply_settings(planners[1].cfg, a.new)
    for p in planners:  # warm up (first calls build caches)
        for s, g in zip(starts[:3], goals[:3]):
            p.plan(s, g, a.time_limit)
    times: list[list[float]] = [[], []]
    lengths: list[list[float]] = [[], []]
    iters: list[list[float]] = [[], []]
    solved = [0, 0]
    t0 = time.perf_counter()
    for i, (s, g) in enumerate(zip(starts, goals)):
        for j in ((0, 1) if i % 2 == 0 else (1, 0)):
            r = planners[j].plan(s, g, a.time_limit)
            times[j].append(r.planning_time_s)
            ok = bool(r.success and r.planner == a.planner)
            solved[j] += ok
            lengths[j].append(r.length if ok else float("nan"))
            iters[j].append(float(r.info.get("iterations", float("nan"))))
    ratio = np.array(times[1]) / np.array(times[0])
    both = [k for k in range(len(starts)) if np.isfinite(lengths[0][k]) and np.isfinite(lengths[1][k])]
    rep = {
        "meta": {"date": time.strftime("%Y-%m-%d %H:%M"), "machine": platform.processor() or platform.machine(),
                 "torch": torch.__version__, "command": " ".join(sys.argv), "wall_s": time.perf_counter() - t0},
        "scene": run.scene.name, "planner": a.planner, "old": a.old, "new": a.new, "problems": len(starts),
        "median_ms_old": 1e3 * statistics.median(times[0]), "median_ms_new": 1e3 * statistics.median(times[1]),
        "median_ratio_new_old": float(np.median(ratio)),
        "mean_ratio_new_old": float(np.mean(times[1]) / np.mean(times[0])),
        "solved_old": solved[0], "solved_new": solved[1],
        "median_iterations_old": float(np.nanmedian(iters[0])), "median_iterations_new": float(np.nanmedian(iters[1])),
        "length_ratio_new_old": (float(np.mean([lengths[1][k] for k in both]) / np.mean([lengths[0][k] for k in both]))
                                 if both else None),
    }
    print(f"{rep['scene']:10s} {a.planner} new {' '.join(a.new)} vs old {' '.join(a.old) or 'defaults'}: "
          f"median {rep['median_ms_old']:.2f} -> {rep['median_ms_new']:.2f} ms, "
          f"ratio {rep['median_ratio_new_old']:.3f} "
          f"(means {rep['mean_ratio_new_old']:.3f}), solved {solved[0]} -> {solved[1]} / {len(starts)}, "
          f"iterations {rep['median_iterations_old']:.0f} -> {rep['median_iterations_new']:.0f}, "
          f"length x{rep['length_ratio_new_old']:.4f}", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(rep, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
