"""A/B of numpy_field's torch products: _TORCH_MIN_ROWS 16 (new) vs never (old: numpy's products,
split by blocks as in 2n), alternated problem by problem in one process, torch on one thread,
as bench_settings.py does.  python ab_torchmm.py RUN PLANNER N [OUT.json]"""
import json, statistics, sys, time
sys.path.insert(0, "scripts")
import numpy as np, torch
from bench_planning import problems
from ntrl_core.model import numpy_field
from ntrl_core.run import Run
torch.set_num_threads(1)
run = Run.load(sys.argv[1]); planner = sys.argv[2]; n = int(sys.argv[3])
starts, goals = problems(run, n, 0)
p = run.planner(planner)
settings = {"old": 10**9, "new": 16}
for s, g in zip(starts[:3], goals[:3]):
    for v in settings.values():
        numpy_field._TORCH_MIN_ROWS = v; p.plan(s, g, 30)
times = {"old": [], "new": []}; lengths = {"old": [], "new": []}; ok = {"old": 0, "new": 0}
for i, (s, g) in enumerate(zip(starts, goals)):
    for k in (("old", "new") if i % 2 == 0 else ("new", "old")):
        numpy_field._TORCH_MIN_ROWS = settings[k]
        r = p.plan(s, g, 30)
        times[k].append(r.planning_time_s); ok[k] += bool(r.success and r.planner == planner)
        lengths[k].append(r.length if r.success else np.nan)
ratio = np.array(times["new"]) / np.array(times["old"])
rep = {"scene": run.scene.name, "planner": planner, "problems": n, "date": time.strftime("%Y-%m-%d %H:%M"),
       "median_ms_old": 1e3 * statistics.median(times["old"]), "median_ms_new": 1e3 * statistics.median(times["new"]),
       "median_ratio_new_old": float(np.median(ratio)), "mean_ratio_new_old": float(np.mean(times["new"]) / np.mean(times["old"])),
       "solved_old": ok["old"], "solved_new": ok["new"],
       "length_ratio_new_old": float(np.nanmean(lengths["new"]) / np.nanmean(lengths["old"]))}
print(json.dumps(rep))
if len(sys.argv) > 4: open(sys.argv[4], "w").write(json.dumps(rep, indent=1))
