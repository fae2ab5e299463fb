"""A/B: with both heads of a plan marching (A == 2), each head's rollouts valued by T to the
partner head (new) instead of to its own goal (old), alternating problem by problem."""
import sys
sys.path.insert(0, "/work/main"); sys.path.insert(0, "/work/main/scripts")
import torch, numpy as np
torch.set_num_threads(1)
from ntrl_core.run import Run
from ntrl_core.planners import mppi as M
from bench_planning import problems
run = Run.load(sys.argv[1]); p = run.planner("mppi"); n = int(sys.argv[2])
nf = p.cost._np
orig_time_np = type(p.cost).time_np
state = {"on": False, "heads": None}
def time_np(self, x, mask=None):
    if not state["on"] or x.shape[0] != 2:
        return orig_time_np(self, x)
    P, K, d = x.shape
    h = state["heads"][::-1]  # each head's partner
    pts = np.concatenate([x.reshape(P * K, d), h]).astype(np.float32)
    f = nf.embed(pts)
    t = nf.time_to_goals(pts[:-2], h.astype(np.float32), f[:-2], f[-2:], K)
    t = np.maximum(t, np.linalg.norm(x - h[:, None], axis=-1).reshape(-1))
    return t.reshape(P, K)
type(p.cost).time_np = time_np
orig_step = M.MPPIPlanner._step
def step(self, xn, gn, st, fr):
    state["heads"] = xn
    return orig_step(self, xn, gn, st, fr)
M.MPPIPlanner._step = step
S, G = problems(run, n, 0)
for s, g in zip(S[:5], G[:5]): p.plan(s, g, 30)
res = {"old": [], "new": []}
for i, (s, g) in enumerate(zip(S, G)):
    for which in (("old", "new") if i % 2 else ("new", "old")):
        state["on"] = which == "new"
        r = p.plan(s, g, 30)
        res[which].append((r.planning_time_s, r.length, r.success, r.info["iterations"]))
to = np.array([x[0] for x in res["old"]]); tn = np.array([x[0] for x in res["new"]])
print(sys.argv[1].split("/")[-1], "median ms old %.2f new %.2f, median ratio %.3f, of means %.3f, solved %d/%d, length ratio %.5f, iters %.2f -> %.2f" % (
    1e3*np.median(to), 1e3*np.median(tn), np.median(tn / to), tn.mean() / to.mean(), sum(x[2] for x in res["old"]),
    sum(x[2] for x in res["new"]), np.mean([x[1] for x in res["new"] if x[1]]) / np.mean([x[1] for x in res["old"] if x[1]]),
    np.mean([x[3] for x in res["old"]]), np.mean([x[3] for x in res["new"]])))
