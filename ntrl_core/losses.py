"""The NTRL losses: Eikonal L_E, temporal difference L_TD, normal alignment L_N, the causality
weight L_C, and the P-NTFields viscosity term; each switchable for ablations.

L = mean_batch[(w_E L_E + w_TD L_TD + w_N L_N) * exp(-lambda_C T)]
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from .model.timefield import TimeField


@dataclass
class Batch:
    """Training pairs with precomputed ground truth. Shapes: q (B, dof), s (B,), n (B, dof)."""

    qs: Tensor
    qg: Tensor
    ss: Tensor  # S*(q_s)
    sg: Tensor  # S*(q_g)
    ns: Tensor  # unit clearance normal at q_s
    ng: Tensor

    def to(self, device: torch.device | str) -> Batch:
        return Batch(*(getattr(self, k).to(device) for k in ("qs", "qg", "ss", "sg", "ns", "ng")))

    def rows(self, idx) -> Batch:
        """The pairs at ``idx`` (an index tensor or a slice)."""
        return Batch(*(getattr(self, k)[idx] for k in ("qs", "qg", "ss", "sg", "ns", "ng")))

    def __len__(self) -> int:
        return self.qs.shape[0]


#: the LossConfig settings that may follow the learning rate's cosine to a ``NAME_end`` value
#: (train.py), and that ntrl_loss takes as keyword arguments of the same names
SCHEDULED_LOSS_SETTINGS = ("lambda_c", "w_eikonal", "w_normal", "w_td")


@dataclass
class LossConfig:
    eikonal: bool = True
    td: bool = True
    normal: bool = True
    causality: bool = True
    w_eikonal: float = 1e-2
    #: L_E's weight at the end of a training run: it goes from w_eikonal to this along the
    #: learning rate's cosine (train.py), so that the early epochs keep the field free of
    #: spurious minima and the late ones fit the anchors and TD targets. None: constant
    w_eikonal_end: float | None = None
    w_td: float = 1e-3
    #: L_TD's weight at the end of a training run, along the same cosine: without anchors the
    #: squared TD residual first lifts the field towards the truth, then past it (a step along
    #: the current -grad T costs at least what it saves in the true field, so the backup is
    #: biased up wherever that direction is off); eased to 0 it kept the lift (the mazes at
    #: 0.45-0.92x -L_TD's error after 250 epochs, where the constant weight ended at 1.8-3.0x
    #: it; docs/RESULTS.md 3ao). With anchors, which hold the far levels up, it was no better
    #: than constant, so the mazes keep None (constant)
    w_td_end: float | None = None
    w_normal: float = 1e-3
    #: L_N's weight at the end of a training run, along the same cosine as w_eikonal_end: the
    #: paper's case for the term is an early one (a prior against shortcuts through walls before
    #: T has taken shape). On the mazes, eased to 0 it did what -L_N does, within the seeds'
    #: noise (docs/RESULTS.md 3aa), so it is off by default. None: constant
    w_normal_end: float | None = None
    lambda_c: float = 0.5
    #: the causality weight's lambda at the end of a training run: lambda goes from lambda_c to
    #: this along the learning rate's cosine (train.py), so that the far pairs, which the weight
    #: discounts by exp(-lambda T), count in full once the near levels are set. None: constant
    lambda_c_end: float | None = None
    #: divide the causality weights by their batch mean, so that they reorder the pairs (the near
    #: first) without scaling the paper's terms down against the roadmap anchors, which they do
    #: not weigh: by ~0.5 in maze_a and maze_b, ~0.7 in the more open maze_c (mean T 1.5 / 0.77)
    causality_mean_one: bool = False
    td_step: float = 0.02  # unit lengths (arms: 0.005)
    #: the TD step's cost: "start" charges h / S*(q), the speed where the step begins (the demo);
    #: "path" charges h times the trapezoid mean of 1 / S* at td_points points along the step, so
    #: a step into or across a wall thinner than h pays for it (needs ntrl_loss's ``speed``)
    td_cost: str = "start"
    td_points: int = 3
    #: P-NTFields viscosity epsilon (0 = off): S* (|grad T| - eps Lap T) = 1
    viscosity: float = 0.0
    #: L_SC, a penalty on convex kinks: w_semiconcave * relu(D2 / h - semiconcave_tol)^2 at each
    #: end, D2 = T(q + h v) + T(q - h v) - 2 T(q) along a random unit v, h = semiconcave_step,
    #: where S* = 1 at all three points. The true field is semiconcave there (D2 <= h^2 / r, r
    #: the distance to the corner its geodesic wraps); spurious valleys, the low-loss wrong
    #: fields' signature, are convex kinks with D2 ~ h |grad T| (docs/RESULTS.md 3l). Needs the
    #: speed field (ntrl_loss(..., speed=...)). Off by default until measured
    semiconcave: bool = False
    w_semiconcave: float = 0.1
    semiconcave_tol: float = 0.3
    semiconcave_step: float = 0.01
    #: the normal term's weight is (normal_offset - S*): 1.001 in the demo, so it never vanishes
    normal_offset: float = 1.001
    #: L_R, an n-step TD along the current policy (0 = off): from each end of the first
    #: rollout_share of the batch, rollout_steps steps of rollout_step (None: td_step) down
    #: -grad T, each costed as the TD step is (td_cost), stopping before the other end; the
    #: target is the summed cost plus T at the last state, detached. In a spurious valley the
    #: rollout stalls while its cost grows, so the term lifts T wherever its descent reaches a
    #: valley within the horizon; a region's level is tied to states n steps away, not one
    rollout_steps: int = 0
    rollout_step: float | None = None
    rollout_share: float = 0.25
    w_rollout: float = 3e-3
    #: the rollout residual r's penalty: r^2 up to |r| = rollout_huber, linear beyond (a rollout
    #: that clips a wall's slow band runs up a large cost, and squared it would dominate); None: r^2
    rollout_huber: float | None = None
    #: charge only rollouts that stalled: still going after rollout_steps steps, yet less than
    #: half their path length from where they began (they folded back: a valley's floor). A
    #: greedy path on an imperfect field is slower than the geodesic, so every target is biased
    #: upwards (docs/RESULTS.md 3m); a stall is what only a spurious minimum makes
    rollout_stalls_only: bool = False


def _second_differences(model: TimeField, qs: Tensor, qg: Tensor, fs: Tensor, fg: Tensor, t: Tensor, ctx,
                        h: float, memo: dict | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Central second differences of T along one random unit direction per sample and end:
    -> (D2 in q_s (B,), D2 in q_g (B,), the four shifted ends (4B, dof): q_s + h v, q_s - h v,
    q_g + h v', q_g - h v'). D2 = T(q + h v) + T(q - h v) - 2 T(q). fs, fg, t: the batch's
    embeddings and T, reused: only the four shifted ends are embedded (4B points, where
    evaluating T at each shifted pair took 12B). memo: one loss evaluation's results by h, so
    that the viscosity and semiconcavity terms at the same step embed the shifted ends once."""
    if memo is not None and h in memo:
        return memo[h]
    vs = torch.randn_like(qs)
    vs = vs / vs.norm(dim=-1, keepdim=True)
    vg = torch.randn_like(qg)
    vg = vg / vg.norm(dim=-1, keepdim=True)
    moved = torch.cat([qs + h * vs, qs - h * vs, qg + h * vg, qg - h * vg])
    f = model.embed(moved, ctx)
    sp, sm, gp, gm = moved.split(qs.shape[0])
    fsp, fsm, fgp, fgm = f.split(qs.shape[0])
    d2_s = model.time_from_embeddings(sp, qg, fsp, fg) + model.time_from_embeddings(sm, qg, fsm, fg) - 2 * t
    d2_g = model.time_from_embeddings(qs, gp, fs, fgp) + model.time_from_embeddings(qs, gm, fs, fgm) - 2 * t
    if memo is not None:
        memo[h] = (d2_s, d2_g, moved)
    return d2_s, d2_g, moved


