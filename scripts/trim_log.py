"""A run's metrics log cut down to what docs/results/ keeps of it.

A maze run's RUN/log.jsonl holds one line per epoch (250-5000 of them); the results keep every
--every-th epoch, every evaluated epoch (a line with a relative error against fast marching),
and the first and last lines, so that the committed log still shows the loss's course, each
evaluation and where the run stopped. Lines are copied unchanged, in order.

    python scripts/trim_log.py RUN/log.jsonl docs/results/NAME_log.jsonl [--every 10]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def is_evaluation(entry: dict) -> bool:
    """True for a line that carries a score against fast marching (raw_rel_error, rel_error...)."""
    return any(k.endswith("rel_error") for k in entry)


def trim(lines: list[str], every: int) -> list[str]:
    """The kept lines of a JSON-lines log: epochs divisible by ``every``, evaluations, the first
    and the last line, and any line without an epoch (a header or a note). Blank lines are
    dropped; a line that is not a JSON object raises ValueError naming its line number."""
    if every < 1:
        raise ValueError(f"--every must be at least 1 (got {every})")
    entries = []
    for i, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            entry = json.loads(line)
        except json.JSONDecodeError as e:
            raise ValueError(f"line {i} is not JSON: {e.msg}") from None
        if not isinstance(entry, dict):
            raise ValueError(f"line {i} is not a JSON object")
        entries.append((line.rstrip("\n"), entry))
    kept = []
    for j, (line, entry) in enumerate(entries):
        epoch = entry.get("epoch")
        if (j in (0, len(entries) - 1) or not isinstance(epoch, int) or epoch % every == 0
                or is_evaluation(entry)):
            kept.append(line)
    return kept


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log", help="a run's log.jsonl")
    ap.add_argument("out", help="where the trimmed log goes (refused if it is the log itself)")
    ap.add_argument("--every", type=int, default=10, help="keep every N-th epoch (default 10)")
    a = ap.parse_args()
    src, dst = Path(a.log), Path(a.out)
    try:
        if dst.exists() and dst.resolve() == src.resolve():
            raise ValueError("the output is the log itself; write the trimmed copy elsewhere")
        lines = src.read_text().splitlines()
        kept = trim(lines, a.every)
    except (OSError, ValueError) as e:
        print(f"trim_log: {src}: {e}", file=sys.stderr)
        return 2
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_text("".join(line + "\n" for line in kept))
    print(f"{src} -> {dst}: kept {len(kept)} of {sum(1 for x in lines if x.strip())} lines")
    return 0


if __name__ == "__main__":
    sys.exit(main())
