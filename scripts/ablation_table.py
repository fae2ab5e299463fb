"""The maze ablation table, from scripts/diag_weight_average.py's scores of many seeds.

Runs are named MAZE_VARIANT_sSEED (e.g. maze_c_noN_s3; the variant may hold underscores). Each
is read at the average its training keeps: --average (the mazes' ema0.9; runs before
docs/RESULTS.md 3af kept ema0.97, so read them with --average ema0.97 --keep ntf=ema0.9) unless
--keep names another for its variant. Per maze and variant the table gives each seed's relative
error (%), the mean and standard deviation over seeds, and against the baseline variant the
paired difference on the seeds both have (mean, its standard error, and on how many of them the
baseline is ahead). A later score of the same run replaces an earlier one, with a warning
that names both files (a rescore is meant to replace; two runs given one name are not).

    python scripts/ablation_table.py docs/results/diag_weight_average_s3*.json \
        --average ema0.97 --keep ntf=ema0.9 [--value maze_c_ntf_s2=1.341] [--json OUT.json] [--plot FIG.png]

--suffix SUFFIX reads one protocol's runs out of files that hold several: variants named
VARIANTSUFFIX (maze_c_noCrw05_s0) are read as VARIANT, SUFFIX alone as the baseline, and every
other run is left out.

--plot draws one panel per maze: each seed's error as a dot, the mean as a bar across, the
baseline's mean as a dashed line, on a log scale (the metrics lie up to 6x above ours).
"""
from __future__ import annotations

import argparse
import json
import math
import re
import statistics
import sys
from pathlib import Path

#: the paper's names for the variants' run names, for the figure
LABELS = {"noE": "-L_E", "noTD": "-L_TD", "noN": "-L_N", "noC": "-L_C", "ntf": "NTF", "pntf": "P-NTF",
          "deepnorm": "DN", "mrn": "MRN", "iqe": "IQE", "pqe": "PQE", "euclidean": "Euclidean", "wn5e5": "L_N x 1/4"}
#: scene names are KIND_ID as the generators write them (maze_a, c3d_0), so a variant may hold
#: underscores of its own (maze_c_lambda_c1_s0 is lambda_c1, not maze_c_lambda's c1)
NAME = re.compile(r"^(?P<maze>[A-Za-z0-9]+_[A-Za-z0-9]+)_(?P<variant>\w+?)_s(?P<seed>\d+)$")


def parse_name(run: str) -> tuple[str, str, int]:
    """'runs/maze_a_noC_s2' -> ('maze_a', 'noC', 2); a name not of that form raises ValueError."""
    m = NAME.match(Path(run.rstrip("/")).name)
    if not m:
        raise ValueError(f"run {run!r} is not named MAZE_VARIANT_sSEED")
    return m["maze"], m["variant"], int(m["seed"])


def pair(item: str, form: str) -> tuple[str, str]:
    """'a=b' -> ('a', 'b'); anything else raises ValueError naming the expected form."""
    k, sep, v = item.partition("=")
    if not sep or not k or not v:
        raise ValueError(f"{item!r} is not of the form {form}")
    return k, v


def strip_suffix(variant: str, suffix: str, baseline: str) -> str | None:
    """'noCrw05' -> 'noC', 'rw05' -> baseline, 'noC' -> None (not of the protocol)."""
    if variant == suffix:
        return baseline
    if variant.endswith(suffix) and len(variant) > len(suffix):
        return variant[: -len(suffix)]
    return None


def collect(rows: list[dict], average: str, keep: dict[str, str], suffix: str | None = None,
            baseline: str = "ours", replaced: list[str] | None = None) -> dict[tuple[str, str], dict[int, float]]:
    """diag_weight_average rows -> {(maze, variant): {seed: relative error in %}}; with suffix,
    only that protocol's runs, named as strip_suffix names them. A row whose run was scored
    before replaces that score; with ``replaced`` a line saying so is appended there for each
    (a row's optional "file" key names where it came from)."""
    out: dict[tuple[str, str], dict[int, float]] = {}
    source: dict[tuple[str, str, int], str] = {}  # each score's file, to name both in a warning
    for r in rows:
        maze, variant, seed = parse_name(r["run"])
        if suffix:
            variant = strip_suffix(variant, suffix, baseline)
            if variant is None:
                continue
        key = keep.get(variant, average)
        if key not in r:
            has = sorted(k for k in r if k.startswith("ema"))
            raise ValueError(f"run {r['run']!r} has no {key!r} score (has {has})")
        value, seeds = 100.0 * r[key]["rel_error"], out.setdefault((maze, variant), {})
        if seed in seeds and replaced is not None:
            replaced.append(f"{r['run']} is scored twice: {seeds[seed]:.3f} % ({source[maze, variant, seed]}) "
                            f"replaced by {value:.3f} % ({r.get('file', '?')})")
        seeds[seed], source[maze, variant, seed] = value, r.get("file", "?")
    return out


def compare(values: dict[tuple[str, str], dict[int, float]], baseline: str) -> list[dict]:
    """Per (maze, variant), the baseline first in each maze: seeds, mean, sd and, against the
    baseline on shared seeds, the paired difference variant - baseline (positive: the baseline
    is ahead, lower error)."""
    out = []
    for (maze, variant), by_seed in sorted(values.items(), key=lambda kv: (kv[0][0], kv[0][1] != baseline, kv[0][1])):
        vals = [by_seed[s] for s in sorted(by_seed)]
        row = {"maze": maze, "variant": variant, "seeds": {s: by_seed[s] for s in sorted(by_seed)},
               "mean": statistics.fmean(vals), "sd": statistics.stdev(vals) if len(vals) > 1 else math.nan}
        base = values.get((maze, baseline), {})
        shared = sorted(set(by_seed) & set(base))
        if variant != baseline and shared:
            d = [by_seed[s] - base[s] for s in shared]
            row["paired"] = {"n": len(d), "mean": statistics.fmean(d),
                             "se": statistics.stdev(d) / math.sqrt(len(d)) if len(d) > 1 else math.nan,
                             "baseline_ahead": sum(x > 0 for x in d)}
        out.append(row)
    return out