def _laplacians_fd(model: TimeField, qs: Tensor, qg: Tensor, fs: Tensor, fg: Tensor, t: Tensor, ctx,
                   h: float = 1e-2, memo: dict | None = None) -> tuple[Tensor, Tensor]:
    """Unbiased (Hutchinson) finite-difference Laplacians of T in q_s and in q_g: dof * v^T H v
    along one random unit direction v per sample and end."""
    d2_s, d2_g, _ = _second_differences(model, qs, qg, fs, fg, t, ctx, h, memo)
    return qs.shape[1] * d2_s / (h * h), qs.shape[1] * d2_g / (h * h)


def _step_cost(q: Tensor, q1: Tensor, s0: Tensor, h: float | Tensor, cfg: LossConfig,
               speed: Callable[[Tensor], Tensor] | None, with_end_speed: bool = False
               ) -> Tensor | tuple[Tensor, Tensor]:
    """Travel time of the TD step q -> q1 (B, dof) of length h (a float, or (B,)), where
    S*(q) = s0 (B,). -> (B,); with_end_speed: (cost (B,), S*(q1) (B,))."""
    if cfg.td_cost == "start":
        if with_end_speed:
            return h / s0, speed(q1)
        return h / s0
    if cfg.td_cost != "path":
        raise ValueError(f"loss.td_cost must be 'start' or 'path', got {cfg.td_cost!r}")
    if speed is None:
        raise ValueError("loss.td_cost 'path' needs the speed field (ntrl_loss(..., speed=...))")
    n = max(int(cfg.td_points), 2)
    t = torch.linspace(0.0, 1.0, n, dtype=q.dtype, device=q.device)[1:]  # t = 0 is s0
    pts = q[None] + t[:, None, None] * (q1 - q)[None]  # (n - 1, B, dof)
    inv = 1.0 / speed(pts.reshape(-1, q.shape[-1])).reshape(n - 1, -1)
    # the trapezoid rule over the n points, the first of them 1 / s0
    cost = h * (0.5 / s0 + inv[:-1].sum(0) + 0.5 * inv[-1]) / (n - 1)
    return (cost, 1.0 / inv[-1]) if with_end_speed else cost


