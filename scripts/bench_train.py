"""Benchmark 3a: training throughput (sample pairs per second) of one NTRL step: input
gradients by double backward (the demo's way, and since docs/RESULTS.md 3g the default on CPU)
vs hand-written forward tangents, eager vs torch.compile (tangents only), width 256 (the demo)
vs 128 (our CPU default).

    python scripts/bench_train.py [--dof 2] [--steps 5] [--device cpu] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from ntrl_core.losses import Batch, LossConfig, ntrl_loss  # noqa: E402
from ntrl_core.model import ModelConfig, TimeField  # noqa: E402


def make_batch(n: int, dof: int, device: str) -> Batch:
    g = torch.Generator().manual_seed(0)
    q = lambda: (torch.rand(n, dof, generator=g) - 0.5).to(device)  # noqa: E731
    nrm = lambda: torch.nn.functional.normalize(torch.randn(n, dof, generator=g), dim=-1).to(device)  # noqa: E731
    s = lambda: torch.rand(n, generator=g).clamp_min(0.05).to(device)  # noqa: E731
    return Batch(q(), q(), s(), s(), nrm(), nrm())


def bench(width: int, grad_path: str, compiled: bool, dof: int, steps: int, batch: int, device: str) -> dict:
    torch.manual_seed(0)
    model = TimeField(dof, ModelConfig(width=width)).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=5e-4)
    b = make_batch(batch, dof, device)
    lo, hi = torch.full((dof,), -0.5, device=device), torch.full((dof,), 0.5, device=device)
    cfg = LossConfig()

    def loss_fn(bb):
        return ntrl_loss(model, bb, cfg, lo, hi, input_grad=grad_path)[0]

    fn = torch.compile(loss_fn) if compiled else loss_fn

    def step():
        loss = fn(b)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    t0 = time.perf_counter()
    step()  # warm-up (and compilation)
    warm = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    dt = (time.perf_counter() - t0) / steps
    return {"width": width, "grad": grad_path, "compiled": compiled, "step_s": dt, "pairs_per_s": batch / dt,
            "warmup_s": warm}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dof", type=int, default=2)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--batch", type=int, default=2000)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--widths", type=int, nargs="+", default=[256, 128])
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--json")
    a = ap.parse_args()
    torch.set_num_threads(torch.get_num_threads())
    rows = []
    for w in a.widths:
        for grad, comp in (("autograd", False), ("tangent", False), ("tangent", True)):
            if comp and a.no_compile:
                continue
            r = bench(w, grad, comp, a.dof, a.steps, a.batch, a.device)
            rows.append(r)
            print(f"width {w:4d}  {grad:8s} {'compiled' if comp else 'eager   '}  {1e3 * r['step_s']:8.1f} ms/step "
                  f"{r['pairs_per_s']:9.0f} pairs/s  (warm-up {r['warmup_s']:.1f} s)", flush=True)
    base = {r["width"]: r["step_s"] for r in rows if r["grad"] == "autograd"}
    ref = rows[0]["step_s"]
    for r in rows:
        r["speedup_vs_same_width_autograd"] = base[r["width"]] / r["step_s"]
        r["speedup_vs_demo"] = ref / r["step_s"]
    meta = {"machine": platform.processor() or platform.machine(), "threads": torch.get_num_threads(),
            "torch": torch.__version__, "device": a.device, "dof": a.dof, "batch": a.batch}
    print(json.dumps(meta))
    if a.json:
        Path(a.json).write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
