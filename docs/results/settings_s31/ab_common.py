"""The alternation the A/B scripts here share: bench_planning's problems, old and new taking turns
problem by problem in one process (old first on odd problems), one summary line."""
import sys

sys.path.insert(0, "/work/main"); sys.path.insert(0, "/work/main/scripts")
import numpy as np  # noqa: E402
import torch  # noqa: E402

from bench_planning import problems  # noqa: E402

torch.set_num_threads(1)


def alternate(run, planner, n: int, use, label: str) -> None:
    """use(which) switches to "old" or "new" before each plan; prints the summary."""
    S, G = problems(run, n, 0)
    for s, g in zip(S[:5], G[:5]):
        planner.plan(s, g, 30)
    res = {"old": [], "new": []}
    for i, (s, g) in enumerate(zip(S, G)):
        for which in (("old", "new") if i % 2 else ("new", "old")):
            use(which)
            r = planner.plan(s, g, 30)
            res[which].append((r.planning_time_s, r.length, r.success, r.info["iterations"]))
    to, tn = (np.array([x[0] for x in res[k]]) for k in ("old", "new"))
    length = {k: np.mean([x[1] for x in res[k] if x[2]]) for k in res}
    print(label, "median ms old %.2f new %.2f, median ratio %.3f, of means %.3f, solved %d/%d, length ratio %.5f, "
          "iters %.2f -> %.2f" % (1e3 * np.median(to), 1e3 * np.median(tn), np.median(tn / to), tn.mean() / to.mean(),
                                  sum(x[2] for x in res["old"]), sum(x[2] for x in res["new"]),
                                  length["new"] / length["old"], np.mean([x[3] for x in res["old"]]),
                                  np.mean([x[3] for x in res["new"]])))
