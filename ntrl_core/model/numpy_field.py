"""A numpy copy of a trained time field, for the planners' small CPU batches.

On the few points a planner evaluates per iteration (one or two heads for the gradient planner,
64 rollout ends per problem for MPPI), torch spends more time dispatching the ~150 operators of
a tangent pass than computing them. The same float32 arithmetic in numpy is 2.5-3.5x faster
there (docs/RESULTS.md 2g); on large batches torch is as fast or faster, so FieldCostToGo uses
this copy only below a size limit.

The copy covers models without a point-cloud encoder (grid features included) whose T has a
closed-form gradient in the embeddings: the L1-of-L-infinity and Euclidean metrics and NTFields'
factorised head. ``NumpyField.of(model)`` gives None for the others. It holds the weights as
they were when it was made; ``stale(model)`` says when they changed.

Its matrix products run on one BLAS thread: numpy's OpenBLAS would otherwise spread the 64-point
products over both cores, where its spinning threads and torch's fight over the same cores
(MPPI indoors: 82 instead of 32 ms per plan at torch's 2 threads).
"""
from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from functools import cache
from typing import TYPE_CHECKING

import numpy as np
from scipy.special import expit
from threadpoolctl import ThreadpoolController
from torch import nn

from .grid import HASH_PRIMES
from .metrics import Euclidean, L1LInf

if TYPE_CHECKING:
    from .timefield import TimeField


@cache
def _blas() -> ThreadpoolController:
    """The BLAS libraries loaded in this process (found once: it walks the loaded libraries)."""
    return ThreadpoolController()


class WeightsWatch:
    """Tells when a model's weights change: ``version()`` changes whenever a parameter or buffer
    is updated in place (optimiser steps, load_state_dict) or replaced, or a module is swapped
    in. The module tree is walked once and again only after a swap: walking it on every plan
    cost 0.07-0.09 ms, a version with the swap check 0.013 ms (0.010 without it)."""

    def __init__(self, model: nn.Module) -> None:
        self.model = model
        self._walk()

    def _walk(self) -> None:
        self._modules = list(self.model.modules())
        self._children = self._child_ids()

    def _child_ids(self) -> tuple[int, ...]:
        return tuple(id(c) for m in self._modules for c in m._modules.values())

    def version(self) -> int:
        if self._child_ids() != self._children:
            self._walk()
        return hash(tuple((id(t), t._version) for m in self._modules for d in (m._parameters, m._buffers)
                          for t in d.values() if t is not None))


#: products with more inputs than this are summed over blocks of this many inputs, for batches of
#: at least _SPLIT_MIN_ROWS rows. OpenBLAS's Haswell kernel on an AMD Zen 1 core takes 2.6-4.4x
#: longer for a (32-64, 256) x (256, 128) product than for two (., 128) x (128, 128) ones and
#: their sum (docs/RESULTS.md 2n); elsewhere the split costs one addition
_BLOCK = 128
_SPLIT_MIN_ROWS = 16

Linear = tuple[np.ndarray, np.ndarray, list[tuple[int, np.ndarray]] | None]


def _linear(layer: nn.Linear) -> Linear:
    """(W^T (in, out), bias (out,), blocks) as contiguous float32; blocks: (first input, rows
    of W^T) of each _BLOCK inputs, or None for a layer of at most _BLOCK inputs."""
    w = np.ascontiguousarray(layer.weight.detach().cpu().float().numpy().T)
    blocks = ([(i, np.ascontiguousarray(w[i : i + _BLOCK])) for i in range(0, len(w), _BLOCK)]
              if len(w) > _BLOCK else None)
    return w, layer.bias.detach().cpu().float().numpy().copy(), blocks


def _product(x: np.ndarray, layer: Linear) -> np.ndarray:
    """x (m, in) @ W^T (in, out) -> (m, out), by blocks of inputs on batches where that is faster."""
    w, _, blocks = layer
    if blocks is None or len(x) < _SPLIT_MIN_ROWS:
        return x @ w
    y = x[:, : _BLOCK] @ blocks[0][1]
    for i, wb in blocks[1:]:
        y += x[:, i : i + len(wb)] @ wb
    return y


def _affine(x: np.ndarray, layer: Linear) -> np.ndarray:
    """x (m, in) -> x W^T + b (m, out)."""
    y = _product(x, layer)
    y += layer[1]
    return y


