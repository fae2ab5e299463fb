"""scripts/bench_settings.py's setting parser: what a comparison runs must be what was asked."""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
from bench_settings import apply_settings  # noqa: E402

from ntrl_core.planners.mppi import MPPIConfig  # noqa: E402


def test_sets_typed_and_nested_fields():
    cfg = MPPIConfig()
    apply_settings(cfg, ["horizon=3", "noise=0.5", "rollout_fallback=false", "shortcut.random_passes=2",
                         "march.connect_samples=17"])
    assert cfg.horizon == 3 and isinstance(cfg.horizon, int)
    assert cfg.noise == 0.5
    assert cfg.rollout_fallback is False
    assert cfg.shortcut.random_passes == 2
    assert cfg.march.connect_samples == 17
    apply_settings(cfg, ["shortcut=none"])
    assert cfg.shortcut is None
    fresh = MPPIConfig()  # nested configs are per instance: the defaults are untouched
    assert fresh.shortcut.random_passes != 2 and fresh.march.connect_samples != 17


@pytest.mark.parametrize("bad", ["horizon", "nosuchfield=1", "nosuch.field=1", "horizon.x=1", "horizon=abc",
                                 "shortcut=3"])
def test_rejects_unknown_or_malformed(bad):
    with pytest.raises(SystemExit):
        apply_settings(MPPIConfig(), [bad])
