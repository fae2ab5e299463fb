"""Training: AdamW on the NTRL loss with the demo's loss normalisation and rollback,
a progress bar, a JSON-lines metrics log per epoch, and checkpoints."""
from __future__ import annotations

import copy
import json
import math
import os
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from torch.optim.swa_utils import AveragedModel
from tqdm.auto import tqdm

from .checkpoint import load_checkpoint, save_checkpoint
from .config import RunConfig
from .losses import SCHEDULED_LOSS_SETTINGS, Batch, mean_loss, ntrl_loss, roadmap_loss
from .model.timefield import TimeField
from .roadmap import make_roadmap
from .robot import Robot
from .speed import SpeedField


def configure_threads(threads: int | None) -> None:
    n = threads or os.cpu_count() or 1
    torch.set_num_threads(n)


def cosine_scale(frac: float, final_ratio: float) -> float:
    """The learning-rate factor at fraction ``frac`` in [0, 1] of a run: 1 down to final_ratio."""
    return final_ratio + (1 - final_ratio) * 0.5 * (1 + math.cos(math.pi * min(max(frac, 0.0), 1.0)))


def param_groups(model: TimeField, weight_decay: float) -> list[dict]:
    """AdamW's groups: grid tables without weight decay (a cell the batches rarely reach would
    otherwise decay towards zero between its updates), every other weight with it."""
    grid = [p for n, p in model.named_parameters() if n.startswith("grid.")]
    rest = [p for n, p in model.named_parameters() if not n.startswith("grid.")]
    groups = [{"params": rest, "weight_decay": weight_decay}]
    if grid:
        groups.append({"params": grid, "weight_decay": 0.0})
    return groups


def scheduled_value(frac: float, start: float, end: float | None) -> float:
    """A loss setting with an end value (the causality weight's lambda, L_E's or L_N's weight) at
    fraction ``frac`` of the run: start down (or up) to end along the learning rate's cosine; end None:
    start throughout."""
    if end is None:
        return start
    return end + (start - end) * 0.5 * (1 + math.cos(math.pi * min(max(frac, 0.0), 1.0)))


def speed_floor(frac: float, start: float | None, final: float, until: float) -> float:
    """The wall-speed continuation's floor at fraction ``frac`` of the run (0 = no floor):
    geometric from ``start`` to ``final`` (S*'s own minimum) over the first ``until`` share."""
    if start is None or frac >= until or start <= final:
        return 0.0
    return start * (final / start) ** (frac / until)


class FlooredSpeed:
    """S* raised to at least ``floor``: q (B, dof) -> (B,)."""

    def __init__(self, speed: Callable, floor: float) -> None:
        self.speed, self.floor = speed, floor

    def __call__(self, q: torch.Tensor) -> torch.Tensor:
        return self.speed(q).clamp_min(self.floor)


def _floored(batch: Batch, floor: float) -> Batch:
    return Batch(batch.qs, batch.qg, batch.ss.clamp_min(floor), batch.sg.clamp_min(floor), batch.ns, batch.ng)


def _as_list(x) -> list:
    return list(x) if isinstance(x, (list, tuple)) else [x]


def _held_out_loss(model: TimeField, vals: list[Batch], bounds, clouds, speeds, cfg: RunConfig,
                   input_grad: str) -> float:
    """The mean loss over every scene's pairs in ``vals`` (evaluated, not stepped)."""
    total = 0.0
    for val, (lower, upper), cl, sp in zip(vals, bounds, clouds, speeds):
        ctx = model.encode_cloud(cl) if cl is not None else None
        total += mean_loss(model, val, cfg.loss, lower, upper, ctx, sp, input_grad, cfg.train.batch_size)["loss"]
    return round(total / len(vals), 8)


class PairDraw:
    """Draws each step's pair indices: uniformly, or (priority > 0) partly by each pair's last loss.

    A drawn pair's score is its loss over its batch's mean, so scores recorded early, when every
    loss was larger, stay comparable with recent ones; pairs never drawn yet score 1 (average)."""

    def __init__(self, n: int, priority: float, uniform_share: float, gen: torch.Generator):
        self.n, self.priority, self.uniform_share, self.gen = n, priority, uniform_share, gen
        self.score = torch.ones(n) if priority > 0 else None

    def draw(self, k: int) -> torch.Tensor:
        """-> (k,) indices into the pairs (on the CPU)."""
        if self.score is None:
            return torch.randint(self.n, (k,), generator=self.gen)
        n_uniform = int(round(k * self.uniform_share))
        uniform = torch.randint(self.n, (n_uniform,), generator=self.gen)
        weighted = torch.multinomial(self.score.pow(self.priority), k - n_uniform, replacement=True,
                                     generator=self.gen)
        return torch.cat([uniform, weighted])

    def update(self, idx: torch.Tensor, per_pair: torch.Tensor) -> None:
        """Record the losses (k,) of the pairs ``idx`` (k,) just trained on."""
        if self.score is not None:
            loss = per_pair.detach().float().cpu()
            rel = loss / loss.nan_to_num(nan=0.0).mean().clamp_min(1e-20)
            # a non-finite loss (the step will be rolled back) must not poison the draw weights
            self.score[idx.cpu()] = rel.nan_to_num(nan=1.0, posinf=1e3).clamp(1e-6, 1e3)


