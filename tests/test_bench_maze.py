"""scripts/bench_maze.py's variants: each of the paper's rows is one change from ours, and the
table's documented runs (docs/results/settings_s40) train what the bench names."""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
from bench_maze import VARIANTS  # noqa: E402

from ntrl_core.config import RunConfig, defaults_for_kind  # noqa: E402

SETTINGS = Path(__file__).resolve().parent.parent / "docs" / "results" / "settings_s40"


def _flat(cfg: RunConfig) -> dict:
    return {f"{k}.{kk}": vv for k, v in cfg.to_dict().items() if isinstance(v, dict) for kk, vv in v.items()}


def _changed(a: dict, b: dict) -> set[str]:
    return {k for k in a if a[k] != b[k] and not k.startswith("train.")}


MAZE = defaults_for_kind("maze", 2)


@pytest.mark.parametrize("name, changed", [("ours", set()), ("-L_E", {"loss.eikonal"}), ("-L_TD", {"loss.td"}),
                                           ("-L_N", {"loss.normal"}), ("-L_C", {"loss.causality"}),
                                           ("IQE", {"model.metric"}), ("DN", {"model.metric"}),
                                           ("Euclidean", {"model.metric"}), ("ours w_N=1e-3", {"loss.w_normal"})])
def test_each_ablation_changes_one_setting_of_the_maze_defaults(name, changed):
    assert _changed(_flat(RunConfig.from_dict(VARIANTS[name], MAZE)), _flat(MAZE)) == changed


@pytest.mark.parametrize("stem, name", [("ours", "ours"), ("noE", "-L_E"), ("noTD", "-L_TD"), ("noN", "-L_N"),
                                        ("noC", "-L_C"), ("iqe", "IQE"), ("pqe", "PQE"), ("mrn", "MRN"),
                                        ("deepnorm", "DN"), ("euclidean", "Euclidean"), ("ntf", "NTF"),
                                        ("pntf", "P-NTF")])
def test_the_tables_run_configs_train_what_the_bench_names(stem, name):
    """Every setting agrees but the protocol's train block and NTF's anchor weight (the table's
    NTF runs anchor at 1.0, bench_maze's at ours' 0.25)."""
    doc = _flat(RunConfig.from_yaml(SETTINGS / f"{stem}.yaml", base=MAZE))
    bench = _flat(RunConfig.from_dict(VARIANTS[name], MAZE))
    assert _changed(doc, bench) == ({"roadmap.weight"} if stem in ("ntf", "pntf") else set())
