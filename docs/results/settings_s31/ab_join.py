"""A/B: goal and head joins decided by the exact segment test (new) or clearance samples (old),
alternating problem by problem. Usage: ab_join.py RUN PLANNER N."""
import sys, math
sys.path.insert(0, "/work/main"); sys.path.insert(0, "/work/main/scripts")
import torch, numpy as np
torch.set_num_threads(1)
from ntrl_core.run import Run
from ntrl_core.planners import common
from bench_planning import problems
old = common.joins_goal
def exact(robot, x, g, cfg, pairs=None):
    P = len(x)
    if pairs is not None:
        a, b = pairs
        x2, g2 = np.concatenate([x, x[a]]), np.concatenate([g, x[b]])
    else:
        x2, g2 = x, g
    ok = robot.segments_free(x2, g2, cfg.connect_margin)
    if math.isfinite(cfg.connect_radius):
        ok &= np.linalg.norm(g2 - x2, axis=-1) <= cfg.connect_radius
    c = common.clearance_np(robot, x, cfg.device)
    return ok[:P], c, None if pairs is None else ok[P:]
run = Run.load(sys.argv[1]); p = run.planner(sys.argv[2]); n = int(sys.argv[3])
S, G = problems(run, n, 0)
for s, g in zip(S[:5], G[:5]): p.plan(s, g, 30)
res = {"old": [], "new": []}
for i, (s, g) in enumerate(zip(S, G)):
    for which in (("old", "new") if i % 2 else ("new", "old")):
        common.joins_goal = exact if which == "new" else old
        r = p.plan(s, g, 30)
        res[which].append((r.planning_time_s, r.length, r.success, r.info["iterations"]))
to = np.array([x[0] for x in res["old"]]); tn = np.array([x[0] for x in res["new"]])
print(sys.argv[1].split("/")[-1], sys.argv[2], "median ms old %.2f new %.2f, median ratio %.3f, of means %.3f, solved %d/%d, length ratio %.5f, iters %.2f -> %.2f" % (
    1e3*np.median(to), 1e3*np.median(tn), np.median(tn / to), tn.mean() / to.mean(), sum(x[2] for x in res["old"]),
    sum(x[2] for x in res["new"]), np.mean([x[1] for x in res["new"]]) / np.mean([x[1] for x in res["old"]]),
    np.mean([x[3] for x in res["old"]]), np.mean([x[3] for x in res["new"]])))
