"""Benchmark: planning latency at each torch thread count, on a quiet machine or beside training.

The planner node often shares its machine with the trainer (launch/ntrl.launch.py starts both).
torch's intra-op threads meet at a barrier after every op, so when another process keeps the
cores busy one descheduled thread stalls every op of a plan. This plans the same problems at
each ``--threads`` value, taking turns problem by problem (drift hits all alike), optionally
with an ``ntrl train`` run in a second process for the whole measurement (``--busy SCENE``).

    python scripts/bench_threads.py RUN [RUN ...] [--threads 1 2] [--planners gradient mppi]
        [--busy config/scenes/c3d_0.yaml] [--problems 60] [--json out.json]

Problems as scripts/bench_planning.py (seeded free pairs at least 0.2 unit apart), one at a time.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))
from bench_planning import problems  # noqa: E402

from ntrl_core.run import Run  # noqa: E402


def start_training(scene: str, out: Path, wait_s: float = 300.0) -> subprocess.Popen:
    """``ntrl train SCENE`` in a child process; returns once its first epoch is logged."""
    cmd = [sys.executable, "-m", "ntrl_core.cli", "train", scene, "--out", str(out), "--epochs", "100000",
           "--quiet"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    log = out / "log.jsonl"
    t0 = time.monotonic()
    while not (log.exists() and log.stat().st_size > 0):
        if proc.poll() is not None:
            raise SystemExit(f"the background training exited early: {proc.stderr.read().decode()[-500:]}")
        if time.monotonic() - t0 > wait_s:
            proc.kill()
            raise SystemExit(f"the background training logged no epoch in {wait_s:.0f} s")
        time.sleep(0.5)
    return proc


def measure(run: Run, planner: str, threads: list[int], n: int, seed: int, time_limit: float) -> dict:
    """Per-problem latency of one planner at each thread count, in turns."""
    S, G = problems(run, n, seed)
    pl = run.planner(planner)
    for a, b in zip(S[:3], G[:3]):  # warm-up at every count
        for t in threads:
            torch.set_num_threads(t)
            pl.plan(a, b, time_limit)
    lat: dict[int, list[float]] = {t: [] for t in threads}
    ok: dict[int, int] = {t: 0 for t in threads}
    for i, (a, b) in enumerate(zip(S, G)):
        k = i % len(threads)
        for t in threads[k:] + threads[:k]:
            torch.set_num_threads(t)
            t0 = time.perf_counter()
            r = pl.plan(a, b, time_limit)
            lat[t].append(time.perf_counter() - t0)
            ok[t] += bool(r.success)
    out = {}
    for t in threads:
        v = np.asarray(lat[t])
        out[str(t)] = {"median_ms": 1e3 * float(np.median(v)), "mean_ms": 1e3 * float(v.mean()),
                       "p90_ms": 1e3 * float(np.percentile(v, 90)), "max_ms": 1e3 * float(v.max()),
                       "success_rate": ok[t] / len(v)}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, os.cpu_count() or 1])
    ap.add_argument("--planners", nargs="+", default=["gradient", "mppi"])
    ap.add_argument("--problems", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-limit", type=float, default=30.0)
    ap.add_argument("--busy", metavar="SCENE", help="train on this scene in a second process meanwhile")
    ap.add_argument("--json")
    a = ap.parse_args()
    threads = sorted(set(a.threads))
    report = {"meta": {"date": time.strftime("%Y-%m-%d %H:%M"), "machine": platform.processor() or platform.machine(),
                       "cpus": os.cpu_count(), "torch": torch.__version__, "busy": a.busy,
                       "command": " ".join(sys.argv)}, "scenes": {}}
    with tempfile.TemporaryDirectory() as tmp:
        proc = start_training(a.busy, Path(tmp) / "busy") if a.busy else None
        try:
            for rd in a.runs:
                run = Run.load(rd)
                rep = report["scenes"].setdefault(run.scene.name, {})
                for name in a.planners:
                    rep[name] = measure(run, name, threads, a.problems, a.seed, a.time_limit)
                    cells = "  ".join(f"{t} thr: median {s['median_ms']:6.2f} mean {s['mean_ms']:7.2f} "
                                      f"p90 {s['p90_ms']:7.2f} ms SR {s['success_rate']:.0%}"
                                      for t, s in rep[name].items())
                    print(f"{run.scene.name:10s} {name:9s} {cells}", flush=True)
        finally:
            if proc is not None:
                proc.kill()
                proc.wait()
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
