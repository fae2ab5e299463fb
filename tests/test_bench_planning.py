"""scripts/bench_planning.py's repeat summary: the fastest pass per problem, then the median."""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
from bench_planning import repeat_summary  # noqa: E402


def test_repeat_summary_takes_each_problems_fastest_pass():
    passes = [[0.010, 0.002, 0.030], [0.004, 0.008, 0.020]]  # problem-wise minima 0.004, 0.002, 0.020
    s = repeat_summary(passes)
    assert s["repeats"] == 2
    assert s["pass_median_time_s"] == [0.010, 0.008]
    assert s["median_min_time_s"] == pytest.approx(0.004)  # not min of the pass medians (0.008)


def test_repeat_summary_refuses_ragged_or_empty_passes():
    with pytest.raises(ValueError):
        repeat_summary([[0.1, 0.2], [0.1]])
    with pytest.raises(ValueError):
        repeat_summary([])


def test_repeats_run_every_pass_and_report_it(tmp_path, monkeypatch):
    """Two passes over three problems: each pass's median and success rate are in the report,
    the fastest-pass median is no slower than any pass, and success comes from the first pass."""
    import json

    from bench_planning import main

    root = Path(__file__).resolve().parent.parent
    out = tmp_path / "rep.json"
    monkeypatch.setattr(sys, "argv", ["bench_planning.py", str(root / "pretrained" / "c3d_0"), "--problems", "3",
                                      "--planners", "mppi", "--threads", "1", "--repeats", "2", "--json", str(out)])
    assert main() == 0
    s = json.loads(out.read_text())["scenes"]["c3d_0"]["mppi"]
    assert s["repeats"] == 2 and len(s["pass_median_time_s"]) == 2
    assert s["pass_success_rate"] == [1.0, 1.0] and s["success_rate"] == 1.0
    assert s["median_min_time_s"] <= min(s["pass_median_time_s"]) + 1e-12
    assert s["median_time_s"] == pytest.approx(s["pass_median_time_s"][0])


def test_two_runs_of_one_scene_are_both_reported(tmp_path, monkeypatch):
    """An old and a new field of the same scene, compared in one call: the second one's report
    is kept under its own key (it used to overwrite the first), named by its folder, and meta says
    which run is which."""
    import json
    import shutil

    from bench_planning import main

    root = Path(__file__).resolve().parent.parent
    copy = tmp_path / "c3d_0_copy"
    shutil.copytree(root / "pretrained" / "c3d_0", copy)
    out = tmp_path / "two.json"
    monkeypatch.setattr(sys, "argv", ["bench_planning.py", str(root / "pretrained" / "c3d_0"), str(copy), str(copy),
                                      "--problems", "2", "--planners", "mppi", "--threads", "1", "--json", str(out)])
    assert main() == 0
    rep = json.loads(out.read_text())
    assert set(rep["scenes"]) == {"c3d_0", "c3d_0 (c3d_0_copy)", "c3d_0 (c3d_0_copy, 3)"}
    assert rep["meta"]["runs"]["c3d_0 (c3d_0_copy)"] == str(copy)
    assert all(rep["scenes"][k]["mppi"]["success_rate"] == 1.0 for k in rep["scenes"])
    # a second field in a folder named for the scene is told apart by its parent folder
    monkeypatch.setattr(sys, "argv", ["bench_planning.py", str(copy), str(root / "pretrained" / "c3d_0"),
                                      "--problems", "1", "--planners", "mppi", "--threads", "1", "--json", str(out)])
    assert main() == 0
    assert set(json.loads(out.read_text())["scenes"]) == {"c3d_0", "c3d_0 (pretrained/c3d_0)"}
