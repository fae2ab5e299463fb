"""Diagnostic: score other averages of a run's trained weights against fast marching.

A run trained with `train: {snapshots: N}` keeps its trained weights of the last N epochs under
RUN/snapshots/. This scores, with the evaluation the run trained with (`fmm_error` at its
train.eval_grid against fast marching at eval_ref_grid, over eval_goals of default_eval_goals;
--grid, --ref-grid, --goals override them), the last snapshot itself,
uniform means of the last n snapshots (--tails) and moving averages with each decay d
(--decays) run over all N snapshots from the first, with train.ema_decay's warm-up for each
snapshot's epoch (what `train: {ema_decay: d}` would have kept; with N = 100 the average of
the epochs before the first weighs ~d^100 in the end, 0.6 % at d = 0.95) or, with
--constant, at d throughout. One run of training thus answers which
average its field would best have been saved as (docs/RESULTS.md 3z).

    python scripts/diag_weight_average.py RUN [RUN ...] --json OUT.json \
        [--names NAME ...] [--append] [--meta KEY=VALUE ...]

--names records each run under a name of its own instead of its folder's path (the
MAZE_VARIANT_sSEED names scripts/ablation_table.py reads, for runs trained in folders named
otherwise). --append adds the runs to OUT.json's: a run of the same name is replaced, with a
warning, and OUT.json's other keys stay. --meta sets top-level keys (configs, machine) that say
how the runs were made.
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
from ntrl_core.train import ema_avg_fn  # noqa: E402

State = dict[str, torch.Tensor]


def tail_mean(states: list[State], n: int) -> State:
    """The uniform mean of the last n states (integer buffers: the last state's)."""
    last = states[-n:]
    return {k: torch.stack([s[k] for s in last]).mean(0) if v.is_floating_point() else v
            for k, v in last[-1].items()}


def moving_average(states: list[State], decay: float, first_epoch: int | None = None) -> State:
    """avg <- d * avg + (1 - d) * state over the states in order, starting at the first
    (integer buffers: the last state's). d = decay; with first_epoch (the first state's epoch),
    d follows train.ema_decay's warm-up for each state's epoch, as training would have averaged
    them (the average of the epochs before the first stands in as the first state itself)."""
    if first_epoch is None:
        def update(a: torch.Tensor, v: torch.Tensor, n: int) -> torch.Tensor:
            return decay * a + (1.0 - decay) * v
    else:
        update = ema_avg_fn(decay)
    avg = {k: v.clone() if v.is_floating_point() else states[-1][k] for k, v in states[0].items()}
    for i, s in enumerate(states[1:], start=1):
        n = (first_epoch or 0) + i - 1  # the update of epoch first_epoch + i follows that many others
        avg = {k: update(avg[k], v, n) if v.is_floating_point() else avg[k] for k, v in s.items()}
    return avg


def check_names(runs: list[str], names: list[str] | None) -> list[str]:
    """The name each run is recorded under: --names in order, else each run's folder as given."""
    if names is None:
        return list(runs)
    if len(names) != len(runs):
        raise ValueError(f"--names gives {len(names)} names for {len(runs)} runs")
    if len(set(names)) != len(names):
        raise ValueError("--names repeats a name")
    return list(names)


def parse_meta(items: list[str]) -> dict[str, str]:
    """['machine=AMD EPYC, 2 vCPU'] -> {'machine': 'AMD EPYC, 2 vCPU'}; 'runs' is refused."""
    out = {}
    for item in items:
        k, sep, v = item.partition("=")
        if not sep or not k:
            raise ValueError(f"--meta {item!r} is not of the form KEY=VALUE")
        if k == "runs":
            raise ValueError("--meta cannot set 'runs'")
        out[k] = v
    return out


def read_scores(path: str | None) -> dict | None:
    """An earlier --json file's content, or None if there is none yet; a file that is not
    this script's output raises ValueError (so --append never overwrites something else)."""
    if path is None:
        raise ValueError("--append needs --json")
    p = Path(path)
    if not p.exists():
        return None
    try:
        data = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not JSON ({e.msg}); not appending to it") from None
    if not isinstance(data, dict) or not isinstance(data.get("runs"), list):
        raise ValueError(f"{path} has no list of runs; not appending to it")
    return data


def merge_runs(old: list[dict], new: list[dict]) -> tuple[list[dict], list[str]]:
    """old's rows then new's, a new row replacing an old one of the same run name in its
    place; returns the rows and the names replaced."""
    fresh = {r["run"]: r for r in new}
    replaced = [r["run"] for r in old if r["run"] in fresh]
    rows = [fresh.pop(r["run"]) if r["run"] in fresh else r for r in old]
    return rows + [r for r in new if r["run"] in fresh], replaced


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+")
    # None: each run's own train.eval_goals / eval_grid / eval_ref_grid, the evaluation it trained with
    ap.add_argument("--goals", type=int)
    ap.add_argument("--grid", type=int)
    ap.add_argument("--ref-grid", type=int)
    ap.add_argument("--tails", type=int, nargs="*", default=[10, 20, 30, 40, 50, 75, 100])
    ap.add_argument("--decays", type=float, nargs="*", default=[0.9, 0.95, 0.97])
    ap.add_argument("--constant", action="store_true", help="moving averages at the decay throughout, no warm-up")
    ap.add_argument("--json")
    ap.add_argument("--names", nargs="*", help="the name each run is recorded under (one per run)")
    ap.add_argument("--append", action="store_true", help="add to --json's runs instead of replacing the file")
    ap.add_argument("--meta", nargs="*", default=[], metavar="KEY=VALUE", help="top-level keys of --json")
    a = ap.parse_args()
    try:
        names = check_names(a.runs, a.names)
        meta = parse_meta(a.meta)
        old = read_scores(a.json) if a.append else None
    except ValueError as e:
        print(f"diag_weight_average: {e}", file=sys.stderr)
        return 2
    rows, refs_by_pde = [], {}  # fast marching, solved once per geometry and speed
    for rd, name in zip(a.runs, names):
        run = Run.load(rd)
        paths = sorted(Path(rd, "snapshots").glob("e*.pt"))
        if not paths:
            print(f"{rd}: no snapshots (train it with train.snapshots > 0)", file=sys.stderr)
            return 2
        states = [torch.load(p, weights_only=True) for p in paths]
        first = int(paths[0].stem[1:])
        tc = run.config.train
        n_goals, grid = a.goals or tc.eval_goals, a.grid or tc.eval_grid
        ref_grid = a.ref_grid or tc.eval_ref_grid
        goals = default_eval_goals(run.robot, n_goals)
        refs = refs_by_pde.setdefault((geometry_fingerprint(run.robot), repr(asdict(run.speed.cfg))), {})
        averages = {"last": states[-1], **{f"tail{n}": tail_mean(states, n) for n in a.tails if n <= len(states)},
                    **{f"ema{d}": moving_average(states, d, None if a.constant else first) for d in a.decays}}
        row = {"run": name, "snapshots": len(states), "first_epoch": first, "goals": n_goals, "grid": grid,
               "ref_grid": ref_grid}
        for average, state in averages.items():
            run.model.load_state_dict(state)
            run.model.eval()
            e = fmm_error(run.model, run.robot, run.speed, goals, grid, ref_grid=ref_grid, refs=refs)
            row[average] = {"rel_error": e["rel_error"], "spurious_minima": e["spurious_minima"]}
        rows.append(row)
        print(name + ": " + ", ".join(f"{k} {100 * v['rel_error']:.3f} %" for k, v in row.items()
                                    if isinstance(v, dict)))
    if a.json:
        out = {"machine": platform.platform(), **(old or {}), **meta,
               "warm_up": not a.constant, "date": time.strftime("%Y-%m-%d %H:%M")}
        out["runs"], replaced = merge_runs((old or {}).get("runs", []), rows)
        for r in replaced:
            print(f"diag_weight_average: {r} was in {a.json} already; its new score replaces the old",
                  file=sys.stderr)
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