class NumpyField:
    """T and dT/dq of a TimeField in numpy float32. Arrays are batch-first: q (n, dof)."""

    def __init__(self, model: TimeField) -> None:
        tr = model.trunk
        self._watch = WeightsWatch(model)
        self.version = self._watch.version()
        self.dof = model.dof
        self.B = model.fourier.B.detach().cpu().float().numpy().copy()  # (dof, n_freq)
        self.grid = None if model.grid is None else _Grid(model.grid)
        self.gate_u, self.gate_v = _linear(tr.gate_u), _linear(tr.gate_v)
        self.inp = None if isinstance(tr.inp, nn.Identity) else _linear(tr.inp)
        self.layers = [[_linear(lin) for lin in block] for block in tr.layers]
        self.alpha = tr._alpha().detach().cpu().float().numpy().copy()
        self.out = _linear(tr.out)
        self.prior = bool(model.cfg.euclidean_prior)
        self._held = False  # inside one_blas_thread
        m = model.metric
        if m is None:  # NTFields' head; W1 (width, 2 latent) also as it is, for the gradient
            self.metric = "ntf"
            self.tau1, self.tau2 = _linear(model.tau[0]), _linear(model.tau[2])
            self.tau1_w = np.ascontiguousarray(model.tau[0].weight.detach().cpu().float().numpy())
            return
        if isinstance(m, L1LInf):
            self.metric = "l1linf"
            self.groups, self.group_size, self.k, self.eps = m.a, m.b, m.k, m.eps
        else:
            self.metric = "euclidean"
            self.eps = m.eps
        self.c = m.c

    @classmethod
    def of(cls, model: TimeField) -> NumpyField | None:
        """The copy, or None where it does not apply (other metrics or a cloud encoder)."""
        if model.attention is not None or (model.metric is not None
                                           and type(model.metric) not in (L1LInf, Euclidean)):
            return None
        return cls(model)

    def stale(self, model: TimeField) -> bool:
        """The copy no longer matches model: another model, or its weights changed since."""
        return model is not self._watch.model or self._watch.version() != self.version

    @contextmanager
    def one_blas_thread(self) -> Iterator[None]:
        """BLAS on one thread for the copy's products, re-entrant: a planner holds it for a whole
        plan (FieldCostToGo.hold), since each threadpoolctl switch costs 0.01-0.1 ms."""
        if self._held:  # an outer context holds it and will restore the threads
            yield
            return
        with _blas().limit(limits=1, user_api="blas"):
            self._held = True
            try:
                yield
            finally:
                self._held = False

    # --- the network -----------------------------------------------------------------------
    def embed(self, q: np.ndarray) -> np.ndarray:
        """q: (n, dof) -> f(q): (n, latent)."""
        with self.one_blas_thread():
            return self._embed(q)

    def embed_tangent(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """q: (n, dof) -> (f (n, latent), df/dq (n, dof, latent)), forward-mode like the torch
        model's embed_tangent."""
        with self.one_blas_thread():
            return self._embed_tangent(q)

    def _embed(self, q: np.ndarray) -> np.ndarray:
        z = q.astype(np.float32, copy=False) @ self.B
        x = np.concatenate([np.sin(z), np.cos(z)], axis=-1)
        if self.grid is not None:
            x = np.concatenate([x, self.grid.features(q)[0]], axis=-1)
        u = np.sin(_affine(x, self.gate_u))
        v = np.sin(_affine(x, self.gate_v))
        d = u - v
        h = x if self.inp is None else _affine(x, self.inp)
        for a, (l1, l2, l3) in zip(self.alpha, self.layers, strict=True):
            z = v + np.sin(_affine(h, l1)) * d
            z = v + np.sin(_affine(z, l2)) * d
            h = h + a * (np.sin(_affine(z, l3)) - h)
        return _affine(h, self.out)

    def _embed_tangent(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # Value and tangents stacked as one (n, 1 + dof, w) array, row 0 the value: each layer
        # is one matrix product and a few whole-array ops instead of two products and twice the
        # ops: 10 % faster on one point, 28 % on 32, level on two (docs/RESULTS.md 2h)
        n, dof = q.shape
        z = q.astype(np.float32, copy=False) @ self.B
        s, c = np.sin(z), np.cos(z)
        h = np.empty((n, 1 + dof, 2 * z.shape[1]), dtype=np.float32)
        h[:, 0, : z.shape[1]], h[:, 0, z.shape[1]:] = s, c
        h[:, 1:, : z.shape[1]] = c[:, None] * self.B
        h[:, 1:, z.shape[1]:] = -s[:, None] * self.B
        if self.grid is not None:
            gv, gt = self.grid.features(q, tangent=True)
            h = np.concatenate([h, np.concatenate([gv[:, None], gt], axis=1)], axis=-1)
        u = _sine_stacked(h, self.gate_u)
        v = _sine_stacked(h, self.gate_v)
        d = u - v
        if self.inp is not None:
            h = _linear_stacked(h, self.inp)
        for a, (l1, l2, l3) in zip(self.alpha, self.layers, strict=True):
            z = _gated(v, _sine_stacked(h, l1), d)
            z = _gated(v, _sine_stacked(z, l2), d)
            h = h + a * (_sine_stacked(z, l3) - h)
        out = _linear_stacked(h, self.out)
        return out[:, 0], out[:, 1:]

    # --- the metric ------------------------------------------------------------------------
    def time_from_embeddings(self, qs: np.ndarray, qg: np.ndarray, fs: np.ndarray, fg: np.ndarray) -> np.ndarray:
        """(n, dof) configurations and their (n, latent) embeddings -> T (n,)."""
        if self.metric == "ntf":
            return self._ntf(qs - qg, fs, fg)[0]
        return self._time_of_differences(qs - qg, fs - fg)

    def time_to_goals(self, qs: np.ndarray, goals: np.ndarray, fs: np.ndarray, fg: np.ndarray, k: int) -> np.ndarray:
        """time_from_embeddings for k configurations per goal, without repeating the goals:
        qs (P k, dof), fs (P k, latent) in goal order; goals (P, dof), fg (P, latent) -> (P k,)."""
        p = len(goals)
        if self.metric == "ntf":  # the goals broadcast over their k rows
            n = len(qs)
            return self._ntf((qs.reshape(p, k, -1) - goals[:, None]).reshape(n, -1),
                             fs.reshape(p, k, -1), fg[:, None])[0].reshape(n)
        return self._time_of_differences((qs.reshape(p, k, -1) - goals[:, None]).reshape(p * k, -1),
                                         (fs.reshape(p, k, -1) - fg[:, None]).reshape(p * k, -1))

    def _time_of_differences(self, dq: np.ndarray, df: np.ndarray) -> np.ndarray:
        """T from the configurations' differences dq (n, dof) and the embeddings' df (n, latent)."""
        if self.metric == "l1linf":
            kd = self.k * np.sqrt(_group_major(df, self.groups, self.group_size) ** 2 + self.eps)
            top = kd.max(0)
            lse = top + np.log(np.exp(kd - top).sum(0))  # (n, groups)
            t = self.c * ((lse - math.log(self.group_size)) / self.k).sum(-1)
        else:
            t = self.c * np.sqrt(np.square(df).sum(-1) + self.eps)
        if self.prior:
            t = t + np.sqrt(np.square(dq).sum(-1) + 1e-12)
        return t

    def _ntf(self, dq: np.ndarray, fs: np.ndarray, fg: np.ndarray, grad: bool = False
             ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """NTFields' T = |dq| / tau(fs, fg) as the torch model's embedding_grad: dq (n, dof),
        fs and fg (..., latent) broadcasting to n rows -> (T (n,), and with grad dT/dfs (n,
        latent) and dT/dq_s through dq (n, dof))."""
        hi, lo = np.maximum(fs, fg), np.minimum(fs, fg)
        sym = np.concatenate([hi, lo], axis=-1).reshape(len(dq), -1)
        h = _affine(sym, self.tau1)
        sh = expit(h)
        s = expit(_affine(h * sh, self.tau2)[:, 0])
        tau = np.maximum(s, np.float32(1e-4))
        dist = np.sqrt((dq * dq).sum(-1) + np.float32(1e-8))
        t = dist / tau
        if not grad:
            return t, None, None
        dz = -t / tau * s * (1 - s) * (s >= 1e-4)
        dsym = (dz[:, None] * self.tau2[0][:, 0] * sh * (1 + h * (1 - sh))) @ self.tau1_w
        g_max, g_min = np.split(dsym, 2, axis=-1)
        w = ((fs > fg) + np.float32(0.5) * (fs == fg)).astype(np.float32).reshape(len(dq), -1)
        return t, w * g_max + (1 - w) * g_min, dq / (dist * tau)[:, None]

    def time_and_grad(self, x: np.ndarray, goals: np.ndarray, fg: np.ndarray, floor: float
                      ) -> tuple[np.ndarray, np.ndarray]:
        """The planners' cost max(T, floor |x - goal|) and its gradient in x, as the torch
        ``field_time_and_grad``. x, goals: (n, dof); fg: (n, latent) -> (T (n,), dT/dx (n, dof))."""
        with self.one_blas_thread():
            fx, tf = self._embed_tangent(x)
        gq = None
        if self.metric == "ntf":
            t, gf, gq = self._ntf(x.astype(np.float32, copy=False) - goals, fx, fg, grad=True)
        elif self.metric == "l1linf":
            dg = _group_major(fx - fg, self.groups, self.group_size)
            d = np.sqrt(dg * dg + self.eps)
            kd = self.k * d
            top = kd.max(0)
            e = np.exp(kd - top)
            se = e.sum(0)
            t = self.c * ((top + np.log(se) - math.log(self.group_size)) / self.k).sum(-1)
            gf = np.moveaxis(self.c * (e / se) * dg / d, 0, -1).reshape(len(x), -1)  # softmax-weighted |.|'
        else:
            diff = fx - fg
            n = np.sqrt((diff * diff).sum(-1) + self.eps)
            t = self.c * n
            gf = self.c * diff / n[:, None]
        g = (tf @ gf[:, :, None])[..., 0]
        if gq is not None:
            g += gq
        x = x.astype(np.float32, copy=False)
        if self.prior:
            dq = x - goals
            nq = np.sqrt((dq * dq).sum(-1) + 1e-12)
            t, g = t + nq, g + dq / nq[:, None]
        if floor > 0:
            dq = x - goals
            nq = np.linalg.norm(dq, axis=-1)
            below = floor * nq > t
            t = np.where(below, floor * nq, t)
            g = np.where(below[:, None], floor * dq / np.maximum(nq, 1e-12)[:, None], g)
        return t.astype(np.float32, copy=False), g.astype(np.float32, copy=False)


class _Grid:
    """model/grid.py's GridFeatures in numpy float32, with q-tangents."""

    def __init__(self, grid) -> None:
        self.res, self.sizes, self.hashed, self.dof = list(grid.res), list(grid.sizes), list(grid.hashed), grid.dof
        self.tables = [t.detach().cpu().float().numpy().copy() for t in grid.tables]
        self.corners = grid.corners.cpu().numpy()  # (2^dof, dof) int
        self.primes = np.array(HASH_PRIMES[: grid.dof], dtype=np.int64)

    def features(self, q: np.ndarray, tangent: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
        """q: (n, dof) -> (features (n, L F), d features / d q (n, dof, L F) or None)."""
        q = q.astype(np.float32, copy=False)
        c = self.corners.astype(np.float32)[None]  # (1, C, dof)
        outs, tans = [], []
        for r, size, hashed, table in zip(self.res, self.sizes, self.hashed, self.tables, strict=True):
            raw = (q + 0.5) * r
            pos = np.clip(raw, 0.0, float(r))
            base = np.minimum(np.floor(pos), r - 1)
            w = pos - base
            cell = base.astype(np.int64)[:, None, :] + self.corners[None]  # (n, C, dof)
            if hashed:
                idx = cell[..., 0] * self.primes[0]
                for d in range(1, self.dof):
                    idx = idx ^ (cell[..., d] * self.primes[d])
                idx %= size
            else:
                idx = cell[..., 0]
                for d in range(1, self.dof):
                    idx = idx * (r + 1) + cell[..., d]
            vals = table[idx]  # (n, C, F)
            fac = c * w[:, None] + (1 - c) * (1 - w[:, None])  # (n, C, dof)
            outs.append(np.einsum("nc,ncf->nf", fac.prod(-1), vals))
            if tangent:
                dfac = (2 * c - 1) * (r * ((raw > 0) & (raw < r)).astype(np.float32))[:, None, :]
                dw = np.stack([dfac[..., d] * np.delete(fac, d, axis=-1).prod(-1) for d in range(self.dof)], axis=1)
                tans.append(np.einsum("ndc,ncf->ndf", dw, vals))
        return np.concatenate(outs, -1), (np.concatenate(tans, -1) if tangent else None)


def _group_major(f: np.ndarray, groups: int, size: int) -> np.ndarray:
    """(n, groups * size) -> (size, n, groups), contiguous: the metric's max and sum over each
    group then run over the leading axis, where numpy vectorises them; along a short last axis
    they cost 8x more (48 against 6 us on MPPI's 32 rollout ends)."""
    return np.ascontiguousarray(np.moveaxis(f.reshape(len(f), groups, size), -1, 0))


def _linear_stacked(h: np.ndarray, layer: Linear) -> np.ndarray:
    """A linear layer on stacked value and tangents h (n, 1 + dof, w_in): the bias only on the value."""
    n, k, w = h.shape
    y = _product(h.reshape(n * k, w), layer).reshape(n, k, -1)
    y[:, 0] += layer[1]
    return y


def _sine_stacked(h: np.ndarray, layer: Linear) -> np.ndarray:
    """sin(linear(h)) and its tangents, stacked as h (n, 1 + dof, w)."""
    y = _linear_stacked(h, layer)
    y[:, 1:] *= np.cos(y[:, :1])
    np.sin(y[:, 0], out=y[:, 0])
    return y


def _gated(v: np.ndarray, f: np.ndarray, d: np.ndarray) -> np.ndarray:
    """v + f d with the product rule for the tangents; v, f, d stacked (n, 1 + dof, w)."""
    z = v + f * d[:, :1]
    z[:, 1:] += f[:, :1] * d[:, 1:]
    return z