def ema_avg_fn(decay: float) -> Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]:
    """train.ema_decay's update of the average after n earlier ones (n = epoch - 1): decay,
    warmed up as min(decay, (1 + n) / (10 + n)), so that a run of a few tens of epochs does not
    average in its first, far worse weights (a 20-epoch run remembers about its last three)."""

    def avg(averaged: torch.Tensor, current: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        d = min(decay, (1.0 + float(n)) / (10.0 + float(n)))
        return averaged * d + current * (1.0 - d)

    return avg


def train(
    robot: Robot | Sequence[Robot],
    samples: Batch | Sequence[Batch],
    cfg: RunConfig,
    out_dir: str | Path | None = None,
    evaluator: Callable[[TimeField], dict] | None = None,
    cloud: torch.Tensor | Sequence[torch.Tensor] | None = None,
    progress: bool = True,
    model: TimeField | None = None,
    speed: SpeedField | Sequence[SpeedField] | None = None,
) -> tuple[TimeField, list[dict]]:
    """Train a time field; returns (model, per-epoch log records).

    One scene: ``robot``, ``samples`` (and its obstacle ``cloud`` (N, dof) for a point-cloud
    model). Several scenes (the generalising model): equal-length lists of each; every step
    splits the batch evenly among the scenes, each conditioned on its own cloud.
    With out_dir: writes checkpoint.pt (best-so-far by evaluation, else the last epoch) and
    log.jsonl as it goes. ``evaluator(model)`` -> {"rel_error": ...} runs every eval_every epochs.
    With train.ema_decay > 0 the model evaluated, checkpointed and returned is the weights'
    moving average; the trained weights' own evaluation is logged with keys prefixed raw_, and
    their last state is written to checkpoint_raw.pt. With train.snapshots N (and out_dir) the
    trained weights of each of the last N epochs go to snapshots/eNNNN.pt.
    ``speed``: each scene's S* (loss.td_cost "path" evaluates it along the TD steps); None: built
    from cfg.speed and the robot's scene kind.
    cfg.roadmap.nodes > 0: each step also fits T to anchors from each scene's roadmap (roadmap.py;
    built before the first epoch, or read from the sample cache).
    """
    cfg.check()  # a config built in code, not loaded, has not been checked yet
    tc = cfg.train
    configure_threads(tc.threads)
    device = torch.device(tc.device)
    torch.manual_seed(tc.seed)
    robots, datas = _as_list(robot), [s.to(device) for s in _as_list(samples)]
    clouds = _as_list(cloud) if cloud is not None else [None] * len(robots)
    if not (len(robots) == len(datas) == len(clouds)) or not robots:
        raise ValueError("train: robots, samples and clouds must be lists of the same, non-zero length")
    if len(robots) > 1 and not cfg.model.point_cloud:
        raise ValueError("training on several scenes needs a point-cloud model (model.point_cloud: true)")
    if speed is None:
        speeds = [SpeedField(r, cfg.speed, getattr(getattr(r, "scene", None), "kind", "generic")) for r in robots]
    else:
        speeds = _as_list(speed)
    if len(speeds) != len(robots):
        raise ValueError("train: one speed field per scene")
    if tc.wall_speed_start is not None and not all(hasattr(sp, "s_min") for sp in speeds):
        raise ValueError("train.wall_speed_start needs speed fields that know their minimum (SpeedField.s_min)")
    model = (model or TimeField(robots[0].dof, cfg.model)).to(device)
    opt = torch.optim.AdamW(param_groups(model, tc.weight_decay), lr=tc.lr)
    # parameters only: the buffers (Fourier matrix, grid corners) never change, and are copied
    ema = AveragedModel(model, avg_fn=ema_avg_fn(tc.ema_decay)) if tc.ema_decay else None
    kept = model if ema is None else ema.module  # what is evaluated, saved and returned
    bounds = [(torch.as_tensor(r.lower, dtype=torch.float32, device=device),
               torch.as_tensor(r.upper, dtype=torch.float32, device=device)) for r in robots]
    clouds = [c.to(device) if c is not None else None for c in clouds]
    per_scene = max(1, tc.batch_size // len(robots))
    if tc.val_pairs:
        if any(len(d) <= tc.val_pairs for d in datas):
            raise ValueError(f"train.val_pairs ({tc.val_pairs}) must be below every scene's number of samples")
        # the last pairs of each scene's samples (already in random order) are never trained on
        vals = [d.rows(slice(len(d) - tc.val_pairs, None)) for d in datas]
        datas = [d.rows(slice(0, len(d) - tc.val_pairs)) for d in datas]
        # as many trained pairs, for a like-for-like comparison
        seen = [d.rows(slice(0, tc.val_pairs)) for d in datas]
    gen = torch.Generator(device="cpu").manual_seed(tc.seed)
    rc = cfg.roadmap
    if rc.nodes and not all(isinstance(sp, SpeedField) for sp in speeds):
        raise ValueError("roadmap anchors need SpeedField speeds (their edges are costed from the clearance)")
    # on the host: each step draws its anchors there and moves them
    roadmaps = ([make_roadmap(r, sp, rc, cfg.samples.cache_dir, cfg.samples.cache_max_mb, progress)
                 for r, sp in zip(robots, speeds, strict=True)] if rc.nodes else [None] * len(robots))
    draws = [PairDraw(len(d), tc.priority, tc.priority_uniform, gen) for d in datas]

    # compiling needs the tangent path: aot_autograd cannot trace a double backward (check())
    input_grad = tc.input_grad if tc.input_grad != "auto" else ("tangent" if tc.compile else "autograd")

    # the loss settings with an end value: passed in each epoch as 0-d tensors (by name, as
    # ntrl_loss takes them), so that a compiled loss is not recompiled as they change
    scheduled = [k for k in SCHEDULED_LOSS_SETTINGS if getattr(cfg.loss, k + "_end") is not None]

    def loss_fn(batch: Batch, lower, upper, ctx, sp, now: dict[str, torch.Tensor]):
        return ntrl_loss(model, batch, cfg.loss, lower, upper, ctx, sp, input_grad, per_pair=tc.priority > 0, **now)

    step_loss = torch.compile(loss_fn, dynamic=False) if tc.compile else loss_fn

    out = Path(out_dir) if out_dir else None
    log_f = None
    if out:
        out.mkdir(parents=True, exist_ok=True)
        log_f = open(out / "log.jsonl", "a", buffering=1)
        if tc.snapshots:
            # an earlier run's in the same folder would be read as this one's (epochs restart at 1)
            for f in (out / "snapshots").glob("e*.pt"):
                f.unlink()
    records: list[dict] = []
    history: deque = deque(maxlen=tc.rollback_keep)  # (loss, model state, optimiser state)
    prev_loss: float | None = None
    repeats = 0  # rollbacks in a row
    best_err = math.inf
    t0 = time.perf_counter()
    bar = tqdm(range(1, tc.epochs + 1), desc="train", disable=not progress, dynamic_ncols=True)
    try:
        for epoch in bar:
            model.train()
            # progress through the run: by epochs, or by the time budget if that ends it first
            frac = (epoch - 1) / max(tc.epochs - 1, 1)
            if tc.time_budget_s:
                frac = max(frac, (time.perf_counter() - t0) / tc.time_budget_s)
            if tc.lr_schedule == "cosine":
                scale = cosine_scale(frac, tc.lr_final_ratio)
                for group in opt.param_groups:
                    group["lr"] = tc.lr * scale
            now = {k: scheduled_value(frac, getattr(cfg.loss, k), getattr(cfg.loss, k + "_end")) for k in scheduled}
            now_t = {k: torch.tensor(v, device=device) for k, v in now.items()}
            floors = ([speed_floor(frac, tc.wall_speed_start, sp.s_min, tc.wall_speed_until) for sp in speeds]
                      if tc.wall_speed_start is not None else [0.0] * len(speeds))
            total, terms = 0.0, {}
            for _ in range(tc.steps_per_epoch):
                loss, parts = 0.0, {}
                for data, draw, (lower, upper), cl, sp, fl, rm in zip(datas, draws, bounds, clouds, speeds, floors,
                                                                      roadmaps):
                    idx = draw.draw(per_scene)
                    batch = data.rows(idx.to(device))
                    if fl > 0:
                        batch, sp = _floored(batch, fl), FlooredSpeed(sp, fl)
                    ctx = model.encode_cloud(cl) if cl is not None else None
                    s_loss, s_parts = step_loss(batch, lower, upper, ctx, sp, now_t)
                    if "per_pair" in s_parts:
                        draw.update(idx, s_parts.pop("per_pair"))
                    if rm is not None:
                        qa, qb, tg = rm.draw(rc.pairs, gen)
                        if len(tg):  # (a nearly disconnected roadmap may draw none)
                            lg = roadmap_loss(model, qa.to(device), qb.to(device), tg.to(device), ctx)
                            s_loss = s_loss + rc.weight * lg
                            s_parts["roadmap"] = lg.detach()
                    loss = loss + s_loss / len(datas)
                    for k, v in s_parts.items():
                        parts[k] = parts.get(k, 0.0) + v / len(datas)
                scaled = loss / prev_loss if (tc.normalise_loss and prev_loss) else loss
                opt.zero_grad(set_to_none=True)
                scaled.backward()
                opt.step()
                total += float(loss.detach())
                for k, v in parts.items():
                    terms[k] = terms.get(k, 0.0) + float(v) / tc.steps_per_epoch
            epoch_loss = total / tc.steps_per_epoch
            rolled = False
            stuck = tc.rollback_max_repeats and repeats >= tc.rollback_max_repeats
            if not math.isfinite(epoch_loss) or (
                tc.rollback and prev_loss is not None and epoch_loss > tc.rollback_ratio * prev_loss and history
                and not stuck
            ):
                # a loss spike usually means a bad step: go back to the best recent state
                best = min(history, key=lambda h: h[0])
                model.load_state_dict(best[1])
                opt.load_state_dict(best[2])
                epoch_loss, rolled = best[0], True
                repeats += 1
            else:
                repeats = 0
                history.append((epoch_loss, copy.deepcopy(model.state_dict()), copy.deepcopy(opt.state_dict())))
            prev_loss = epoch_loss
            if ema is not None:  # once an epoch, after the rollback: a spike is never averaged in
                ema.update_parameters(model)
            if out and tc.snapshots:
                # a window over the last N epochs, not the last N of tc.epochs: a run that its
                # time budget or target stops early would otherwise end with none
                snaps = out / "snapshots"
                snaps.mkdir(exist_ok=True)
                torch.save({k: v.detach().cpu() for k, v in model.state_dict().items()}, snaps / f"e{epoch:04d}.pt")
                (snaps / f"e{epoch - tc.snapshots:04d}.pt").unlink(missing_ok=True)
            rec = {"epoch": epoch, "loss": epoch_loss, "rolled_back": rolled,
                   **({"wall_speed_floor": round(max(floors), 6)} if tc.wall_speed_start is not None else {}),
                   **{k: round(v, 9) for k, v in now.items()},
                   "time_s": round(time.perf_counter() - t0, 3), **{k: round(v, 6) for k, v in terms.items()}}
            out_of_time = tc.time_budget_s is not None and time.perf_counter() - t0 > tc.time_budget_s
            last = epoch == tc.epochs or out_of_time
            # the epoch that ends the run is always evaluated, or its training would be thrown away
            if tc.val_pairs and (epoch % tc.eval_every == 0 or last):
                rec["val_loss"] = _held_out_loss(model, vals, bounds, clouds, speeds, cfg, input_grad)
                rec["seen_loss"] = _held_out_loss(model, seen, bounds, clouds, speeds, cfg, input_grad)
            if evaluator is not None and tc.eval_every and (epoch % tc.eval_every == 0 or last):
                model.eval()
                if ema is not None:
                    kept.eval()
                    rec.update({f"raw_{k}": v for k, v in evaluator(model).items()})
                rec.update(evaluator(kept))
                err = rec.get("rel_error", math.inf)
                if out and err < best_err:
                    best_err = err
                    save_checkpoint(out / "checkpoint.pt", kept, cfg.to_dict(), {"epoch": epoch, **rec})
            records.append(rec)
            if log_f:
                log_f.write(json.dumps(rec) + "\n")
            shown = {"loss": f"{epoch_loss:.3g}"}
            if "rel_error" in rec:
                shown["err"] = f"{rec['rel_error']:.3%}"
            bar.set_postfix(**shown)
            if tc.target_rel_error is not None and rec.get("rel_error", math.inf) <= tc.target_rel_error:
                break
            if out_of_time:
                break
    finally:
        if log_f:
            log_f.close()
    if out and ema is not None:  # the trained weights themselves, to resume from or compare
        save_checkpoint(out / "checkpoint_raw.pt", model, cfg.to_dict(),
                        {"epoch": records[-1]["epoch"] if records else 0, "weights": "trained, not averaged"})
    if out and math.isfinite(best_err):
        # hand back the best evaluated state, which is what the checkpoint holds
        model, _ = load_checkpoint(out / "checkpoint.pt", device=str(device))
    else:
        model = kept
        if out:
            save_checkpoint(out / "checkpoint.pt", model, cfg.to_dict(),
                            {"epoch": records[-1]["epoch"] if records else 0})
    model.eval()
    return model, records
