"""Benchmark 2: planning on cluttered 3D and indoor scenes: success rate, planning time, path
length for the learned planners (MPPI, gradient, fallback), NTFields / P-NTFields runs when
given, RRTConnect, PRM and fast marching, on the same problems and the same exact validity check.

    python scripts/bench_planning.py RUN [RUN ...] [--problems 100] [--ntf NTF_RUN ...] --json out.json

Each RUN is a trained run directory (`ntrl train`). Problems: seeded pairs of free points
(clearance > 0.01 unit) at least 0.2 unit apart. Times are per problem, one problem at a time
(what a service sees), plus MPPI batched over all problems (amortised per problem).

With --repeats N every planner plans every problem N times, in N interleaved passes (each pass
runs all planners, each built afresh): success and lengths come from the first pass; beside its
median time the report gives each pass's median and success rate and the median over problems
of each problem's fastest pass. A shared 2-core host has phases: the same planners ran 2-3x
slower on one day than on another (docs/RESULTS.md 2t, 2u); the fastest of N passes is the
planner's own cost, the pass medians show the host's spread. Our planners seed themselves, so every pass
repeats the first one's work; OMPL's RNG is seeded once per process, so its passes grow new
trees and its fastest pass is the best of N random runs (which favours it).
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from ntrl_core.evaluate import summarise  # noqa: E402
from ntrl_core.run import Run, make_planner  # noqa: E402


def problems(run: Run, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    s, g = [], []
    while len(s) < n:
        a = run.scene.sample_free(4 * n, rng, margin=0.01)
        b = run.scene.sample_free(4 * n, rng, margin=0.01)
        keep = np.linalg.norm(a - b, axis=1) > 0.2
        s.extend(a[keep])
        g.extend(b[keep])
    return np.array(s[:n]), np.array(g[:n])


def make_bench_planner(run: Run, name: str, fmm_grid: int | None, floor: float = 1.0):
    if name == "fmm" and fmm_grid:
        from ntrl_core.planners.fmm_planner import FMMPlanner

        return FMMPlanner(run.robot, run.speed, n=fmm_grid)
    return run.planner(name, floor=floor)


def run_planner(planner, starts, goals, time_limit):
    return [planner.plan(a, b, time_limit) for a, b in zip(starts, goals)]


def repeat_summary(passes: list[list[float]]) -> dict:
    """passes: N passes' per-problem times (N, P) -> each pass's median and the median over
    problems of each problem's fastest pass (seconds)."""
    if not passes or len({len(t) for t in passes}) != 1:
        raise ValueError("passes must be one or more lists of per-problem times, all as long")
    fastest = np.min(np.asarray(passes, dtype=float), axis=0)
    return {"repeats": len(passes), "pass_median_time_s": [statistics.median(t) for t in passes],
            "median_min_time_s": float(np.median(fastest))}