def table(rows: list[dict], baseline: str) -> str:
    """Markdown: one line per maze and variant."""
    lines = [f"| maze | variant | seeds (%) | mean | sd | minus {baseline}, paired (se; {baseline} ahead) |",
             "|---|---|---|---:|---:|---|"]
    for r in rows:
        seeds = " / ".join(f"s{s} {v:.3f}" for s, v in r["seeds"].items())
        sd = "-" if math.isnan(r["sd"]) else f"{r['sd']:.3f}"
        p = r.get("paired")
        pair = "-"
        if p:
            se = "-" if math.isnan(p["se"]) else f"{p['se']:.3f}"
            pair = f"{p['mean']:+.3f} ({se}; {p['baseline_ahead']} of {p['n']})"
        lines.append(f"| {r['maze']} | {r['variant']} | {seeds} | {r['mean']:.3f} | {sd} | {pair} |")
    return "\n".join(lines)


def plot(rows: list[dict], baseline: str, out: str | Path, order: list[str] | None = None) -> None:
    """compare's rows as a figure: a panel per maze, variants in ``order`` (default: as rows)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    mazes = sorted({r["maze"] for r in rows})
    names = order or list(dict.fromkeys(r["variant"] for r in rows))
    names = [baseline] + [v for v in names if v != baseline]
    fig, axs = plt.subplots(1, len(mazes), figsize=(4.2 * len(mazes), 3.8), sharey=True, constrained_layout=True,
                            squeeze=False)
    for ax, maze in zip(axs[0], mazes):
        by = {r["variant"]: r for r in rows if r["maze"] == maze}
        for i, v in enumerate(names):
            if v not in by:
                continue
            r = by[v]
            ax.hlines(r["mean"], i - 0.35, i + 0.35, color="C0" if v == baseline else "0.3", lw=2.5)
            ax.plot([i] * len(r["seeds"]), list(r["seeds"].values()), "k.", ms=5)
        if baseline in by:
            ax.axhline(by[baseline]["mean"], color="C0", ls="--", lw=1)
        ax.set_xticks(range(len(names)), [LABELS.get(v, v) for v in names], rotation=60, ha="right")
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_title(maze)
        ax.grid(axis="y", which="both", alpha=0.3)
    vals = [v for r in rows for v in r["seeds"].values()]
    lo, hi = 0.95 * min(vals), 1.05 * max(vals)
    for ax in axs[0]:  # shared: set once the data's range is known, ticks inside it only
        ax.set_yticks([t for t in (0.5, 0.6, 0.8, 1, 1.2, 1.5, 2, 3, 5, 8) if lo <= t <= hi])
        ax.set_ylim(lo, hi)
    axs[0][0].set_ylabel("relative error against fast marching (%)")
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scores", nargs="+", help="JSON files of scripts/diag_weight_average.py")
    ap.add_argument("--average", default="ema0.9", help="the score read for each run (default ema0.9)")
    ap.add_argument("--keep", nargs="*", default=[], metavar="VARIANT=AVERAGE",
                    help="another average for a variant, e.g. ntf=ema0.9")
    ap.add_argument("--value", nargs="*", default=[], metavar="RUN=PERCENT",
                    help="a score from elsewhere (a RESULTS section), e.g. maze_c_ntf_s2=1.341")
    ap.add_argument("--baseline", default="ours")
    ap.add_argument("--variants", nargs="*", help="only these variants (and the baseline)")
    ap.add_argument("--suffix", help="read only variants named VARIANTSUFFIX, as VARIANT (SUFFIX alone: the baseline)")
    ap.add_argument("--json")
    ap.add_argument("--plot", metavar="FIG.png", help="a figure of the table: a panel per maze")
    a = ap.parse_args()
    try:
        keep = dict(pair(k, "--keep VARIANT=AVERAGE") for k in a.keep)
        rows = [{**r, "file": f} for f in a.scores for r in json.loads(Path(f).read_text())["runs"]]
        replaced: list[str] = []
        values = collect(rows, a.average, keep, a.suffix, a.baseline, replaced)
        for line in replaced:
            print(f"ablation_table: warning: {line}", file=sys.stderr)
        for item in a.value:
            run, pct = pair(item, "--value RUN=PERCENT")
            maze, variant, seed = parse_name(run)
            if a.suffix:  # a figure from elsewhere is named as the protocol's runs are
                variant = strip_suffix(variant, a.suffix, a.baseline)
                if variant is None:
                    raise ValueError(f"--value {run}: not a run of --suffix {a.suffix} (name it VARIANT{a.suffix})")
            values.setdefault((maze, variant), {})[seed] = float(pct)
    except (OSError, ValueError, KeyError) as e:
        print(f"ablation_table: {e}", file=sys.stderr)
        return 2
    if a.variants:
        values = {k: v for k, v in values.items() if k[1] in a.variants or k[1] == a.baseline}
    if not values:
        print("ablation_table: no runs selected (check --average, --suffix and --variants against the run names)",
              file=sys.stderr)
        return 2
    out = compare(values, a.baseline)
    print(table(out, a.baseline))
    if a.json:
        Path(a.json).write_text(json.dumps({"average": a.average, "keep": keep, "values_given": a.value,
                                            "rows": out}, indent=1))
    if a.plot:
        plot(out, a.baseline, a.plot, a.variants)
    return 0


if __name__ == "__main__":
    sys.exit(main())
