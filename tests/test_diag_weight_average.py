"""scripts/diag_weight_average.py's averages: what it scores must be the average it names."""
import json
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
from diag_weight_average import check_names, merge_runs, moving_average, parse_meta, read_scores, tail_mean  # noqa: E402


def _states():
    return [{"w": torch.tensor([float(i), 2.0 * i]), "n": torch.tensor(i)} for i in range(1, 5)]


def test_tail_mean_is_the_uniform_mean_of_the_last_states():
    s = _states()
    assert torch.allclose(tail_mean(s, 2)["w"], torch.tensor([3.5, 7.0]))
    assert torch.allclose(tail_mean(s, 4)["w"], torch.tensor([2.5, 5.0]))
    assert tail_mean(s, 2)["n"] == 4  # integer buffers are not averaged


def test_moving_average_runs_from_the_first_state():
    s = _states()
    d = 0.5
    want = s[0]["w"].clone()
    for x in s[1:]:
        want = d * want + (1 - d) * x["w"]
    got = moving_average(s, d)
    assert torch.allclose(got["w"], want) and torch.allclose(want, torch.tensor([3.125, 6.25]))
    assert got["n"] == 4 and torch.equal(s[0]["w"], torch.tensor([1.0, 2.0]))  # inputs untouched


def test_moving_average_with_epochs_is_what_training_would_have_kept():
    """With first_epoch the decay warms up as train.ema_decay's does: starting from the
    average train() had after epoch first_epoch, the same updates give the same average."""
    from torch.optim.swa_utils import AveragedModel

    from ntrl_core.train import ema_avg_fn

    states = [{"w": torch.tensor([float(i) ** 2, -float(i)])} for i in range(1, 13)]
    net = torch.nn.Module()
    net.w = torch.nn.Parameter(states[0]["w"].clone())
    ema = AveragedModel(net, avg_fn=ema_avg_fn(0.97))
    for s in states:  # epochs 1..12: epoch 1's update copies, epoch e's follows e - 1 others
        net.w.data.copy_(s["w"])
        ema.update_parameters(net)
    first = 1
    got = moving_average(states, 0.97, first)["w"]
    assert torch.allclose(got, ema.module.w.detach(), atol=1e-6)
    # the warm-up (decays 2/11 ... 12/21) weighs recent states far more than 0.97 throughout
    assert not torch.allclose(got, moving_average(states, 0.97)["w"], atol=1e-2)


def test_names_meta_and_append_merge_runs_without_losing_any():
    assert check_names(["/tmp/x/run1", "/tmp/x/run2"], None) == ["/tmp/x/run1", "/tmp/x/run2"]
    assert check_names(["/tmp/a"], ["maze_a_ours_s0"]) == ["maze_a_ours_s0"]
    with pytest.raises(ValueError, match="2 names for 1 runs"):
        check_names(["/tmp/a"], ["n1", "n2"])
    with pytest.raises(ValueError, match="repeats"):
        check_names(["/tmp/a", "/tmp/b"], ["n", "n"])
    assert parse_meta(["machine=AMD EPYC, 2 vCPU=two"]) == {"machine": "AMD EPYC, 2 vCPU=two"}
    for bad in (["machine"], ["=x"], ["runs=[]"]):
        with pytest.raises(ValueError):
            parse_meta(bad)

    old = [{"run": "a", "v": 1}, {"run": "b", "v": 2}]
    rows, replaced = merge_runs(old, [{"run": "b", "v": 3}, {"run": "c", "v": 4}])
    assert rows == [{"run": "a", "v": 1}, {"run": "b", "v": 3}, {"run": "c", "v": 4}]
    assert replaced == ["b"]
    assert old[1]["v"] == 2  # the earlier list is left as it was


def test_append_refuses_a_file_that_is_not_a_score_file(tmp_path):
    assert read_scores(str(tmp_path / "new.json")) is None
    good = tmp_path / "good.json"
    good.write_text(json.dumps({"runs": [{"run": "a"}], "machine": "m"}))
    assert read_scores(str(good))["machine"] == "m"
    for text in ("{not json", json.dumps({"rows": []}), json.dumps([1, 2])):
        bad = tmp_path / "bad.json"
        bad.write_text(text)
        with pytest.raises(ValueError, match="not appending"):
            read_scores(str(bad))
    with pytest.raises(ValueError, match="needs --json"):
        read_scores(None)


def test_the_command_records_runs_under_their_names_and_appends_to_the_scores(tmp_path, monkeypatch, capsys):
    """main end to end on two runs' snapshots, with fast marching stubbed: each run's row goes
    under its --names name, --append keeps the file's earlier runs and keys, and a rescored
    run replaces its row with a warning."""
    from dataclasses import dataclass
    from types import SimpleNamespace

    import diag_weight_average as dwa

    @dataclass
    class _SpeedCfg:
        d_min: float = 0.1

    class _Model:
        def load_state_dict(self, state):
            self.w = float(state["w"].mean())

        def eval(self):
            return self

    model = _Model()
    for name, base in (("r1", 1.0), ("r2", 2.0)):
        (tmp_path / name / "snapshots").mkdir(parents=True)
        for e in (1, 2):
            torch.save({"w": torch.tensor([base + e])}, tmp_path / name / "snapshots" / f"e{e:04d}.pt")
    run = SimpleNamespace(config=SimpleNamespace(train=SimpleNamespace(eval_goals=2, eval_grid=8, eval_ref_grid=16)),
                          robot=object(), speed=SimpleNamespace(cfg=_SpeedCfg()), model=model)
    monkeypatch.setattr(dwa.Run, "load", staticmethod(lambda rd: run))
    monkeypatch.setattr(dwa, "default_eval_goals", lambda robot, n: None)
    monkeypatch.setattr(dwa, "geometry_fingerprint", lambda robot: "g")
    monkeypatch.setattr(dwa, "fmm_error", lambda m, *a, **k: {"rel_error": m.w / 100, "spurious_minima": 0.0})
    out = tmp_path / "scores.json"
    out.write_text(json.dumps({"runs": [{"run": "maze_a_old_s0"}, {"run": "maze_a_ours_s0", "last": 9}],
                               "configs": "settings_s1/"}))
    argv = ["diag_weight_average.py", str(tmp_path / "r1"), str(tmp_path / "r2"), "--names", "maze_a_ours_s0",
            "maze_a_noN_s0", "--tails", "--decays", "--append", "--json", str(out), "--meta", "machine=test host"]
    monkeypatch.setattr(sys, "argv", argv)
    assert dwa.main() == 0
    data = json.loads(out.read_text())
    assert [r["run"] for r in data["runs"]] == ["maze_a_old_s0", "maze_a_ours_s0", "maze_a_noN_s0"]
    assert data["runs"][1]["last"]["rel_error"] == pytest.approx(0.03)  # r1's last snapshot, 1 + 2
    assert data["runs"][2]["last"]["rel_error"] == pytest.approx(0.04)
    assert data["configs"] == "settings_s1/" and data["machine"] == "test host"
    printed = capsys.readouterr()
    assert "maze_a_ours_s0: last 3.000 %" in printed.out and "maze_a_noN_s0: last 4.000 %" in printed.out
    assert "maze_a_ours_s0 was in" in printed.err
    monkeypatch.setattr(sys, "argv", argv[:3] + ["--names", "only_one"])
    assert dwa.main() == 2
    assert "1 names for 2 runs" in capsys.readouterr().err
