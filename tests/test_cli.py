"""The `ntrl` command line end to end on a small scene, and every bad input exiting cleanly."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from ntrl_core.cli import main

SCENE = """dim: 2
bounds: [[0, 0], [4, 2]]
kind: maze
boxes:
  - {center: [2.0, 0.7], size: [0.4, 1.4]}
"""
TINY = """model: {n_freq: 16, width: 32, blocks: 1, latent: 64}
samples: {n_pairs: 3000}
train: {batch_size: 256, steps_per_epoch: 4, lr: 0.003}
roadmap: {nodes: 800, neighbours: 12, sources: 32, pairs: 256}
"""


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    (d / "scene.yaml").write_text(SCENE)
    (d / "tiny.yaml").write_text(TINY)
    rc = main(["train", str(d / "scene.yaml"), "--out", str(d / "run"), "--config", str(d / "tiny.yaml"),
               "--epochs", "3", "--seed", "1", "--quiet"])
    assert rc == 0
    return d


def test_train_writes_a_complete_run(run, capsys):
    r = run / "run"
    for f in ("checkpoint.pt", "config.yaml", "log.jsonl", "run.json", "scene/scene.yaml"):
        assert (r / f).is_file(), f
    log = [json.loads(line) for line in (r / "log.jsonl").read_text().splitlines()]
    assert len(log) == 3
    # TINY's small roadmap: the anchors' term trains and is logged through the command line
    assert all(np.isfinite(rec["roadmap"]) for rec in log)
    assert json.loads((r / "run.json").read_text())["epochs_run"] == 3


def test_train_evaluates_the_configured_goals(tmp_path):
    """train.eval_goals: the log's evaluation covers that many goals, each one's error beside
    the mean, and the first goals are those of a shorter evaluation (default_eval_goals)."""
    (tmp_path / "scene.yaml").write_text(SCENE)
    logs = {}
    for n in (1, 3):
        (tmp_path / f"c{n}.yaml").write_text(TINY.replace("lr: 0.003}", f"lr: 0.003, eval_every: 2, eval_grid: 16, "
                                                          f"eval_goals: {n}}}"))
        out = tmp_path / f"run{n}"
        assert main(["train", str(tmp_path / "scene.yaml"), "--out", str(out), "--config", str(tmp_path / f"c{n}.yaml"),
                     "--epochs", "2", "--seed", "1", "--quiet"]) == 0
        logs[n] = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()][-1]
    per = logs[3]["rel_error_per_goal"]
    assert len(per) == 3 and np.isclose(np.mean(per), logs[3]["rel_error"], atol=1e-5)
    assert np.isclose(logs[1]["rel_error_per_goal"][0], per[0], atol=1e-5)  # the same first goal
    assert len({round(v, 4) for v in per}) == 3


def test_train_init_starts_from_a_run(run, capsys, tmp_path):
    import torch

    from ntrl_core.checkpoint import load_checkpoint

    # lr ~0: the new run's weights must be the old run's, whatever the config says of the model
    (tmp_path / "still.yaml").write_text("model: {width: 64}\ntrain: {lr: 1.0e-12, weight_decay: 0.0}\n")
    rc = main(["train", str(run / "scene.yaml"), "--out", str(tmp_path / "more"), "--config",
               str(tmp_path / "still.yaml"), "--init", str(run / "run"), "--epochs", "1", "--quiet"])
    assert rc == 0
    err = capsys.readouterr().err
    assert "keeps the model settings" in err and "width" in err
    old, _ = load_checkpoint(run / "run" / "checkpoint.pt")
    new, meta = load_checkpoint(tmp_path / "more" / "checkpoint.pt")
    assert meta["run_config"]["model"]["width"] == 32
    for (k, a), b in zip(old.state_dict().items(), new.state_dict().values()):
        assert torch.allclose(a, b, atol=1e-6), k
    assert json.loads((tmp_path / "more" / "run.json").read_text())["init_from"].endswith("run")
    # a checkpoint that is not one is refused with one line
    (tmp_path / "bad.pt").write_bytes(b"junk")
    rc = main(["train", str(run / "scene.yaml"), "--out", str(tmp_path / "x"), "--init", str(tmp_path / "bad.pt")])
    err = capsys.readouterr().err
    assert rc == 2 and "corrupt" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()  # nothing written before the input was checked


def test_train_init_in_place_keeps_the_earlier_log(run, tmp_path):
    import shutil

    r = tmp_path / "again"
    shutil.copytree(run / "run", r)
    before = (r / "log.jsonl").read_text()
    for n in (1, 2):
        rc = main(["train", str(run / "scene.yaml"), "--out", str(r), "--config", str(run / "tiny.yaml"),
                   "--init", str(r), "--epochs", "1", "--quiet"])
        assert rc == 0
        assert len((r / "log.jsonl").read_text().splitlines()) == 1  # this run's epochs only
        assert json.loads((r / "run.json").read_text())["earlier_logs"] == [f"log.{i}.jsonl" for i in range(1, n + 1)]
    assert (r / "log.1.jsonl").read_text() == before


def test_field_follows_the_grid_convention(run, capsys):
    t, s = run / "T.npy", run / "S.npy"
    assert main(["field", str(run / "run"), "--goal", "0.5", "1.0", "--grid", "20", "--out", str(t),
                 "--speed-out", str(s)]) == 0
    T, S = np.load(t), np.load(s)
    assert T.shape == S.shape == (20, 20)
    # cell centres x_i = lo + (i + 0.5)(hi - lo)/N: the box spans x in [1.8, 2.2], y in [0, 1.4]
    xs = 0 + (np.arange(20) + 0.5) * 4 / 20
    ys = 0 + (np.arange(20) + 0.5) * 2 / 20
    inside = (np.abs(xs[:, None] - 2.0) < 0.2) & (ys[None, :] < 1.4)
    assert np.all(np.isnan(T[inside])) and np.all(np.isnan(S[inside]))
    assert np.all(np.isfinite(T[~inside])) and np.all((S[~inside] > 0) & (S[~inside] <= 1))


@pytest.mark.parametrize("planner", ["rrtconnect", "fmm", "fallback", "mppi", "gradient", "prm"])
def test_plan_prints_one_json_object_with_a_validated_path(run, capsys, planner):
    rc = main(["plan", str(run / "run"), "--start", "0.5", "0.5", "--goal", "3.5", "0.5", "--planner", planner])
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"success", "path", "length", "planning_time_s", "planner", "error"}
    if planner in ("rrtconnect", "fmm", "fallback", "prm"):  # complete planners must solve it
        assert out["success"] and rc == 0
    if out["success"]:
        path = np.array(out["path"])
        assert np.allclose(path[0], [0.5, 0.5]) and np.allclose(path[-1], [3.5, 0.5])
        # the wall forces a detour over its top (y > 1.4)
        assert path[:, 1].max() > 1.4
        assert out["length"] == pytest.approx(np.linalg.norm(np.diff(path, axis=0), axis=1).sum(), rel=1e-6)
        assert out["error"] is None


def test_eval_writes_results_and_summary(run, capsys):
    p = run / "P.json"
    p.write_text(json.dumps({"problems": [{"start": [0.5, 0.5], "goal": [3.5, 1.8]},
                                          {"start": [0.3, 1.7], "goal": [3.6, 0.3]}]}))
    threads = torch.get_num_threads()
    try:
        assert main(["eval", str(run / "run"), "--problems", str(p), "--planner", "fallback",
                     "--out", str(run / "R.json"), "--threads", "1"]) == 0
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(threads)
    r = json.loads((run / "R.json").read_text())
    assert len(r["results"]) == 2 and r["summary"]["success_rate"] == 1.0
    assert {"success_rate", "median_time_s", "mean_time_s", "mean_length"} <= set(r["summary"])


def test_fmm_error_and_plot(run, capsys):
    assert main(["fmm-error", str(run / "run"), "--grid", "24", "--goals", "1"]) == 0
    e = json.loads(capsys.readouterr().out)
    assert e["mean_abs_error"] >= 0 and e["mean_rel_error"] >= 0 and e["ref_grid"] == 24
    assert main(["fmm-error", str(run / "run"), "--grid", "24", "--goals", "1", "--ref-grid", "48"]) == 0
    f = json.loads(capsys.readouterr().out)
    assert f["ref_grid"] == 48 and f["mean_rel_error"] != e["mean_rel_error"]
    assert main(["fmm-error", str(run / "run"), "--grid", "24", "--ref-grid", "12"]) == 2
    assert "--ref-grid (12) must be at least --grid (24)" in capsys.readouterr().err
    fig = run / "fig.png"
    assert main(["plot", str(run / "run"), "--goal", "0.5", "1.0", "--out", str(fig), "--grid", "24"]) == 0
    assert fig.stat().st_size > 10_000
    import matplotlib.image

    h, w = matplotlib.image.imread(fig).shape[:2]
    assert w > 2.5 * h  # three panels: learned, fast marching, their difference


BAD = [
    (["plan", "{run}", "--start", "0.5", "0.5", "--goal", "3.5", "0.5", "--threads", "0"],
     "--threads must be at least 1"),
    (["plan", "{run}", "--start", "0.5", "0.5", "0.5", "--goal", "3.5", "0.5"], "needs 2 numbers"),
    (["plan", "{run}", "--start", "-1", "0.5", "--goal", "3.5", "0.5"], "outside the scene bounds"),
    (["plan", "{run}", "--start", "2.0", "0.5", "--goal", "3.5", "0.5"], "inside an obstacle"),
    (["plan", "{dir}/nowhere", "--start", "1", "1", "--goal", "2", "2"], "does not exist"),
    (["train", "{dir}/missing.yaml", "--out", "{dir}/x"], "not found"),
    (["train", "{dir}/bad.yaml", "--out", "{dir}/x"], "YAML"),
    (["eval", "{run}", "--problems", "{dir}/bad.json", "--out", "{dir}/o.json"], "not valid JSON"),
    (["field", "{run}", "--goal", "2.0", "0.5", "--grid", "8", "--out", "{dir}/t.npy"], "inside an obstacle"),
    (["field", "{run}", "--goal", "0.5", "0.5", "--grid", "8", "--out", "{dir}"], "is a directory"),
    (["plot", "{run}", "--goal", "0.5", "0.5", "--grid", "1", "--out", "{dir}/f.png"], "--grid must be at least 2"),
    (["plot", "{run}", "--goal", "0.5", "0.5", "--out", "{dir}/f.xyz"], "file type must be one of"),
    (["fmm-error", "{run}", "--grid", "1"], "--grid must be at least 2"),
    (["fmm-error", "{run}", "--grid", "8", "--goals", "0"], "--goals must be at least 1"),
    (["plan", "{run}", "--start", "0.5", "0.5", "--goal", "3.5", "0.5", "--time-limit", "-1"],
     "--time-limit must be a positive number"),
    (["eval", "{run}", "--problems", "{dir}/bad.json", "--out", "{dir}/o.json", "--time-limit", "nan"],
     "--time-limit must be a positive number"),
    (["train", "{dir}/scene.yaml", "--out", "{dir}/never", "--epochs", "0"], "train.epochs must be an integer of at "
     "least 1"),
]


@pytest.mark.parametrize("argv,msg", BAD)
def test_bad_input_exits_non_zero_with_one_clear_line(run, capsys, argv, msg):
    (run / "bad.yaml").write_text("dim: 2\nbounds: [[0, 0], [1, 1]\n")
    (run / "bad.json").write_text("{not json")
    argv = [a.format(run=run / "run", dir=run) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and msg in err and "Traceback" not in err


def test_refused_training_writes_nothing(run, capsys):
    assert main(["train", str(run / "scene.yaml"), "--out", str(run / "never"), "--epochs", "-2"]) == 2
    assert not (run / "never").exists()
    # a box over the whole bounds: no free space to sample, evaluate or plan in
    (run / "full.yaml").write_text("dim: 2\nbounds: [[0, 0], [1, 1]]\nboxes:\n  - {center: [0.5, 0.5], size: [2, 2]}\n")
    assert main(["train", str(run / "full.yaml"), "--out", str(run / "never"), "--epochs", "1"]) == 2
    assert "no free space" in capsys.readouterr().err and not (run / "never").exists()


def test_a_refused_command_makes_no_output_folder(run, capsys, tmp_path):
    # the goal is inside the box: refused after the output was checked, before its folder is made
    assert main(["field", str(run / "run"), "--goal", "2.0", "0.5", "--grid", "6", "--out",
                 str(tmp_path / "new" / "t.npy")]) == 2
    assert not (tmp_path / "new").exists()
    (tmp_path / "file").write_text("x")
    assert main(["field", str(run / "run"), "--goal", "0.5", "0.5", "--grid", "6", "--out",
                 str(tmp_path / "file" / "t.npy")]) == 2
    assert "cannot write in" in capsys.readouterr().err


def test_outputs_land_at_the_path_given_their_folders_made(run, capsys, tmp_path):
    """field writes exactly --out (np.save alone would add .npy to a name without it) and makes
    missing folders; eval and plot make theirs too."""
    t, s = tmp_path / "a" / "b" / "field", tmp_path / "c" / "speed.npy"
    assert main(["field", str(run / "run"), "--goal", "0.5", "0.5", "--grid", "6", "--out", str(t),
                 "--speed-out", str(s)]) == 0
    assert np.load(t).shape == (6, 6) and np.load(s).shape == (6, 6) and not t.with_suffix(".npy").exists()
    (tmp_path / "p.json").write_text(json.dumps({"problems": [{"start": [0.5, 0.5], "goal": [3.5, 0.5]}]}))
    assert main(["eval", str(run / "run"), "--problems", str(tmp_path / "p.json"), "--out",
                 str(tmp_path / "d" / "r.json")]) == 0
    assert len(json.loads((tmp_path / "d" / "r.json").read_text())["results"]) == 1
    assert main(["plot", str(run / "run"), "--goal", "0.5", "1.0", "--grid", "12", "--out",
                 str(tmp_path / "e" / "f.png")]) == 0
    assert (tmp_path / "e" / "f.png").stat().st_size > 1000


def test_corrupt_checkpoint_is_reported_not_raised(run, capsys, tmp_path):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(run / "run", broken)
    (broken / "checkpoint.pt").write_bytes(b"\x00garbage")
    assert main(["plan", str(broken), "--start", "0.5", "0.5", "--goal", "3.5", "0.5"]) == 2
    assert "corrupt" in capsys.readouterr().err


def test_console_script_reports_errors_without_traceback(run):
    p = subprocess.run([sys.executable, "-m", "ntrl_core.cli", "plan", str(run / "run"), "--start", "9", "9",
                        "--goal", "1", "1"], capture_output=True, text=True)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "outside the scene bounds" in p.stderr


def _script(name: str, *args: str) -> subprocess.CompletedProcess:
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "scripts" / name
    return subprocess.run([sys.executable, str(path), *args], capture_output=True, text=True, timeout=300)


def test_diag_loss_at_truth_finds_the_true_field_below_a_barely_trained_one(run, tmp_path):
    out = tmp_path / "truth.json"
    p = _script("diag_loss_at_truth.py", str(run / "run"), "--grid", "128", "--anchors", "2", "--goals", "300",
                "--json", str(out))
    assert p.returncode == 0, p.stderr
    d = json.loads(out.read_text())
    assert 0 < d["loss"]["truth"] < 0.5 * d["loss"]["model"]
    assert abs(sum(d["share"].values()) - 1) < 1e-9


def test_diag_maze_fit_fits_and_logs_the_ntrl_loss_of_the_fit(run, tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(TINY.replace("n_pairs: 3000", f"n_pairs: 3000, cache_dir: {tmp_path}"))
    out = tmp_path / "fit.json"
    p = _script("diag_maze_fit.py", str(run / "scene.yaml"), "--same-pde", "--grid", "24", "--goals", "4",
                "--steps", "40", "--eval-every", "20", "--loss-pairs", "400", "--config", str(cfg), "--json", str(out))
    assert p.returncode == 0, p.stderr
    log = json.loads(out.read_text())["log"]
    assert [r["step"] for r in log] == [20, 40]
    for r in log:
        assert all(np.isfinite(r[k]) and r[k] >= 0 for k in ("ntrl_loss", "eikonal", "td", "normal", "rel_error"))
    # the regression does fit: its error falls from one evaluation to the next (31 -> 26 % here)
    assert log[1]["rel_error_same_pde"] < log[0]["rel_error_same_pde"]


def test_diag_roadmap_compares_the_roadmap_with_fast_marching(run, tmp_path):
    out = tmp_path / "rm.json"
    p = _script("diag_roadmap.py", str(run / "scene.yaml"), "--nodes", "1500", "--neighbours", "24", "--sources",
                "8", "--grid", "256", "--checked", "2", "--json", str(out))
    assert p.returncode == 0, p.stderr
    rows = json.loads(out.read_text())["sources"]
    assert len(rows) == 2
    for r in rows:
        # an upper bound, and a close one: a few percent above converged fast marching
        assert 0.99 < r["ratio_median"] < 1.06 and r["rel_error"] < 0.06 and r["nodes"] > 1000


def test_diag_error_by_range_splits_fmm_errors_exactly(run, tmp_path, capsys):
    """The split's parts add up to the error `ntrl fmm-error` reports, goal by goal."""
    out = tmp_path / "split.json"
    p = _script("diag_error_by_range.py", f"a={run / 'run'}", f"b={run / 'run'}", "--grid", "24", "--ref-grid", "48",
                "--goals", "2", "--json", str(out))
    assert p.returncode == 0, p.stderr
    d = json.loads(out.read_text())
    assert main(["fmm-error", str(run / "run"), "--grid", "24", "--ref-grid", "48", "--goals", "2"]) == 0
    want = json.loads(capsys.readouterr().out)["rel_error_per_goal"]
    rows = d["per_goal"]["a"]
    assert rows == d["per_goal"]["b"] and len(rows) == 2
    for r, w in zip(rows, want, strict=True):
        assert np.isclose(r["rel"], w, atol=1e-5)
        assert np.isclose(r["near_wall"] + r["open"], r["rel"])
        assert np.isclose(np.mean([r[f"q{j}"] for j in range(4)]), r["rel"], rtol=0.1)  # quartiles ~ equal weights


def test_plot_of_a_3d_field_names_its_slice_and_grid(monkeypatch, tmp_path):
    """A 3D field is drawn as the z slice through the goal; the error in the title is over the
    whole grid, and the title says both."""
    from pathlib import Path

    import ntrl_core.plots as plots
    from ntrl_core.run import Run

    figs = []
    monkeypatch.setattr(plots.plt, "close", figs.append)
    run = Run.load(Path(__file__).resolve().parent.parent / "pretrained" / "c3d_0")
    plots.plot_field(run, run.scene.to_unit(np.array([0.5, 0.5, 0.5])), tmp_path / "f.png", grid=12)
    title = figs[0].get_suptitle()
    assert "slice z = 0.5" in title and "12^3 grid" in title and (tmp_path / "f.png").is_file()
