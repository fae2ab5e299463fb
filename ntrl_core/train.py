"""Training: AdamW on the NTRL loss with the demo's loss normalisation and rollback,
a progress bar, a JSON-lines metrics log per epoch, and checkpoints."""
from __future__ import annotations

import copy
import json
import math
import os
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import torch
from tqdm.auto import tqdm

from .checkpoint import save_checkpoint
from .config import RunConfig
from .losses import Batch, ntrl_loss
from .model.timefield import TimeField
from .robot import Robot


def configure_threads(threads: int | None) -> None:
    n = threads or os.cpu_count() or 1
    torch.set_num_threads(n)


def train(
    robot: Robot,
    samples: Batch,
    cfg: RunConfig,
    out_dir: str | Path | None = None,
    evaluator: Callable[[TimeField], dict] | None = None,
    cloud: torch.Tensor | None = None,
    progress: bool = True,
    model: TimeField | None = None,
) -> tuple[TimeField, list[dict]]:
    """Train a time field for ``robot`` on ``samples``; returns (model, per-epoch log records).

    With out_dir: writes checkpoint.pt (best-so-far by evaluation, else the last epoch) and
    log.jsonl as it goes. ``evaluator(model)`` -> {"rel_error": ...} runs every eval_every epochs.
    """
    tc = cfg.train
    configure_threads(tc.threads)
    device = torch.device(tc.device)
    torch.manual_seed(tc.seed)
    model = (model or TimeField(robot.dof, cfg.model)).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    if tc.lr_schedule not in ("cosine", "constant"):
        raise ValueError(f"lr_schedule must be 'cosine' or 'constant', got {tc.lr_schedule!r}")
    data = samples.to(device)
    n = data.qs.shape[0]
    lower = torch.as_tensor(robot.lower, dtype=torch.float32, device=device)
    upper = torch.as_tensor(robot.upper, dtype=torch.float32, device=device)
    cloud_t = cloud.to(device) if cloud is not None else None
    gen = torch.Generator(device="cpu").manual_seed(tc.seed)

    out = Path(out_dir) if out_dir else None
    log_f = None
    if out:
        out.mkdir(parents=True, exist_ok=True)
        log_f = open(out / "log.jsonl", "a", buffering=1)
    records: list[dict] = []
    history: deque = deque(maxlen=tc.rollback_keep)  # (loss, model state, optimiser state)
    prev_loss: float | None = None
    best_err = math.inf
    t0 = time.perf_counter()
    bar = tqdm(range(1, tc.epochs + 1), desc="train", disable=not progress, dynamic_ncols=True)
    try:
        for epoch in bar:
            model.train()
            if tc.lr_schedule == "cosine":
                frac = (epoch - 1) / max(tc.epochs - 1, 1)
                scale = tc.lr_final_ratio + (1 - tc.lr_final_ratio) * 0.5 * (1 + math.cos(math.pi * frac))
                for group in opt.param_groups:
                    group["lr"] = tc.lr * scale
            total, terms = 0.0, {}
            for _ in range(tc.steps_per_epoch):
                idx = torch.randint(n, (tc.batch_size,), generator=gen).to(device)
                batch = Batch(data.qs[idx], data.qg[idx], data.ss[idx], data.sg[idx], data.ns[idx], data.ng[idx])
                ctx = model.encode_cloud(cloud_t) if cloud_t is not None else None
                loss, parts = ntrl_loss(model, batch, cfg.loss, lower, upper, ctx)
                scaled = loss / prev_loss if (tc.normalise_loss and prev_loss) else loss
                opt.zero_grad(set_to_none=True)
                scaled.backward()
                opt.step()
                total += float(loss.detach())
                for k, v in parts.items():
                    terms[k] = terms.get(k, 0.0) + float(v) / tc.steps_per_epoch
            epoch_loss = total / tc.steps_per_epoch
            rolled = False
            if not math.isfinite(epoch_loss) or (
                tc.rollback and prev_loss is not None and epoch_loss > tc.rollback_ratio * prev_loss and history
            ):
                # a loss spike usually means a bad step: go back to the best recent state
                best = min(history, key=lambda h: h[0])
                model.load_state_dict(best[1])
                opt.load_state_dict(best[2])
                epoch_loss, rolled = best[0], True
            else:
                history.append((epoch_loss, copy.deepcopy(model.state_dict()), copy.deepcopy(opt.state_dict())))
            prev_loss = epoch_loss
            rec = {"epoch": epoch, "loss": epoch_loss, "rolled_back": rolled,
                   "time_s": round(time.perf_counter() - t0, 3), **{k: round(v, 6) for k, v in terms.items()}}
            if evaluator is not None and tc.eval_every and (epoch % tc.eval_every == 0 or epoch == tc.epochs):
                model.eval()
                rec.update(evaluator(model))
                err = rec.get("rel_error", math.inf)
                if out and err < best_err:
                    best_err = err
                    save_checkpoint(out / "checkpoint.pt", model, cfg.to_dict(), {"epoch": epoch, **rec})
            records.append(rec)
            if log_f:
                log_f.write(json.dumps(rec) + "\n")
            shown = {"loss": f"{epoch_loss:.3g}"}
            if "rel_error" in rec:
                shown["err"] = f"{rec['rel_error']:.3%}"
            bar.set_postfix(**shown)
            if tc.target_rel_error is not None and rec.get("rel_error", math.inf) <= tc.target_rel_error:
                break
            if tc.time_budget_s is not None and time.perf_counter() - t0 > tc.time_budget_s:
                break
    finally:
        if log_f:
            log_f.close()
    if out and not (out / "checkpoint.pt").exists() or (out and not math.isfinite(best_err)):
        save_checkpoint(out / "checkpoint.pt", model, cfg.to_dict(), {"epoch": records[-1]["epoch"] if records else 0})
    if out and math.isfinite(best_err):
        # hand back the best evaluated state, which is what the checkpoint holds
        from .checkpoint import load_checkpoint

        model, _ = load_checkpoint(out / "checkpoint.pt", device=str(device))
    model.eval()
    return model, records
