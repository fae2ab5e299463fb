"""A/B: goal and head joins decided by clearance samples (old) or, new: MODE "exact", by the exact
segment test; MODE "hybrid", by coarse samples first and the exact test for the segments they
leave undecided (or block only by their spacing). Usage: ab_join.py RUN PLANNER N MODE."""
import math
import sys

from ab_common import alternate
import numpy as np

from ntrl_core.planners import common
from ntrl_core.planners.shortcut import unit_fractions
from ntrl_core.robot import lipschitz_bound
from ntrl_core.run import Run


def exact(robot, x, g, cfg, pairs=None):
    P = len(x)
    x2, g2 = (np.concatenate([x, x[pairs[0]]]), np.concatenate([g, x[pairs[1]]])) if pairs is not None else (x, g)
    ok = robot.segments_free(x2, g2, cfg.connect_margin)
    if math.isfinite(cfg.connect_radius):
        ok &= np.linalg.norm(g2 - x2, axis=-1) <= cfg.connect_radius
    return ok[:P], common.clearance_np(robot, x, cfg.device), None if pairs is None else ok[P:]


def hybrid(robot, x, g, cfg, pairs=None):
    P = len(x)
    if pairs is not None:
        x, g = np.concatenate([x, x[pairs[0]]]), np.concatenate([g, x[pairs[1]]])
    s = unit_fractions(cfg.connect_samples)[:: cfg.connect_stride]
    d = g - x
    cc = common._clearance_along(robot, x, d, s, cfg.device)
    half = lipschitz_bound(robot) * np.linalg.norm(d, axis=-1) / 2
    ok = (cc > (half / (len(s) - 1) + cfg.connect_margin)[:, None]).all(axis=1)
    rest = ~ok & (cc > cfg.connect_margin).all(axis=1)
    if rest.any():
        ok[rest] = robot.segments_free(x[rest], g[rest], cfg.connect_margin)
    if math.isfinite(cfg.connect_radius):
        ok &= np.linalg.norm(d, axis=-1) <= cfg.connect_radius
    return ok[:P], cc[:P, 0], None if pairs is None else ok[P:]


old, new = common.joins_goal, {"exact": exact, "hybrid": hybrid}[sys.argv[4]]
run = Run.load(sys.argv[1])


def use(which):
    common.joins_goal = new if which == "new" else old


alternate(run, run.planner(sys.argv[2]), int(sys.argv[3]), use, f"{sys.argv[1].split('/')[-1]} {sys.argv[2]}")
