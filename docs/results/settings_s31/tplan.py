"""tplan.py CODE_DIR RUN PLANNER N OUT.json: per-problem times of one code version."""
import sys, json, time
sys.path.insert(0, sys.argv[1]); sys.path.insert(0, sys.argv[1] + "/scripts")
import torch, numpy as np
torch.set_num_threads(1)
from ntrl_core.run import Run
from bench_planning import problems
run = Run.load(sys.argv[2]); p = run.planner(sys.argv[3]); n = int(sys.argv[4])
S, G = problems(run, n, 0)
for a, b in zip(S[:5], G[:5]): p.plan(a, b, 30)
rows = []
for a, b in zip(S, G):
    r = p.plan(a, b, 30)
    rows.append([r.planning_time_s, r.length if r.success else None, bool(r.success), r.info.get("iterations")])
json.dump(rows, open(sys.argv[5], "w"))
