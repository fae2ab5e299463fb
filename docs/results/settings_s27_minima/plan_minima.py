"""Do the planners notice a field's spurious minima? The same problems (bench_planning.py's draw)
planned on several runs of one scene by the field planners alone (no fallback), against the
fast-marching planner's geodesic: successes, from which end, the raw path (before shortcutting)
and the final one.  python plan_minima.py NAME=RUN [NAME=RUN ...] [--problems N] [--json OUT]"""
import argparse
import json
import sys
import time

sys.path.insert(0, "scripts")
import numpy as np
import torch
from bench_planning import problems, run_planner

from ntrl_core.evaluate import summarise
from ntrl_core.run import Run

torch.set_num_threads(1)
ap = argparse.ArgumentParser()
ap.add_argument("runs", nargs="+")
ap.add_argument("--problems", type=int, default=100)
ap.add_argument("--planners", nargs="+", default=["gradient", "mppi"])
ap.add_argument("--json")
a = ap.parse_args()
named = [r.split("=", 1) for r in a.runs]
first = Run.load(named[0][1])
starts, goals = problems(first, a.problems, 0)
fmm = first.planner("fmm")
ref = run_planner(fmm, starts, goals, 30)
rep = {"date": time.strftime("%Y-%m-%d %H:%M"), "command": " ".join(sys.argv), "problems": a.problems,
       "fmm_solved": sum(r.success for r in ref),
       "runs": {}}
for name, rd in named:
    run = Run.load(rd)
    assert run.scene.name == first.scene.name, "all runs must be of one scene"
    rep["runs"][name] = {}
    for pl in a.planners:
        p = run.planner(pl)
        res = run_planner(p, starts, goals, 30)
        sm = summarise(res)  # solved_from and the time over every problem; the ratios over both solved
        ok = [(r, f) for r, f in zip(res, ref) if r.success and r.planner == pl and f.success]
        raw = [r.info["raw_length"] / f.length for r, f in ok]
        row = {"solved": len(ok), "solved_from": sm.get("solved_from", {}),
               "raw_over_fmm_mean": float(np.mean(raw)), "raw_over_fmm_p95": float(np.percentile(raw, 95)),
               "final_over_fmm_mean": float(np.mean([r.length / f.length for r, f in ok])),
               "raw_vertices_mean": float(np.mean([r.info["raw_vertices"] for r, _ in ok])),
               "median_ms": 1e3 * sm["median_time_s"]}
        rep["runs"][name][pl] = row
        print(name, pl, json.dumps(row), flush=True)
if a.json:
    open(a.json, "w").write(json.dumps(rep, indent=1))
