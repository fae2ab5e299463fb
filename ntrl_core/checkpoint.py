"""Checkpoints that load safely (weights only) and refuse anything else with a clear message."""
from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from .model.timefield import ModelConfig, TimeField

FORMAT = "ntrl-checkpoint-v1"


class CheckpointError(ValueError):
    """The checkpoint is missing, corrupt, or not an ntrl checkpoint."""


def save_checkpoint(path: str | Path, model: TimeField, run_config: dict[str, Any], extra: dict | None = None) -> None:
    """Write atomically: a reader never sees a half-written file."""
    path = Path(path)
    blob = {
        "format": FORMAT,
        "dof": model.dof,
        "run_config": run_config,
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "extra": extra or {},
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path, device: str = "cpu") -> tuple[TimeField, dict[str, Any]]:
    """-> (model in eval mode, the checkpoint dict without the weights)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        blob = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # noqa: BLE001 - junk bytes raise anything from struct.error to IndexError
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"checkpoint {path} is corrupt or not a torch file ({first[:160]})") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an ntrl checkpoint (expected format {FORMAT})")
    try:
        mcfg = ModelConfig(**blob["run_config"]["model"])
        model = TimeField(int(blob["dof"]), mcfg)
        model.load_state_dict(blob["state_dict"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:  # ValueError: settings the model refuses
        raise CheckpointError(f"checkpoint {path} does not match this version of ntrl: {str(e)[:200]}") from None
    meta = {k: v for k, v in blob.items() if k != "state_dict"}
    return model.to(device).eval(), meta


def model_settings_differ(meta: dict[str, Any], model_cfg: ModelConfig) -> list[str]:
    """Names of the model settings (the seed aside) in which a checkpoint (``meta`` as
    load_checkpoint returns it) differs from ``model_cfg``: its weights fit only when none do."""
    theirs, ours = meta["run_config"]["model"], asdict(model_cfg)
    return sorted(k for k in set(theirs) | set(ours) if k != "seed" and theirs.get(k) != ours.get(k))
