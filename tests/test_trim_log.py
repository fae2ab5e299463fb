"""scripts/trim_log.py: the committed log keeps the loss's course, every evaluation and the end."""
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
from trim_log import main, trim  # noqa: E402


def _log(n_epochs: int, evals: tuple[int, ...]) -> list[str]:
    lines = []
    for e in range(1, n_epochs + 1):
        entry = {"epoch": e, "loss": 1.0 / e}
        if e in evals:
            entry["raw_rel_error"] = 0.01
        lines.append(json.dumps(entry))
    return lines


def test_every_tenth_epoch_each_evaluation_and_both_ends_are_kept_unchanged():
    lines = _log(47, evals=(25, 47))
    kept = trim(lines, 10)
    epochs = [json.loads(x)["epoch"] for x in kept]
    assert epochs == [1, 10, 20, 25, 30, 40, 47]
    assert kept[3] == lines[24]  # copied byte for byte
    assert trim(lines, 1) == lines


def test_lines_without_an_epoch_are_kept_and_bad_lines_named():
    lines = [json.dumps({"note": "resumed"}), *_log(12, evals=()), ""]
    epochs = [json.loads(x).get("epoch") for x in trim(lines, 5)]
    assert epochs == [None, 5, 10, 12]
    with pytest.raises(ValueError, match="line 2 is not JSON"):
        trim([lines[1], "{oops", lines[2]], 10)
    with pytest.raises(ValueError, match="line 1 is not a JSON object"):
        trim(["[1, 2]"], 10)
    with pytest.raises(ValueError, match="at least 1"):
        trim(lines, 0)


def test_the_command_writes_the_copy_and_refuses_to_overwrite_its_input(tmp_path, monkeypatch, capsys):
    log = tmp_path / "run" / "log.jsonl"
    log.parent.mkdir()
    log.write_text("\n".join(_log(30, evals=(15,))) + "\n")
    out = tmp_path / "results" / "maze_a_log.jsonl"
    monkeypatch.setattr(sys, "argv", ["trim_log.py", str(log), str(out), "--every", "10"])
    assert main() == 0
    assert [json.loads(x)["epoch"] for x in out.read_text().splitlines()] == [1, 10, 15, 20, 30]
    assert "kept 5 of 30 lines" in capsys.readouterr().out
    monkeypatch.setattr(sys, "argv", ["trim_log.py", str(log), str(log)])
    assert main() == 2
    assert "the output is the log itself" in capsys.readouterr().err
    assert len(log.read_text().splitlines()) == 30  # the run's own log is untouched
