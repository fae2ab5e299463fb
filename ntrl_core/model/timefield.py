"""The time field T(q_s, q_g): metric models D(f(q_s), f(q_g)) and the NTFields factorised model.

f = final linear o PirateNet trunk o [cross attention with cloud tokens] o Fourier features.
``time_and_grad`` returns T and both input gradients from one tangent-carrying forward pass
(no double backward), keeping the graph for the loss's ordinary backward. It needs T's gradient
in the embeddings, which ``embedding_grad`` gives in closed form for the L1-of-L-infinity and
Euclidean metrics and NTFields' head (``closed_form``); the other metrics take it by autograd.
"""
from __future__ import annotations

import contextlib
import copy
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from .encoder import CrossAttention, PointCloudEncoder
from .fourier import FourierFeatures
from .grid import GridFeatures
from .metrics import make_metric
from .pirate import PirateTrunk


@dataclass
class ModelConfig:
    #: "metric": T = D(f(q_s), f(q_g)); "ntf": NTFields' T = |q_s - q_g| / tau(q_s, q_g)
    kind: str = "metric"
    metric: str = "l1linf"  # l1linf | euclidean | iqe | pqe | mrn | deepnorm
    n_freq: int = 128
    sigma: float = 1.0
    truncate: float | None = 2.0
    #: > 0: the last high_share of the Fourier frequencies are drawn at this scale instead of
    #: sigma (multi-scale features; 0: one scale, the paper's)
    sigma_high: float = 0.0
    high_share: float = 0.25
    #: > 0: learned multi-resolution grid features (model/grid.py) beside the Fourier features,
    #: grid_levels tables from grid_min_res to grid_max_res cells a side, grid_features each;
    #: 0: Fourier features only, the paper's. The planners' numpy copy mirrors them too
    grid_levels: int = 0
    grid_features: int = 2
    grid_min_res: int = 16
    grid_max_res: int = 256
    grid_table_size: int = 2 ** 18
    width: int = 256
    blocks: int = 2
    latent: int = 256  # a x b = 16 x 16
    scale: float = 0.2  # c: 0.2 point robots, 0.1 arms
    #: k of the L1-of-L-infinity metric's soft maximum, (logsumexp(k d) - ln b) / k: the demo's 10
    sharpness: float = 10.0
    #: the L1-of-L-infinity metric's groups a, of latent / a entries each; None: a = sqrt(latent),
    #: the paper's 16 x 16. Fewer, longer groups make it more of a maximum, more groups more of
    #: an L1 sum. IQE and PQE keep their square split
    groups: int | None = None
    #: T = |q_s - q_g| + D(f(q_s), f(q_g)): the exact lower bound (speed <= 1) built in, D learns
    #: the excess; a sum of metrics is a metric. Off by default until measured (docs/RESULTS.md).
    euclidean_prior: bool = False
    #: condition on an obstacle point cloud (the paper's generalising model)
    point_cloud: bool = False
    tokens: int = 64
    token_dim: int = 128
    heads: int = 4
    seed: int = 0


