"""scripts/ablation_table.py: each run read at the average it keeps, paired against the baseline."""
import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
from ablation_table import collect, compare, parse_name, strip_suffix, table  # noqa: E402


def _row(run, e97, e90):
    return {"run": run, "ema0.97": {"rel_error": e97}, "ema0.9": {"rel_error": e90}}


def test_parse_name_reads_maze_variant_seed_from_a_path():
    assert parse_name("/tmp/runs/maze_a_noC_s12/") == ("maze_a", "noC", 12)
    assert parse_name("maze_c_lambda_c1_s0") == ("maze_c", "lambda_c1", 0)
    assert parse_name("c3d_0_ours3d_s1") == ("c3d_0", "ours3d", 1)
    with pytest.raises(ValueError):
        parse_name("maze_a_ours")


def test_each_variant_is_read_at_its_own_average_and_later_scores_replace_earlier():
    rows = [_row("maze_c_ours_s0", 0.0138, 0.0142), _row("maze_c_ntf_s0", 0.0137, 0.0134),
            _row("maze_c_ours_s0", 0.0140, 0.0150)]  # a rescore of the same run
    v = collect(rows, "ema0.97", {"ntf": "ema0.9"})
    assert v[("maze_c", "ours")] == {0: pytest.approx(1.40)}
    assert v[("maze_c", "ntf")] == {0: pytest.approx(1.34)}
    with pytest.raises(ValueError):
        collect([{"run": "maze_c_ours_s0", "last": {"rel_error": 0.01}}], "ema0.97", {})


def test_paired_difference_uses_only_the_seeds_both_have():
    values = {("maze_a", "ours"): {0: 1.20, 1: 1.10, 2: 1.30},
              ("maze_a", "noN"): {0: 1.25, 1: 1.08, 5: 0.50}}  # seed 5 has no partner
    rows = {r["variant"]: r for r in compare(values, "ours")}
    p = rows["noN"]["paired"]
    assert p["n"] == 2 and p["mean"] == pytest.approx((0.05 - 0.02) / 2)
    sd = math.sqrt((0.05 - 0.015) ** 2 + (-0.02 - 0.015) ** 2)  # over n - 1 = 1
    assert p["se"] == pytest.approx(sd / math.sqrt(2))
    assert p["baseline_ahead"] == 1
    assert rows["noN"]["mean"] == pytest.approx((1.25 + 1.08 + 0.50) / 3)  # its own mean: all its seeds
    assert "paired" not in rows["ours"]
    assert compare(values, "ours")[0]["variant"] == "ours"  # the baseline leads its maze
    assert "+0.015 (0.035; 1 of 2)" in table(compare(values, "ours"), "ours")


def test_a_badly_named_run_is_refused_with_a_message(tmp_path, monkeypatch, capsys):
    import json

    from ablation_table import main

    f = tmp_path / "scores.json"
    f.write_text(json.dumps({"runs": [_row("not_a_run", 0.01, 0.01)]}))
    monkeypatch.setattr(sys, "argv", ["ablation_table.py", str(f)])
    assert main() == 2
    assert "MAZE_VARIANT_sSEED" in capsys.readouterr().err


def test_an_option_without_its_equals_sign_is_refused_by_name(tmp_path, monkeypatch, capsys):
    import json

    from ablation_table import main

    f = tmp_path / "scores.json"
    f.write_text(json.dumps({"runs": [_row("maze_a_ours_s0", 0.01, 0.01)]}))
    monkeypatch.setattr(sys, "argv", ["ablation_table.py", str(f), "--keep", "ntf"])
    assert main() == 2
    assert "--keep VARIANT=AVERAGE" in capsys.readouterr().err


def test_plot_draws_a_panel_per_maze_with_each_seed(tmp_path, monkeypatch):
    import ablation_table
    import matplotlib.pyplot as plt

    values = {("maze_a", "ours"): {0: 1.2, 1: 1.1}, ("maze_a", "noN"): {0: 1.25},
              ("maze_b", "ours"): {0: 1.1}, ("maze_b", "euclidean"): {0: 2.0, 3: 2.2}}
    figs = []
    monkeypatch.setattr(plt, "close", figs.append)  # keeps the figure to look at
    ablation_table.plot(compare(values, "ours"), "ours", tmp_path / "f.png", ["noN", "euclidean"])
    assert (tmp_path / "f.png").stat().st_size > 5000
    axs = figs[0].axes
    assert [ax.get_title() for ax in axs] == ["maze_a", "maze_b"]
    # ticks: the baseline first, then the order asked for; dots: one per seed present in that maze
    assert [t.get_text() for t in axs[0].get_xticklabels()] == ["ours", "-L_N", "Euclidean"]
    dots = [sum(len(line.get_xdata()) for line in ax.lines if line.get_marker() == ".") for ax in axs]
    assert dots == [3, 3]


