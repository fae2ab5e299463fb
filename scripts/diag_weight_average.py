"""Diagnostic: score other averages of a run's trained weights against fast marching.

A run trained with `train: {snapshots: N}` keeps its trained weights of the last N epochs under
RUN/snapshots/. This scores, with the evaluation training uses (`fmm_error`: the field on a grid
against fast marching on a finer one, over default_eval_goals), the last snapshot itself,
uniform means of the last n snapshots (--tails) and moving averages with each decay d
(--decays), run over all N snapshots from the first (no warm-up: with N = 100 the first one
weighs d^99 in the end, negligible for d <= 0.95). One run of training thus answers which
average its field would best have been saved as (docs/RESULTS.md 3z).

    python scripts/diag_weight_average.py RUN [RUN ...] --json OUT.json
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from dataclasses import asdict
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from ntrl_core.evaluate import default_eval_goals, fmm_error  # noqa: E402
from ntrl_core.run import Run  # noqa: E402
from ntrl_core.samples import geometry_fingerprint  # noqa: E402

State = dict[str, torch.Tensor]


def tail_mean(states: list[State], n: int) -> State:
    """The uniform mean of the last n states (integer buffers: the last state's)."""
    last = states[-n:]
    return {k: torch.stack([s[k] for s in last]).mean(0) if v.is_floating_point() else v
            for k, v in last[-1].items()}


def moving_average(states: list[State], decay: float) -> State:
    """avg <- decay * avg + (1 - decay) * state over the states in order, from the first
    (integer buffers: the last state's)."""
    avg = {k: v.clone() if v.is_floating_point() else states[-1][k] for k, v in states[0].items()}
    for s in states[1:]:
        for k, v in s.items():
            if v.is_floating_point():
                avg[k] = decay * avg[k] + (1.0 - decay) * v
    return avg


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--goals", type=int, default=10)
    ap.add_argument("--grid", type=int, default=128)
    ap.add_argument("--ref-grid", type=int, default=1024)
    ap.add_argument("--tails", type=int, nargs="*", default=[10, 20, 30, 40, 50, 75, 100])
    ap.add_argument("--decays", type=float, nargs="*", default=[0.9, 0.95, 0.97])
    ap.add_argument("--json")
    a = ap.parse_args()
    rows, refs_by_pde = [], {}  # fast marching, solved once per geometry and speed
    for rd in a.runs:
        run = Run.load(rd)
        paths = sorted(Path(rd, "snapshots").glob("e*.pt"))
        if not paths:
            print(f"{rd}: no snapshots (train it with train.snapshots > 0)", file=sys.stderr)
            return 2
        states = [torch.load(p, weights_only=True) for p in paths]
        goals = default_eval_goals(run.robot, a.goals)
        refs = refs_by_pde.setdefault((geometry_fingerprint(run.robot), repr(asdict(run.speed.cfg))), {})
        averages = {"last": states[-1], **{f"tail{n}": tail_mean(states, n) for n in a.tails if n <= len(states)},
                    **{f"ema{d}": moving_average(states, d) for d in a.decays}}
        row = {"run": rd, "snapshots": len(states), "first_epoch": int(paths[0].stem[1:])}
        for name, state in averages.items():
            run.model.load_state_dict(state)
            run.model.eval()
            e = fmm_error(run.model, run.robot, run.speed, goals, a.grid, ref_grid=a.ref_grid, refs=refs)
            row[name] = {"rel_error": e["rel_error"], "spurious_minima": e["spurious_minima"]}
        rows.append(row)
        print(rd + ": " + ", ".join(f"{k} {100 * v['rel_error']:.3f} %" for k, v in row.items()
                                    if isinstance(v, dict)))
    if a.json:
        Path(a.json).write_text(json.dumps({"runs": rows, "goals": a.goals, "grid": a.grid, "ref_grid": a.ref_grid,
                                            "machine": platform.platform(),
                                            "date": time.strftime("%Y-%m-%d %H:%M")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