def _rollout_target(model: TimeField, q: Tensor, other: Tensor, f_other: Tensor, t0: Tensor, g0: Tensor,
                    s0: Tensor, end: str, cfg: LossConfig, lower: Tensor, upper: Tensor, ctx,
                    speed: Callable[[Tensor], Tensor]) -> tuple[Tensor, Tensor]:
    """The n-step TD target (B,) from the moving end q (B, dof), where T = t0, its gradient g0
    and S* = s0 are known: summed step costs down -grad T plus T at the last state; and which
    rollouts stalled (B,) bool (see LossConfig.rollout_stalls_only)."""
    h = cfg.rollout_step if cfg.rollout_step is not None else cfg.td_step
    acc = torch.zeros_like(t0)
    q_start = q
    active = torch.ones_like(t0, dtype=torch.bool)
    t, g, s = t0, g0, s0
    for k in range(cfg.rollout_steps):
        if k > 0:
            t, g = (x.detach() for x in model.time_grad_one_end(q, other, f_other, end, ctx))
        q1 = torch.clamp(q - h * g / g.norm(dim=-1, keepdim=True).clamp_min(1e-8), lower, upper)
        # the step's own length: a step clamped at the bounds is shorter than h
        cost, s1 = _step_cost(q, q1, s, (q1 - q).norm(dim=-1), cfg, speed, with_end_speed=True)
        # stop before the other end: a step that would overshoot it teaches nothing sound
        active = active & (t > cost)
        acc = acc + torch.where(active, cost, torch.zeros_like(cost))
        q = torch.where(active[:, None], q1, q)
        s = torch.where(active, s1, s)
    f = model.embed(q, ctx)
    t_end = model.time_from_embeddings(q, other, f, f_other) if end == "s" else \
        model.time_from_embeddings(other, q, f_other, f)
    stalled = active & ((q - q_start).norm(dim=-1) < 0.5 * h * cfg.rollout_steps)
    return acc + t_end, stalled


def _penalty(r: Tensor, huber: float | None) -> Tensor:
    """r^2, or Huber's penalty scaled to match it: r^2 up to |r| = huber, 2 huber |r| - huber^2 beyond."""
    if huber is None:
        return r**2
    a = r.abs()
    return torch.where(a <= huber, r**2, 2 * huber * a - huber**2)


