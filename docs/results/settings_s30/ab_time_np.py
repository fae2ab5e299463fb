"""A/B: MPPI's rollout ends valued by FieldCostToGo.time_np (new: numpy in, numpy out, the goals
broadcast) or time() (old: a tensor round trip, the goals repeated per rollout), alternating
problem by problem. Usage: ab_time_np.py RUN N."""
import sys
sys.path.insert(0, "/work/main"); sys.path.insert(0, "/work/main/scripts")
import torch, numpy as np
torch.set_num_threads(1)
from ntrl_core.run import Run
from ntrl_core.model.timefield import FieldCostToGo
from bench_planning import problems
run = Run.load(sys.argv[1]); n = int(sys.argv[2])
p = run.planner("mppi")
S, G = problems(run, n, 0)
fast = FieldCostToGo.time_np
# the same values both ways
cost = p.cost
cost.set_goals(torch.as_tensor(G[:2], dtype=torch.float32))
x = np.random.default_rng(0).uniform(-0.4, 0.4, (2, 24, run.robot.dof))
a, b = fast(cost, x), cost.time(torch.as_tensor(x, dtype=torch.float32)).numpy()
assert np.allclose(a, b, rtol=1e-5, atol=1e-6), np.abs(a - b).max()
for s, g in zip(S[:5], G[:5]): p.plan(s, g, 30)
res = {"old": [], "new": []}
for i, (s, g) in enumerate(zip(S, G)):
    for which in (("old", "new") if i % 2 else ("new", "old")):
        FieldCostToGo.time_np = fast if which == "new" else (lambda self, x: None)
        r = p.plan(s, g, 30)
        res[which].append((r.planning_time_s, r.length, r.success))
to = np.array([x[0] for x in res["old"]]); tn = np.array([x[0] for x in res["new"]])
print(sys.argv[1].split("/")[-1], "mppi median ms old %.2f new %.2f, median ratio %.3f, of means %.3f, solved %d/%d, length ratio %.6f" % (
    1e3*np.median(to), 1e3*np.median(tn), np.median(tn / to), tn.mean() / to.mean(), sum(x[2] for x in res["old"]),
    sum(x[2] for x in res["new"]), np.mean([x[1] for x in res["new"]]) / np.mean([x[1] for x in res["old"]])))
