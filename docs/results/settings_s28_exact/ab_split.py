"""Throwaway (2026-12-21): shortcut.exact on / off, alternated problem by problem as
scripts/bench_settings.py does, with the wall clock of a plan's three parts (march, shortcut,
validation) summed by wrapping them. python ab_split.py RUN PLANNER N"""
import sys
import time
from pathlib import Path

import numpy as np
import torch

root = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(root))
sys.path.insert(0, str(root / "scripts"))
from bench_planning import problems  # noqa: E402

from ntrl_core.planners import common  # noqa: E402
from ntrl_core.run import Run  # noqa: E402

torch.set_num_threads(1)
acc = {"old": {}, "new": {}}
cur = ["old"]


def wrap(name):
    f = getattr(common, name)

    def g(*a, **k):
        t0 = time.perf_counter()
        r = f(*a, **k)
        acc[cur[0]][name] = acc[cur[0]].get(name, 0.0) + time.perf_counter() - t0
        return r
    setattr(common, name, g)


for name in ("march", "shortcut_path", "validate_path"):
    wrap(name)
run = Run.load(sys.argv[1])
n = int(sys.argv[3])
planners = {w: run.planner(sys.argv[2]) for w in ("old", "new")}
planners["old"].cfg.shortcut.exact = False
S, G = problems(run, n, 0)
res = {"old": [], "new": []}
for i, (a, b) in enumerate(zip(S, G)):
    for w in (("old", "new") if i % 2 == 0 else ("new", "old")):
        cur[0] = w
        r = planners[w].plan(a, b, 30)
        res[w].append((r.planning_time_s, r.length, r.success))
for w in ("old", "new"):
    t = np.array([x[0] for x in res[w]])
    parts = ", ".join(f"{k} {1e3 * v / n:.2f}" for k, v in acc[w].items())
    print(f"{Path(sys.argv[1]).name} {sys.argv[2]} {w}: median {1e3 * np.median(t):.2f} ms, "
          f"mean {1e3 * t.mean():.2f}; mean ms per plan: {parts}; solved {sum(x[2] for x in res[w])}")
to, tn = (np.array([x[0] for x in res[w]]) for w in ("old", "new"))
lo, ln = (np.mean([x[1] for x in res[w]]) for w in ("old", "new"))
print(f"  median ratio new / old {np.median(tn / to):.3f}, of means {tn.mean() / to.mean():.3f}, length ratio {ln / lo:.4f}")