class TimeField(nn.Module):
    """T(q_s, q_g) in unit coordinates. q: (B, dof). ``ctx`` = cloud tokens (M, C) or None."""

    def __init__(self, dof: int, cfg: ModelConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or ModelConfig()
        self.dof = dof
        torch.manual_seed(cfg.seed)  # weight init; the Fourier matrix has its own generator
        self.fourier = FourierFeatures(dof, cfg.n_freq, cfg.sigma, cfg.truncate, seed=cfg.seed,
                                       sigma_high=cfg.sigma_high, high_share=cfg.high_share)
        self.grid = GridFeatures(dof, cfg.grid_levels, cfg.grid_features, cfg.grid_min_res, cfg.grid_max_res,
                                 cfg.grid_table_size, seed=cfg.seed) if cfg.grid_levels else None
        fin = self.fourier.out_dim + (self.grid.out_dim if self.grid is not None else 0)
        self.encoder = PointCloudEncoder(dof, cfg.tokens, token_dim=cfg.token_dim) if cfg.point_cloud else None
        self.attention = CrossAttention(fin, cfg.token_dim, cfg.heads) if cfg.point_cloud else None
        self.trunk = PirateTrunk(fin, cfg.width, cfg.blocks, cfg.latent)
        if cfg.kind == "metric":
            self.metric = make_metric(cfg.metric, cfg.latent, cfg.scale, cfg.sharpness, cfg.groups)
            self.tau = None
        elif cfg.kind == "ntf":
            if cfg.euclidean_prior:  # T = |q_s - q_g| / tau has the straight line in it already
                raise ValueError("model.euclidean_prior is for metric models, not kind 'ntf'")
            self.metric = None
            self.tau = nn.Sequential(nn.Linear(2 * cfg.latent, cfg.width), nn.SiLU(), nn.Linear(cfg.width, 1))
        else:
            raise ValueError(f"unknown model kind {cfg.kind!r} (metric | ntf)")

    # --- context --------------------------------------------------------------------------
    def encode_cloud(self, cloud: Tensor | None) -> Tensor | None:
        """cloud: (N, dof) unit coords -> tokens (M, C); None for unconditioned models."""
        if self.encoder is None:
            return None
        if cloud is None:
            raise ValueError("this model is conditioned on a point cloud: pass one")
        return self.encoder(cloud)

    # --- embedding ------------------------------------------------------------------------
    def embed(self, q: Tensor, ctx: Tensor | None = None) -> Tensor:
        """q: (B, dof) -> f(q): (B, latent)."""
        x = self.fourier(q)
        if self.grid is not None:
            x = torch.cat([x, self.grid(q)], dim=-1)
        if self.attention is not None:
            x = self.attention(x, ctx)
        return self.trunk(x)

    def embed_tangent(self, q: Tensor, ctx: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """q: (B, dof) -> (f (B, latent), df/dq (B, dof, latent))."""
        x, tx = self.fourier.forward_tangent(q)
        if self.grid is not None:
            xg, txg = self.grid.forward_tangent(q)
            x, tx = torch.cat([x, xg], dim=-1), torch.cat([tx, txg], dim=-1)
        if self.attention is not None:
            x, tx = self.attention.forward_tangent(x, tx, ctx)
        return self.trunk.forward_tangent(x, tx)

    # --- time -----------------------------------------------------------------------------
    def time_from_embeddings(self, qs: Tensor, qg: Tensor, fs: Tensor, fg: Tensor) -> Tensor:
        """(..., dof) configurations and their (..., latent) embeddings -> T (...)."""
        if self.metric is not None:
            t = self.metric(fs, fg)
            if self.cfg.euclidean_prior:
                t = t + torch.sqrt(((qs - qg) ** 2).sum(-1) + 1e-12)
            return t
        sym = torch.cat([torch.maximum(fs, fg), torch.minimum(fs, fg)], dim=-1)
        tau = torch.sigmoid(self.tau(sym).squeeze(-1)).clamp_min(1e-4)
        dist = torch.sqrt(((qs - qg) ** 2).sum(-1) + 1e-8)
        return dist / tau

    def forward(self, qs: Tensor, qg: Tensor, ctx: Tensor | None = None) -> Tensor:
        """qs, qg: (B, dof) -> T: (B,)."""
        f = self.embed(torch.cat([qs, qg]), ctx)
        b = qs.shape[0]
        return self.time_from_embeddings(qs, qg, f[:b], f[b:])

    @property
    def closed_form(self) -> bool:
        """T's gradient in the embeddings has a closed form (embedding_grad)."""
        return self.metric is None or hasattr(self.metric, "analytic_grad")

    def embedding_grad(self, qs: Tensor, qg: Tensor, fs: Tensor, fg: Tensor
                       ) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        """For closed_form models: (B, dof) configurations, (B, latent) embeddings -> (T (B,),
        dT/df_s, dT/df_g (B, latent), dT/dq_s through the configurations directly (B, dof), or
        None where T depends on them only through the embeddings; dT/dq_g's is its negative).
        The direct part is the Euclidean prior's for a metric model with one, NTF's distance."""
        if self.metric is not None:
            t, gx, gy = self.metric.analytic_grad(fs, fg)
            if not self.cfg.euclidean_prior:
                return t, gx, gy, None
            t, gq = self._prior(qs, qg, t)
            return t, gx, gy, gq
        # NTFields: T = |q_s - q_g| / tau, tau = sigmoid(w2 . silu(W1 [max(fs, fg), min(fs, fg)]))
        lin1, lin2 = self.tau[0], self.tau[2]
        h = lin1(torch.cat([torch.maximum(fs, fg), torch.minimum(fs, fg)], dim=-1))
        s = torch.sigmoid(lin2(torch.nn.functional.silu(h)).squeeze(-1))
        tau = s.clamp_min(1e-4)
        d = qs - qg
        dist = torch.sqrt((d * d).sum(-1) + 1e-8)
        t = dist / tau
        dz = -t / tau * s * (1 - s) * (s >= 1e-4)  # dT/d(the logit)
        sh = torch.sigmoid(h)
        dsym = (dz[..., None] * lin2.weight[0] * sh * (1 + h * (1 - sh))) @ lin1.weight  # (B, 2 latent)
        g_max, g_min = dsym.chunk(2, dim=-1)
        # max and min split a tie's gradient evenly, as torch's autograd does
        w = (fs > fg).to(fs.dtype) + 0.5 * (fs == fg).to(fs.dtype)
        return t, w * g_max + (1 - w) * g_min, (1 - w) * g_max + w * g_min, d / (dist * tau)[..., None]

    def time_and_grad(self, qs: Tensor, qg: Tensor, ctx: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """-> (T (B,), dT/dq_s (B, dof), dT/dq_g (B, dof)); differentiable w.r.t. the weights."""
        return self.time_grad_embed(qs, qg, ctx)[:3]

    def time_grad_embed(self, qs: Tensor, qg: Tensor, ctx: Tensor | None = None
                        ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """-> (T, dT/dq_s, dT/dq_g, f(q_s), f(q_g)): the gradients from one tangent-carrying pass."""
        b = qs.shape[0]
        f, tf = self.embed_tangent(torch.cat([qs, qg]), ctx)
        fs, fg = f[:b], f[b:]
        gq = None
        if self.closed_form:
            t, gx, gy, gq = self.embedding_grad(qs, qg, fs, fg)
        else:
            with torch.enable_grad():
                xs, xg = fs, fg
                if not xs.requires_grad:  # evaluation without weight gradients
                    xs, xg = fs.detach().requires_grad_(), fg.detach().requires_grad_()
                t = self.metric(xs, xg)
                gx, gy = torch.autograd.grad(t.sum(), (xs, xg), create_graph=torch.is_grad_enabled())
            if self.cfg.euclidean_prior:
                t, gq = self._prior(qs, qg, t)
        gs = torch.einsum("bkf,bf->bk", tf[:b], gx)
        gg = torch.einsum("bkf,bf->bk", tf[b:], gy)
        if gq is not None:
            gs, gg = gs + gq, gg - gq
        return t, gs, gg, fs, fg

    def time_grad_one_end(self, q: Tensor, other: Tensor, f_other: Tensor, end: str = "s",
                          ctx: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """T and its gradient w.r.t. one moving end q (B, dof), the other end's embedding f_other
        (B, latent) already known: end "s" -> (T(q, other), dT/dq), "g" -> (T(other, q), dT/dq),
        shapes (B,), (B, dof). For closed_form models only q is embedded (a policy rollout
        moves one end, so the other's embedding is reused); otherwise both ends are."""
        if not self.closed_form:
            if end == "s":
                t, g, _, _, _ = self.time_grad_embed(q, other, ctx)
            else:
                t, _, g, _, _ = self.time_grad_embed(other, q, ctx)
            return t, g
        f, tf = self.embed_tangent(q, ctx)
        if end == "s":
            t, g, _, gq = self.embedding_grad(q, other, f, f_other)
        else:
            t, _, g, gq = self.embedding_grad(other, q, f_other, f)
            gq = None if gq is None else -gq
        g = torch.einsum("bkf,bf->bk", tf, g)
        return t, (g if gq is None else g + gq)

    @staticmethod
    def _prior(qs: Tensor, qg: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
        """The Euclidean prior added: (T + |q_s - q_g|, its gradient in q_s (B, dof))."""
        d = qs - qg
        n = torch.sqrt((d * d).sum(-1) + 1e-12)
        return t + n, d / n[..., None]

    def time_and_grad_autograd(self, qs: Tensor, qg: Tensor, ctx: Tensor | None = None,
                               with_embeddings: bool = False):
        """Reference path: input gradients by autograd (create_graph=True: a double backward
        when the loss is differentiated). Training's default on the CPU (docs/RESULTS.md 3g),
        and the check of the tangent path."""
        with torch.enable_grad():
            qs_ = qs.detach().requires_grad_(True)
            qg_ = qg.detach().requires_grad_(True)
            f = self.embed(torch.cat([qs_, qg_]), ctx)
            b = qs.shape[0]
            t = self.time_from_embeddings(qs_, qg_, f[:b], f[b:])
            gs, gg = torch.autograd.grad(t.sum(), (qs_, qg_), create_graph=True)
        if with_embeddings:
            return t, gs, gg, f[:b], f[b:]
        return t, gs, gg


class FieldCostToGo:
    """A trained TimeField as the planners' CostToGo: the goals' embeddings are computed once.

    Planners see max(T, floor * |x - goal|). The speed never exceeds 1 in unit coordinates, so
    the true travel time is never below the straight-line distance. Where a learned T falls below
    it (as its spurious minima in open space typically do), planners get the straight-line time
    instead, whose descent leads towards the goal. floor = 0 gives the field as learned.
    """

    def __init__(self, model: TimeField, ctx: Tensor | None = None, embed=None, floor: float = 1.0,
                 grad_fn=None, numpy_max: int = 32) -> None:
        """embed: a stand-in for model.embed with its signature (e.g. a compiled one).
        grad_fn: a stand-in for ``field_time_and_grad`` with its signature (likewise).
        numpy_max: CPU calls on up to this many points (rollout ends: 2x as many) go through a
        numpy copy of the model (model/numpy_field.py), where one exists; 0: never."""
        self.model = model.eval()
        self.dof = model.dof
        #: where the model's weights are: planners hand their tensors over there
        self.device = str(next(model.parameters()).device)
        self.ctx = ctx
        self.embed = embed or model.embed
        self.floor = float(floor)
        self.grad_fn = grad_fn or field_time_and_grad
        self.numpy_max = int(numpy_max)
        #: time() (values only, no tangents) takes the copy up to this many times numpy_max points:
        #: at 64 points numpy on one BLAS thread and torch on two are level, at 128 torch is 25 %
        #: faster (MPPI's two heads' 128 rollout ends: 4-10 % less time per plan, docs/RESULTS.md 2h)
        self.numpy_time_factor = 2
        self._np = None
        if self.numpy_max > 0 and ctx is None and next(model.parameters()).device.type == "cpu":
            from .numpy_field import NumpyField

            self._np = NumpyField.of(model)
        self.goals: Tensor | None = None
        self.fg: Tensor | None = None

    @torch.inference_mode()
    def set_goals(self, goals: Tensor) -> None:
        self.goals = goals.detach().float()
        if self._np is not None and self._np.stale(self.model):  # the weights changed since
            self._np = type(self._np)(self.model)
        if self._np is not None and len(goals) <= self.numpy_max and goals.device.type == "cpu":
            self.fg = torch.from_numpy(self._np.embed(self.goals.numpy()))
        else:
            self.fg = self.embed(self.goals, self.ctx)

    def hold(self) -> contextlib.AbstractContextManager:
        """Keep the numpy copy's BLAS on one thread until the context ends (a planner holds it
        for a whole plan instead of switching threads on every call)."""
        return self._np.one_blas_thread() if self._np is not None else contextlib.nullcontext()

    def keep_goals(self, keep: Tensor) -> None:
        """Keep the goals where keep (P,) is True, in order, without embedding them again."""
        self.goals, self.fg = self.goals[keep], self.fg[keep]

    def subset(self, rows: Tensor) -> FieldCostToGo:
        """A copy over the goals at rows (R,), sharing their embeddings, for a one-off call;
        this cost is unchanged."""
        out = copy.copy(self)
        out.goals, out.fg = self.goals[rows], self.fg[rows]
        return out

    @torch.inference_mode()
    def time(self, x: Tensor) -> Tensor:
        p, k, d = x.shape
        if self._np is not None and p * k <= self.numpy_time_factor * self.numpy_max and x.device.type == "cpu":
            xn = x.reshape(p * k, d).float().numpy()
            gn = np.repeat(self.goals.numpy(), k, axis=0)
            t = self._np.time_from_embeddings(xn, gn, self._np.embed(xn), np.repeat(self.fg.numpy(), k, axis=0))
            if self.floor > 0:
                t = np.maximum(t, self.floor * np.linalg.norm(xn - gn, axis=-1))
            return torch.from_numpy(t.astype(np.float32, copy=False)).reshape(p, k)
        fx = self.embed(x.reshape(p * k, d).float(), self.ctx).reshape(p, k, -1)
        g = self.goals[:, None, :].expand(p, k, d)
        t = self.model.time_from_embeddings(x, g, fx, self.fg[:, None, :].expand_as(fx))
        if self.floor > 0:
            t = torch.maximum(t, self.floor * (x.float() - g).norm(dim=-1))
        return t

    def time_np(self, x: np.ndarray) -> np.ndarray | None:
        """time() for a planner whose step computes in numpy: x (P, K, dof) -> (P, K),
        or None where the numpy copy does not take the call (then use time()). Skips the
        tensor round trip and the goals' repeat per rollout (MPPI's rollout ends)."""
        p, k, d = x.shape
        if self._np is None or p * k > self.numpy_time_factor * self.numpy_max or self.goals.device.type != "cpu":
            return None
        xn = x.reshape(p * k, d).astype(np.float32)
        goals = self.goals.numpy()
        t = self._np.time_to_goals(xn, goals, self._np.embed(xn), self.fg.numpy(), k)
        if self.floor > 0:
            t = np.maximum(t, self.floor * np.linalg.norm(x - goals[:, None], axis=-1).reshape(-1))
        return t.reshape(p, k)

    def time_and_grad(self, x: Tensor) -> tuple[Tensor, Tensor]:
        m = self.model
        x = x.float()
        if self._np is not None and len(x) <= self.numpy_max and x.device.type == "cpu":
            t, g = self._np.time_and_grad(x.detach().numpy(), self.goals.numpy(), self.fg.numpy(), self.floor)
            return torch.from_numpy(t), torch.from_numpy(g)
        if m.closed_form:
            with torch.inference_mode():
                return self.grad_fn(m, self.ctx, self.floor, x, self.goals, self.fg)
        t, gs, _ = m.time_and_grad_autograd(x, self.goals, self.ctx)
        return _floored(self.floor, x, self.goals, t.detach(), gs.detach())


def _floored(floor: float, x: Tensor, goals: Tensor, t: Tensor, g: Tensor) -> tuple[Tensor, Tensor]:
    """max(T, floor * |x - goal|) and its gradient. x, goals: (P, dof); t: (P,); g: (P, dof)."""
    if floor <= 0:
        return t, g
    d = x - goals
    n = d.norm(dim=-1)
    below = floor * n > t
    g_line = floor * d / n.clamp_min(1e-12)[:, None]
    return torch.where(below, floor * n, t), torch.where(below[:, None], g_line, g)


def field_time_and_grad(model: TimeField, ctx: Tensor | None, floor: float, x: Tensor, goals: Tensor,
                        fg: Tensor) -> tuple[Tensor, Tensor]:
    """The planners' cost max(T, floor |x - goal|) and its gradient in x, in one tangent pass,
    for ``closed_form`` models. x, goals: (P, dof); fg: (P, latent) the goals'
    embeddings -> (T (P,), dT/dx (P, dof)). A plain function of its arguments, so that
    torch.compile can fuse it whole (Run.compile_inference): on the few points a planner steps,
    dispatching each op costs more than its arithmetic."""
    fx, tf = model.embed_tangent(x, ctx)
    t, gx, _, gq = model.embedding_grad(x, goals, fx, fg)
    g = torch.einsum("bkf,bf->bk", tf, gx)
    if gq is not None:
        g = g + gq
    return _floored(floor, x, goals, t, g)
