"""A/B: validate_path among boxes by each segment's exact least clearance (new) vs sphere
tracing (old), alternating problem by problem (Scene.exact_segment_clearance patched to False
for old). Usage: ab_validate.py RUN PLANNER N. Runs against commit 64b2701 only: the change was
reverted (docs/RESULTS.md 2r), so Scene.exact_segment_clearance no longer exists."""
import sys
sys.path.insert(0, "/work/main"); sys.path.insert(0, "/work/main/scripts")
import torch, numpy as np
torch.set_num_threads(1)
from ntrl_core.run import Run
from ntrl_core.scene.base import Scene
from bench_planning import problems
run = Run.load(sys.argv[1]); n = int(sys.argv[3])
p = run.planner(sys.argv[2])
S, G = problems(run, n, 0)
closed = Scene.exact_segment_clearance
for a, b in zip(S[:5], G[:5]): p.plan(a, b, 30)
res = {"old": [], "new": []}
for i, (a, b) in enumerate(zip(S, G)):
    for which in (("old", "new") if i % 2 else ("new", "old")):
        Scene.exact_segment_clearance = closed if which == "new" else property(lambda self: False)
        r = p.plan(a, b, 30)
        res[which].append((r.planning_time_s, r.length, r.success))
to = np.array([x[0] for x in res["old"]]); tn = np.array([x[0] for x in res["new"]])
print(sys.argv[1].split("/")[-1], sys.argv[2], "median ms old %.2f new %.2f, median ratio %.3f, of means %.3f, solved %d/%d, length ratio %.6f" % (
    1e3*np.median(to), 1e3*np.median(tn), np.median(tn / to), tn.mean() / to.mean(), sum(x[2] for x in res["old"]), sum(x[2] for x in res["new"]),
    np.mean([x[1] for x in res["new"]]) / np.mean([x[1] for x in res["old"]])))