def test_a_suffix_reads_one_protocol_out_of_several():
    rows = [_row("maze_c_ours_s0", 0.0138, 0.0142), _row("maze_c_rw05_s0", 0.0130, 0.0131),
            _row("maze_c_noCrw05_s0", 0.0133, 0.0135), _row("maze_c_ntfrw05_s0", 0.0129, 0.0127),
            _row("maze_c_noC_s0", 0.0135, 0.0141)]
    v = collect(rows, "ema0.97", {"ntf": "ema0.9"}, suffix="rw05")
    assert set(v) == {("maze_c", "ours"), ("maze_c", "noC"), ("maze_c", "ntf")}
    assert v[("maze_c", "ours")] == {0: pytest.approx(1.30)}
    assert v[("maze_c", "ntf")] == {0: pytest.approx(1.27)}  # read at the average its variant keeps
    assert strip_suffix("rw05", "rw05", "ours") == "ours" and strip_suffix("noC", "rw05", "ours") is None


def test_a_value_given_with_a_suffix_must_be_of_that_protocol(tmp_path, monkeypatch, capsys):
    """--value maze_c_ntf_s2=... is a weight-1.0 figure: with --suffix rw025 it would slip into
    that table as its NTF row, so it is refused; maze_c_ntfrw025_s2 is read as ntf."""
    import json

    from ablation_table import main

    f = tmp_path / "scores.json"
    f.write_text(json.dumps({"runs": [_row("maze_c_rw025_s2", 0.013, 0.013)]}))
    out = tmp_path / "t.json"
    monkeypatch.setattr(sys, "argv", ["ablation_table.py", str(f), "--suffix", "rw025", "--value",
                                      "maze_c_ntf_s2=1.34"])
    assert main() == 2
    assert "not a run of --suffix rw025" in capsys.readouterr().err
    monkeypatch.setattr(sys, "argv", ["ablation_table.py", str(f), "--suffix", "rw025", "--value",
                                      "maze_c_ntfrw025_s2=1.34", "--json", str(out)])
    assert main() == 0
    rows = {r["variant"]: r for r in json.loads(out.read_text())["rows"]}
    assert rows["ntf"]["seeds"] == {"2": 1.34} and rows["ntf"]["paired"]["mean"] == pytest.approx(1.34 - 1.3)


def test_a_selection_with_no_runs_is_refused_before_any_output(tmp_path, monkeypatch, capsys):
    """A --suffix that matches no run name would have printed an empty table and failed in the
    figure's axis range; it is one line and exit 2, and no figure is written."""
    import json

    from ablation_table import main

    f = tmp_path / "scores.json"
    f.write_text(json.dumps({"runs": [_row("maze_c_rw025_s2", 0.013, 0.013)]}))
    fig = tmp_path / "f.png"
    monkeypatch.setattr(sys, "argv", ["ablation_table.py", str(f), "--suffix", "rw05", "--plot", str(fig)])
    assert main() == 2
    assert "no runs selected" in capsys.readouterr().err
    assert not fig.exists()


def test_a_run_scored_in_two_files_is_replaced_with_a_warning_naming_both(tmp_path, monkeypatch, capsys):
    import json

    from ablation_table import main

    first, second = tmp_path / "a.json", tmp_path / "b.json"
    first.write_text(json.dumps({"runs": [_row("maze_a_ours_s0", 0.01, 0.0100), _row("maze_a_noN_s0", 0.01, 0.0110)]}))
    second.write_text(json.dumps({"runs": [_row("maze_a_ours_s0", 0.01, 0.0120)]}))
    monkeypatch.setattr(sys, "argv", ["ablation_table.py", str(first), str(second)])
    assert main() == 0
    out = capsys.readouterr()
    assert "maze_a_ours_s0 is scored twice: 1.000 %" in out.err and "1.200 %" in out.err
    assert str(first) in out.err and str(second) in out.err
    assert "1.200" in out.out  # the later score is the one in the table
    assert "noN" not in out.err  # a run scored once is not warned about

    replaced: list[str] = []
    collect([_row("maze_a_ours_s0", 0.01, 0.01)], "ema0.9", {}, replaced=replaced)
    assert replaced == []