def ntrl_loss(model: TimeField, batch: Batch, cfg: LossConfig, lower: Tensor, upper: Tensor,
              ctx: Tensor | None = None, speed: Callable[[Tensor], Tensor] | None = None,
              input_grad: str = "tangent", per_pair: bool = False, lambda_c: float | Tensor | None = None,
              w_eikonal: float | Tensor | None = None, w_normal: float | Tensor | None = None,
              w_td: float | Tensor | None = None) -> tuple[Tensor, dict[str, Tensor]]:
    """-> (scalar loss, per-term detached means for logging: tensors, so no sync here).
    per_pair: the logs also hold "per_pair", each pair's detached loss (B,).
    lambda_c: the causality weight's lambda now (a 0-d tensor, so that a compiled loss is not
    recompiled as it changes); None: cfg.lambda_c. w_eikonal, w_normal, w_td: L_E's, L_N's and
    L_TD's weights now, likewise; None: cfg.w_eikonal, cfg.w_normal, cfg.w_td.

    lower/upper: (dof,) unit bounds. speed: q (N, dof) -> S*(q) (N,), for td_cost "path".
    input_grad: "tangent" (forward tangents) or "autograd" (double backward) for grad_q T."""
    if input_grad == "autograd":
        t, gs, gg, fs, fg = model.time_and_grad_autograd(batch.qs, batch.qg, ctx, with_embeddings=True)
    elif input_grad == "tangent":
        t, gs, gg, fs, fg = model.time_grad_embed(batch.qs, batch.qg, ctx)
    else:
        raise ValueError(f"input_grad must be 'tangent' or 'autograd', got {input_grad!r}")
    zero = torch.zeros_like(t)
    total = zero
    parts: dict[str, Tensor] = {}
    ngs, ngg = gs.norm(dim=-1), gg.norm(dim=-1)
    second: dict = {}  # second differences by step, shared by the viscosity and semiconcavity terms

    if cfg.eikonal:
        if cfg.viscosity > 0:
            lap_s, lap_g = _laplacians_fd(model, batch.qs, batch.qg, fs, fg, t, ctx, memo=second)
            es = (batch.ss * (ngs - cfg.viscosity * lap_s)).clamp_min(1e-8)
            eg = (batch.sg * (ngg - cfg.viscosity * lap_g)).clamp_min(1e-8)
        else:
            es, eg = batch.ss * ngs, batch.sg * ngg
        le = (torch.sqrt(es + 1e-12) - 1) ** 2 + (torch.sqrt(eg + 1e-12) - 1) ** 2
        parts["eikonal"] = le
        total = total + (cfg.w_eikonal if w_eikonal is None else w_eikonal) * le

    if cfg.td:
        h = cfg.td_step
        with torch.no_grad():
            # one step of length h along the current optimal policy u* = -grad T / |grad T|
            qs1 = torch.clamp(batch.qs - h * gs / ngs.clamp_min(1e-8)[:, None], lower, upper)
            qg1 = torch.clamp(batch.qg - h * gg / ngg.clamp_min(1e-8)[:, None], lower, upper)
            b = t.shape[0]
            f1 = model.embed(torch.cat([qs1, qg1]), ctx)
            ts1 = model.time_from_embeddings(qs1, batch.qg, f1[:b], fg.detach())
            tg1 = model.time_from_embeddings(batch.qs, qg1, fs.detach(), f1[b:])
            # both ends in one call: for "path" that is one clearance evaluation per step;
            # each step costs its own length, since one clamped at the bounds is shorter than h
            q0, q1 = torch.cat([batch.qs, batch.qg]), torch.cat([qs1, qg1])
            cost_s, cost_g = _step_cost(q0, q1, torch.cat([batch.ss, batch.sg]), (q1 - q0).norm(dim=-1),
                                        cfg, speed).split(b)
            # a step that would overshoot the other end teaches nothing sound
            ms, mg = (t > cost_s).float(), (t > cost_g).float()
        ltd = ms * (t - cost_s - ts1) ** 2 + mg * (t - cost_g - tg1) ** 2
        parts["td"] = ltd
        total = total + (cfg.w_td if w_td is None else w_td) * ltd

    if cfg.rollout_steps > 0:
        if speed is None:
            raise ValueError("loss.rollout_steps needs the speed field (ntrl_loss(..., speed=...))")
        m = max(1, int(round(cfg.rollout_share * t.shape[0])))
        with torch.no_grad():
            qs_, qg_, t_ = batch.qs[:m], batch.qg[:m], t[:m].detach()
            tgt_s, stall_s = _rollout_target(model, qs_, qg_, fg[:m].detach(), t_, gs[:m].detach(), batch.ss[:m],
                                             "s", cfg, lower, upper, ctx, speed)
            tgt_g, stall_g = _rollout_target(model, qg_, qs_, fs[:m].detach(), t_, gg[:m].detach(), batch.sg[:m],
                                             "g", cfg, lower, upper, ctx, speed)
        pen_s, pen_g = _penalty(t[:m] - tgt_s, cfg.rollout_huber), _penalty(t[:m] - tgt_g, cfg.rollout_huber)
        if cfg.rollout_stalls_only:
            pen_s, pen_g = pen_s * stall_s, pen_g * stall_g
        lr = torch.cat([pen_s + pen_g, zero[m:]])
        parts["rollout"] = lr[:m]
        total = total + cfg.w_rollout * lr

    if cfg.normal:
        ln = (cfg.normal_offset - batch.ss) * ((batch.ss[:, None] * gs + batch.ns) ** 2).sum(-1) + (
            cfg.normal_offset - batch.sg
        ) * ((batch.sg[:, None] * gg + batch.ng) ** 2).sum(-1)
        parts["normal"] = ln
        total = total + (cfg.w_normal if w_normal is None else w_normal) * ln

    if cfg.semiconcave:
        if speed is None:
            raise ValueError("loss.semiconcave needs the speed field (ntrl_loss(..., speed=...))")
        h = cfg.semiconcave_step
        d2_s, d2_g, moved = _second_differences(model, batch.qs, batch.qg, fs, fg, t, ctx, h, second)
        with torch.no_grad():
            fast = speed(moved).reshape(4, -1) >= 1.0 - 1e-6
            fast_s = fast[0] & fast[1] & (batch.ss >= 1.0 - 1e-6)
            fast_g = fast[2] & fast[3] & (batch.sg >= 1.0 - 1e-6)
        tol = cfg.semiconcave_tol
        lsc = (fast_s * torch.relu(d2_s / h - tol) ** 2 + fast_g * torch.relu(d2_g / h - tol) ** 2)
        parts["semiconcave"] = lsc
        total = total + cfg.w_semiconcave * lsc

    if cfg.causality:
        # a weight, not a target: without the detach the optimiser would just inflate T
        lam = cfg.lambda_c if lambda_c is None else lambda_c
        w = torch.exp(-lam * t.detach())
        total = total * (w / w.mean() if cfg.causality_mean_one else w)

    logs = {k: v.detach().mean() for k, v in parts.items()}
    logs["T_mean"] = t.detach().mean()
    if per_pair:
        logs["per_pair"] = total.detach()
    return total.mean(), logs


