"""A/B: with both heads of a plan marching (A == 2), each head's rollouts valued by T to the
partner head (new) instead of to its own goal (old), alternating problem by problem."""
import sys

from ab_common import alternate
import numpy as np

from ntrl_core.planners import mppi as M
from ntrl_core.run import Run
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


def use(which):
    state["on"] = which == "new"


alternate(run, p, n, use, sys.argv[1].split("/")[-1])
