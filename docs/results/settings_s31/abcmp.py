import json, sys, glob, numpy as np
pl = sys.argv[1]
for run in sys.argv[2:]:
    o = [json.load(open(f)) for f in sorted(glob.glob(f"/tmp/s31/ab/{run}_{pl}_old_*.json"))]
    n = [json.load(open(f)) for f in sorted(glob.glob(f"/tmp/s31/ab/{run}_{pl}_new_*.json"))]
    to = np.array([[r[0] for r in x] for x in o]); tn = np.array([[r[0] for r in x] for x in n])
    med = lambda t: 1e3 * np.median(t, axis=1)
    print(run, pl, "old med", np.round(med(to), 2), "new med", np.round(med(tn), 2),
          "ratio of medians %.3f" % (np.median(med(tn) / med(to))),
          "per-problem median ratio %.3f" % np.median(tn.min(0) / to.min(0)),
          "solved", sum(r[2] for r in o[0]), sum(r[2] for r in n[0]),
          "len ratio %.4f" % (np.mean([r[1] for r in n[0] if r[1]]) / np.mean([r[1] for r in o[0] if r[1]])),
          "iters %.2f %.2f" % (np.mean([r[3] for r in o[0]]), np.mean([r[3] for r in n[0]])))