def roadmap_loss(model: TimeField, qa: Tensor, qb: Tensor, t_graph: Tensor, ctx: Tensor | None = None) -> Tensor:
    """L_G = mean (T(qa, qb) - T_G)^2 over roadmap anchors: qa, qb (K, dof), T_G (K,)
    (roadmap.py). No causality weight: the anchors' point is to fix the far levels."""
    return (model(qa, qb, ctx) - t_graph).square().mean()


def mean_loss(model: TimeField, batch: Batch, cfg: LossConfig, lower: Tensor, upper: Tensor,
              ctx: Tensor | None = None, speed: Callable[[Tensor], Tensor] | None = None,
              input_grad: str = "autograd", chunk: int = 2000) -> dict[str, float]:
    """ntrl_loss over all of ``batch`` in chunks, for evaluation (nothing is stepped):
    {"loss": the mean loss, and each term's mean as ntrl_loss logs it}."""
    sums: dict[str, float] = {}
    for i in range(0, len(batch), chunk):
        part = batch.rows(slice(i, i + chunk))
        loss, terms = ntrl_loss(model, part, cfg, lower, upper, ctx, speed, input_grad)
        for k, v in {"loss": loss, **terms}.items():
            sums[k] = sums.get(k, 0.0) + float(v.detach()) * len(part)
    return {k: v / len(batch) for k, v in sums.items()}