def table(reports: list[dict]) -> str:
    """Markdown table of one or more JSON reports of this script."""
    rows = ["| scene | planner | success | median ms | fastest of N, median ms | mean length | length / FMM "
            "| length / RRTC | solved by |",
            "|---|---|---:|---:|---:|---:|---:|---:|---|"]
    for rep in reports:
        for scene, planners in rep["scenes"].items():
            for name, s in planners.items():
                ms = 1e3 * s.get("amortised_time_s", s["median_time_s"])
                fast = f"{1e3 * s['median_min_time_s']:.1f} (N={s['repeats']})" if "repeats" in s else "-"
                lf, lr = (f"{v:.3f}" if v else "-" for v in (s.get("length_vs_fmm_median"),
                                                              s.get("length_vs_rrtconnect_mean")))
                by = ", ".join(f"{k} {v}" for k, v in s.get("solved_by", {}).items())
                rows.append(f"| {scene} | {name} | {s['success_rate']:.0%} | {ms:.1f} | {fast} | "
                            f"{s['mean_length']:.3f} | {lf} | {lr} | {by} |")
    return "\n".join(rows)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="*")
    ap.add_argument("--merge", nargs="+", help="print one markdown table from earlier JSON reports")
    ap.add_argument("--ntf", nargs="*", default=[], help="NTF runs, one per RUN, same order (optional)")
    ap.add_argument("--pntf", nargs="*", default=[], help="P-NTF runs, one per RUN, same order (optional)")
    ap.add_argument("--problems", type=int, default=100)
    ap.add_argument("--planners", nargs="+", default=["mppi", "gradient", "fallback", "rrtconnect", "prm", "fmm"])
    ap.add_argument("--time-limit", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fmm-grid", type=int, default=None, help="fast-marching grid (default 256 in 2D, 96 in 3D)")
    ap.add_argument("--compile", action="store_true", help="torch.compile the field's embedding first "
                    "(Run.compile_inference; compile time reported, not counted in planning times)")
    ap.add_argument("--floor", type=float, default=1.0, help="the learned planners descend max(T, floor * "
                    "|x - goal|) (Run.cost_to_go); 0: the field as learned")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch threads (default: torch's own; the planner node runs 1)")
    ap.add_argument("--repeats", type=int, default=1,
                    help="interleaved passes over the problems; >1 also reports each problem's fastest pass")
    ap.add_argument("--json")
    a = ap.parse_args()
    if a.repeats < 1 or a.problems < 1:
        ap.error("--repeats and --problems must be at least 1")
    if a.threads is not None:
        if a.threads < 1:
            ap.error("--threads must be at least 1")
        torch.set_num_threads(a.threads)
    if a.merge:
        print(table([json.loads(Path(f).read_text()) for f in a.merge]))
        return 0
    report = {"meta": {"date": time.strftime("%Y-%m-%d"), "machine": platform.processor() or platform.machine(),
                       "threads": torch.get_num_threads(), "torch": torch.__version__, "floor": a.floor,
                       "command": " ".join(sys.argv)}, "scenes": {}}
    for i, rd in enumerate(a.runs):
        run = Run.load(rd)
        # two runs of one scene (say, an old and a new field) must not overwrite each other's report
        key, n = run.scene.name, 1
        # the run's folder names it, with its parent where the folder is named for the scene
        label = Path(rd).name if Path(rd).name != run.scene.name else "/".join(Path(rd).parts[-2:])
        while key in report["scenes"]:
            n += 1
            key = f"{run.scene.name} ({label})" if n == 2 else f"{run.scene.name} ({label}, {n})"
        report["meta"].setdefault("runs", {})[key] = str(rd)
        starts, goals = problems(run, a.problems, a.seed)
        scene_rep = {}
        if a.compile:
            report["meta"].setdefault("compile_s", {})[key] = run.compile_inference()
        extra = {}
        if i < len(a.ntf):
            extra["ntf"] = Run.load(a.ntf[i])
        if i < len(a.pntf):
            extra["pntf"] = Run.load(a.pntf[i])
        results, times, rates = {}, {}, {}
        for rep in range(a.repeats):
            jobs = [(p, make_bench_planner(run, p, a.fmm_grid, a.floor)) for p in a.planners]
            jobs += [(k, make_planner("mppi", r.robot, r.speed, r.cost_to_go(a.floor))) for k, r in extra.items()]
            for name, planner in jobs:
                t0 = time.perf_counter()
                res = run_planner(planner, starts, goals, a.time_limit)
                times.setdefault(name, []).append([r.planning_time_s for r in res])
                rates.setdefault(name, []).append(sum(r.success for r in res) / len(res))
                sm = summarise(res)
                line = (f"{key:10s} {name:10s} SR {sm['success_rate']:6.1%}"
                        f"  median {1e3 * sm['median_time_s']:8.2f} ms")
                if rep == 0:
                    results[name] = res
                    sm["wall_s"] = time.perf_counter() - t0
                    scene_rep[name] = sm
                    line += f"  mean length {sm['mean_length'] * run.scene.scale:7.3f}  solved by {sm['solved_by']}"
                print(line if a.repeats == 1 else f"{line}  (pass {rep + 1} of {a.repeats})", flush=True)
        if a.repeats > 1:
            for name, t in times.items():
                scene_rep[name].update(repeat_summary(t), pass_success_rate=rates[name])
        if "mppi" in a.planners:
            planner = run.planner("mppi", floor=a.floor)
            t0 = time.perf_counter()
            res = planner.plan_batch(starts, goals, a.time_limit)
            dt = time.perf_counter() - t0
            scene_rep["mppi_batched"] = {**summarise(res), "amortised_time_s": dt / len(starts)}
            print(f"{key:10s} mppi x{len(starts)} batched: {1e3 * dt / len(starts):.2f} ms per problem, "
                  f"SR {summarise(res)['success_rate']:.1%}", flush=True)
        # path length against the fast-marching geodesic and RRTConnect, problem by problem
        if "fmm" in results:
            for name, res in results.items():
                ratios = [r.length / f.length for r, f in zip(res, results["fmm"]) if r.success and f.success]
                if ratios:
                    scene_rep[name]["length_vs_fmm_median"] = statistics.median(ratios)
                    scene_rep[name]["length_vs_fmm_mean"] = statistics.fmean(ratios)
        if "rrtconnect" in results:
            for name, res in results.items():
                ratios = [r.length / f.length for r, f in zip(res, results["rrtconnect"]) if r.success and f.success]
                if ratios:
                    scene_rep[name]["length_vs_rrtconnect_mean"] = statistics.fmean(ratios)
        for k in scene_rep:
            scene_rep[k]["mean_length"] = scene_rep[k]["mean_length"] * run.scene.scale
        report["scenes"][key] = scene_rep
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
