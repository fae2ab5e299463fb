"""Time-field network: metric properties, input gradients (tangent path vs autograd vs finite
differences), point-cloud conditioning."""
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ntrl_core.model import FieldCostToGo, ModelConfig, TimeField
from ntrl_core.model.metrics import METRICS, L1LInf, make_metric

torch.set_num_threads(1)
SMALL = dict(n_freq=16, width=32, blocks=1, latent=64)


def _model(dof=2, **kw):
    return TimeField(dof, ModelConfig(**{**SMALL, **kw})).double()


coords = st.lists(st.floats(-0.5, 0.5), min_size=6, max_size=6)


@settings(max_examples=40, deadline=None)
@given(coords)
def test_l1linf_model_is_a_metric(v):
    m = _model()
    a, b, c = (torch.tensor(v[i:i + 2], dtype=torch.float64)[None] for i in (0, 2, 4))
    tab, tba = m(a, b), m(b, a)
    assert float(tab.detach()) >= 0
    assert torch.allclose(tab, tba, atol=1e-12)  # symmetry
    # triangle inequality holds exactly for the unsmoothed L1-of-Linf; the smoothing adds at most
    # c * groups * (ln(b)/k + sqrt(eps)) of slack per term
    slack = 0.2 * 8 * (np.log(8) / 10 + 1e-3) * 2
    with torch.no_grad():
        assert float(m(a, c)) <= float(m(a, b) + m(b, c)) + slack


def test_exact_l1linf_satisfies_triangle_inequality():
    g = torch.Generator().manual_seed(0)
    x, y, z = (torch.randn(500, 64, generator=g, dtype=torch.float64) for _ in range(3))

    def d(a, b):  # the unsmoothed metric
        return (a - b).abs().reshape(-1, 8, 8).amax(-1).sum(-1)

    assert torch.all(d(x, z) <= d(x, y) + d(y, z) + 1e-12)
    assert torch.all(d(x, x) == 0) and torch.allclose(d(x, y), d(y, x))


def test_smoothed_l1linf_tracks_the_exact_metric():
    met = L1LInf(8, 8, scale=1.0)
    g = torch.Generator().manual_seed(1)
    x, y = torch.randn(200, 64, generator=g), torch.randn(200, 64, generator=g)
    exact = (x - y).abs().reshape(-1, 8, 8).amax(-1).sum(-1)
    approx = met(x, y)
    # smooth max lies within [max - ln(b)/k, max] (+ the |.| smoothing)
    assert torch.all(approx <= exact + 8 * 1e-3 + 1e-5)
    assert torch.all(approx >= exact - 8 * np.log(8) / 10 - 1e-5)


@pytest.mark.parametrize("name", sorted(METRICS))
def test_every_metric_is_zero_on_the_diagonal_and_non_negative(name):
    met = make_metric(name, 64, 0.2).double()
    g = torch.Generator().manual_seed(2)
    x, y = torch.randn(50, 64, generator=g, dtype=torch.float64), torch.randn(50, 64, generator=g, dtype=torch.float64)
    assert torch.all(met(x, y) >= -1e-12)
    with torch.no_grad():
        assert float(met(x, x).abs().max()) < 0.01 * float(met(x, y).mean())


@pytest.mark.parametrize("cfg", [
    dict(), dict(metric="euclidean"), dict(metric="iqe"), dict(metric="pqe"), dict(metric="mrn"),
    dict(metric="deepnorm"), dict(point_cloud=True, tokens=8, token_dim=16), dict(kind="ntf"),
    dict(euclidean_prior=True), dict(euclidean_prior=True, metric="iqe"),
])
@pytest.mark.parametrize("dof", [2, 3])
def test_tangent_gradients_match_autograd(cfg, dof):
    m = _model(dof, **cfg)
    g = torch.Generator().manual_seed(3)
    qs = torch.rand(7, dof, generator=g, dtype=torch.float64) - 0.5
    qg = torch.rand(7, dof, generator=g, dtype=torch.float64) - 0.5
    cloud = torch.rand(40, dof, generator=g, dtype=torch.float64) - 0.5
    ctx = m.encode_cloud(cloud) if cfg.get("point_cloud") else None
    t, gs, gg = m.time_and_grad(qs, qg, ctx)
    t2, gs2, gg2 = m.time_and_grad_autograd(qs, qg, ctx)
    assert torch.allclose(t, t2, atol=1e-12)
    assert torch.allclose(gs, gs2, atol=1e-9) and torch.allclose(gg, gg2, atol=1e-9)


def test_input_gradient_matches_finite_differences():
    m = _model(3)
    g = torch.Generator().manual_seed(4)
    qs = torch.rand(5, 3, generator=g, dtype=torch.float64) - 0.5
    qg = torch.rand(5, 3, generator=g, dtype=torch.float64) - 0.5
    _, gs, gg = m.time_and_grad(qs, qg)
    h = 1e-6
    for k in range(3):
        e = torch.zeros(3, dtype=torch.float64)
        e[k] = h
        fd_s = (m(qs + e, qg) - m(qs - e, qg)) / (2 * h)
        fd_g = (m(qs, qg + e) - m(qs, qg - e)) / (2 * h)
        assert torch.allclose(gs[:, k], fd_s, atol=1e-6)
        assert torch.allclose(gg[:, k], fd_g, atol=1e-6)


@pytest.mark.parametrize("cfg", [dict(), dict(kind="ntf")])
def test_weight_gradients_through_the_tangent_path_match_double_backward(cfg):
    """The loss differentiates grad_q T w.r.t. the weights: both paths must agree there too."""
    m = _model(2, **cfg)
    g = torch.Generator().manual_seed(5)
    qs = torch.rand(6, 2, generator=g, dtype=torch.float64) - 0.5
    qg = torch.rand(6, 2, generator=g, dtype=torch.float64) - 0.5
    grads = []
    for fn in (m.time_and_grad, m.time_and_grad_autograd):
        m.zero_grad()
        t, gs, gg = fn(qs, qg)
        (t.sum() + (gs**2).sum() + gg.norm(dim=-1).sum()).backward()
        grads.append(torch.cat([p.grad.flatten() for p in m.parameters() if p.grad is not None]))
    assert torch.allclose(grads[0], grads[1], atol=1e-9)


def test_point_cloud_conditioning_changes_the_field():
    m = _model(2, point_cloud=True, tokens=8, token_dim=16)
    torch.nn.init.normal_(m.attention.wo.weight, std=0.5)  # untrained attention starts as identity
    g = torch.Generator().manual_seed(6)
    q = torch.rand(4, 2, generator=g, dtype=torch.float64) - 0.5
    a = m.encode_cloud(torch.rand(50, 2, generator=g, dtype=torch.float64) - 0.5)
    b = m.encode_cloud(torch.rand(50, 2, generator=g, dtype=torch.float64) * 0.1)
    assert not torch.allclose(m(q, -q, a), m(q, -q, b))
    with pytest.raises(ValueError, match="point cloud"):
        m.encode_cloud(None)


@settings(max_examples=30, deadline=None)
@given(coords)
def test_euclidean_prior_keeps_a_metric_and_bounds_t_below_by_the_distance(v):
    m = _model(euclidean_prior=True)
    a, b, c = (torch.tensor(v[i:i + 2], dtype=torch.float64)[None] for i in (0, 2, 4))
    with torch.no_grad():
        tab = float(m(a, b))
        assert tab >= float((a - b).norm()) - 1e-9  # the true T is never below the straight line
        assert tab == pytest.approx(float(m(b, a)), abs=1e-12)
        slack = 0.2 * 8 * (np.log(8) / 10 + 1e-3) * 2
        assert float(m(a, c)) <= float(m(a, b) + m(b, c)) + slack


def test_compiled_inference_matches_eager():
    from pathlib import Path

    from ntrl_core.model.timefield import field_time_and_grad
    from ntrl_core.run import Run

    run = Run.load(Path(__file__).resolve().parent.parent / "pretrained" / "c3d_0")
    x = torch.rand(1, 37, 3) - 0.5
    g = torch.rand(1, 3) - 0.5
    eager = run.cost_to_go()
    eager.set_goals(g)
    t_eager = eager.time(x)
    xs, gs = torch.rand(5, 3) - 0.5, torch.rand(5, 3) - 0.5
    eager.set_goals(gs)
    tg_eager = eager.time_and_grad(xs)
    assert run.compile_inference(sizes=(1, 4)) > 0
    fast = run.cost_to_go()
    assert fast.embed is run.embed and fast.embed is not run.model.embed
    assert fast.grad_fn is run.compiled_grad and eager.grad_fn is field_time_and_grad  # the step, compiled
    # small CPU batches would take the numpy copy: check the compiled functions themselves
    fast = run.cost_to_go(numpy_max=0)
    assert fast._np is None and fast.grad_fn is run.compiled_grad
    fast.set_goals(gs)
    for a, b in zip(fast.time_and_grad(xs), tg_eager):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    fast.set_goals(g)
    torch.testing.assert_close(fast.time(x), t_eager, rtol=1e-4, atol=1e-5)
    fast.keep_goals(torch.tensor([True]))
    torch.testing.assert_close(fast.time(x[:, :5]), t_eager[:, :5], rtol=1e-4, atol=1e-5)


def test_a_cost_subset_answers_for_its_rows_and_leaves_the_cost_alone():
    from pathlib import Path

    from ntrl_core.run import Run

    run = Run.load(Path(__file__).resolve().parent.parent / "pretrained" / "c3d_0")
    gen = torch.Generator().manual_seed(1)
    g = torch.rand(5, 3, generator=gen) - 0.5
    x = torch.rand(5, 7, 3, generator=gen) - 0.5
    cost = run.cost_to_go()
    cost.set_goals(g)
    full = cost.time(x)
    rows = torch.tensor([3, 0])
    torch.testing.assert_close(cost.subset(rows).time(x[rows]), full[rows])
    assert cost.goals.shape == (5, 3) and cost.fg.shape[0] == 5
    torch.testing.assert_close(cost.time(x), full)


def test_the_planners_cost_is_never_below_the_straight_line_time():
    from pathlib import Path

    from ntrl_core.run import Run

    run = Run.load(Path(__file__).resolve().parent.parent / "pretrained" / "c3d_4")
    gen = torch.Generator().manual_seed(0)
    g = torch.rand(4, 3, generator=gen) - 0.5
    x = 0.6 * (torch.rand(4, 200, 3, generator=gen) - 0.5)
    raw, floored = run.cost_to_go(floor=0.0), run.cost_to_go()
    raw.set_goals(g)
    floored.set_goals(g)
    t_raw, t = raw.time(x), floored.time(x)
    line = (x - g[:, None]).norm(dim=-1)
    assert bool((t_raw < line - 1e-3).any())  # this field does fall below it (spurious minima)
    assert bool((t >= line - 1e-6).all())
    torch.testing.assert_close(t, torch.maximum(t_raw, line))
    # time_and_grad: the same values, and the gradient of whichever bound is active
    xs, gs = x.reshape(-1, 3), g.repeat_interleave(x.shape[1], dim=0)
    floored.set_goals(gs)
    raw.set_goals(gs)
    tv, gv = floored.time_and_grad(xs)
    torch.testing.assert_close(tv, t.reshape(-1), rtol=1e-4, atol=1e-5)
    _, g_raw = raw.time_and_grad(xs)
    below = t_raw.reshape(-1) < line.reshape(-1)
    assert 0 < int(below.sum()) < len(below)
    unit = (xs - gs) / line.reshape(-1, 1)
    torch.testing.assert_close(gv, torch.where(below[:, None], unit, g_raw))


def test_multi_scale_fourier_features_draw_their_high_share_at_the_high_scale():
    from ntrl_core.model.fourier import FourierFeatures

    one = FourierFeatures(2, 40, sigma=1.0, truncate=2.0, seed=3).B
    two = FourierFeatures(2, 40, sigma=1.0, truncate=2.0, seed=3, sigma_high=8.0, high_share=0.25).B
    # the same random draw; the last 10 columns are 8x the single-scale ones, within 2 sigma_high
    torch.testing.assert_close(two[:, :30], one[:, :30])
    torch.testing.assert_close(two[:, 30:], 8.0 * one[:, 30:])
    assert float(two[:, 30:].abs().max()) <= 2 * math.pi * 8.0 * 2.0


GRID = {"grid_levels": 3, "grid_min_res": 3, "grid_max_res": 12, "grid_table_size": 100}


@pytest.mark.parametrize("dof,kw", [(2, {}), (3, {"euclidean_prior": True}), (3, {"metric": "euclidean", "width": 64}),
                                    (2, {"sigma_high": 6.0}), (2, GRID), (3, GRID), (2, {"n_freq": 80}),
                                    (3, {**GRID, "n_freq": 64}), (2, {"sharpness": 30.0}), (2, {"kind": "ntf"}),
                                    (3, {"kind": "ntf", **GRID}), (2, {"groups": 4})])
@pytest.mark.parametrize("n", [7, 20])
def test_the_numpy_copy_matches_the_torch_model(dof, kw, n):
    """model/numpy_field.py answers the planners' small CPU batches: same embedding, tangents,
    time and floored gradient as torch, in float32 (NTFields' head and grid features too, dense
    and hashed; with n_freq 80 or grid features beside 64, the first layers have over 128
    inputs, which 20 points' products sum block by block)."""
    from ntrl_core.model.numpy_field import NumpyField
    from ntrl_core.model.timefield import field_time_and_grad

    m = TimeField(dof, ModelConfig(**{**SMALL, **kw, "blocks": 2}))
    if m.grid is not None:
        with torch.no_grad():  # tables start near zero; give them values the test can see
            for p in m.grid.tables:
                p.uniform_(-0.5, 0.5)
    nf = NumpyField.of(m)
    gen = torch.Generator().manual_seed(0)
    x, g = torch.rand(n, dof, generator=gen) - 0.5, torch.rand(n, dof, generator=gen) - 0.5
    with torch.no_grad():
        f, tf = m.embed_tangent(x)
        fg = m.embed(g)
        np.testing.assert_allclose(nf.embed(x.numpy()), m.embed(x).numpy(), atol=2e-5)
        nf_f, nf_tf = nf.embed_tangent(x.numpy())
        np.testing.assert_allclose(nf_f, f.numpy(), atol=2e-5)
        np.testing.assert_allclose(nf_tf, tf.numpy(), rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(nf.time_from_embeddings(x.numpy(), g.numpy(), f.numpy(), fg.numpy()),
                                   m.time_from_embeddings(x, g, f, fg).numpy(), rtol=1e-5, atol=1e-6)
        # k configurations per goal, the goals broadcast: one each, and all n to the first goal
        np.testing.assert_allclose(nf.time_to_goals(x.numpy(), g.numpy(), f.numpy(), fg.numpy(), 1),
                                   m.time_from_embeddings(x, g, f, fg).numpy(), rtol=1e-5, atol=1e-6)
        g1, fg1 = g[:1].expand(n, dof), fg[:1].expand(n, -1)
        np.testing.assert_allclose(nf.time_to_goals(x.numpy(), g[:1].numpy(), f.numpy(), fg[:1].numpy(), n),
                                   m.time_from_embeddings(x, g1, f, fg1).numpy(), rtol=1e-5, atol=1e-6)
        for floor in (0.0, 1.0, 50.0):  # 50: the straight-line floor is active everywhere
            t, gr = field_time_and_grad(m, None, floor, x, g, fg)
            nt, ngr = nf.time_and_grad(x.numpy(), g.numpy(), fg.numpy(), floor)
            assert nt.dtype == ngr.dtype == np.float32
            np.testing.assert_allclose(nt, t.numpy(), rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(ngr, gr.numpy(), rtol=1e-4, atol=1e-4)


def test_the_numpy_copy_covers_only_what_it_mirrors_and_follows_weight_updates():
    from ntrl_core.model.numpy_field import NumpyField, WeightsWatch

    for kw in ({"metric": "iqe"}, {"point_cloud": True, "tokens": 8, "token_dim": 16, "heads": 2}):
        assert NumpyField.of(TimeField(2, ModelConfig(**{**SMALL, **kw}))) is None
    m = TimeField(2, ModelConfig(**SMALL))
    cost = FieldCostToGo(m)
    numpy_off = FieldCostToGo(m, numpy_max=0)
    assert cost.device == "cpu"  # where its weights are: the planners send their queries there
    assert cost._np is not None and numpy_off._np is None
    calls = []
    inner_tg, inner_emb = cost._np.time_and_grad, cost._np.embed
    cost._np.time_and_grad = lambda *a: (calls.append("grad"), inner_tg(*a))[1]
    cost._np.embed = lambda q: (calls.append(len(q)), inner_emb(q))[1]
    cost.set_goals(torch.zeros(32, 2))  # at the limit: the copy embeds the goals
    cost.time_and_grad(torch.zeros(32, 2))  # and answers
    cost.set_goals(torch.zeros(40, 2))
    cost.time_and_grad(torch.zeros(40, 2))  # above it: torch
    cost.time(torch.zeros(40, 1, 2))  # 40 rollout points <= 2 x 32: the copy
    cost.time(torch.zeros(40, 2, 2))  # 80: torch
    assert cost.time_np(np.zeros((40, 2, 2))) is None  # and not time_np, which says so
    assert calls == [32, "grad", 40]
    gen = torch.Generator().manual_seed(1)
    g, x = torch.rand(3, 2, generator=gen) - 0.5, torch.rand(3, 2, generator=gen) - 0.5
    xs = torch.rand(3, 5, 2, generator=gen) - 0.5
    opt = torch.optim.SGD(m.parameters(), lr=0.5)
    for _ in range(2):
        cost.set_goals(g)
        numpy_off.set_goals(g)
        for a, b in zip(cost.time_and_grad(x), numpy_off.time_and_grad(x)):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(cost.time(xs), numpy_off.time(xs), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(cost.time_np(xs.double().numpy()), numpy_off.time(xs).numpy(), rtol=1e-5, atol=1e-5)
        assert numpy_off.time_np(xs.numpy()) is None
        assert not cost._np.stale(m)
        m.train()
        loss = m(x, g).sum()  # a training step changes the weights in place
        opt.zero_grad()
        loss.backward()
        opt.step()
        m.eval()
        assert cost._np.stale(m)  # and set_goals at the top of the loop makes a new copy
    # a replaced parameter, a reloaded state and another model are noticed too
    nf = NumpyField.of(m)
    m.trunk.alpha_logit = torch.nn.Parameter(m.trunk.alpha_logit.detach().clone())
    assert nf.stale(m)
    nf = NumpyField.of(m)
    m.load_state_dict(TimeField(2, ModelConfig(**SMALL)).state_dict())
    assert nf.stale(m)
    nf = NumpyField.of(m)
    assert not nf.stale(m) and nf.stale(TimeField(2, ModelConfig(**SMALL)))
    # a swapped-in module, and after it a step that changes only the new module's weights
    watch = WeightsWatch(m)
    before = watch.version()
    out = m.trunk.out
    m.trunk.out = torch.nn.Linear(out.in_features, out.out_features)
    assert nf.stale(m)
    swapped = watch.version()
    with torch.no_grad():
        m.trunk.out.bias.add_(1.0)
    assert len({before, swapped, watch.version()}) == 3


def test_the_euclidean_prior_is_refused_for_ntf_models():
    with pytest.raises(ValueError, match="euclidean_prior"):
        TimeField(2, ModelConfig(**{**SMALL, "kind": "ntf", "euclidean_prior": True}))


def test_an_ntf_fields_planner_cost_answers_alike_from_the_numpy_copy_and_torch():
    """NTFields' factorised T goes through the numpy copy like a metric model: the planners'
    calls (the floored gradient step, rollout values both ways) answer as torch does."""
    m = TimeField(3, ModelConfig(**{**SMALL, "kind": "ntf"}))
    cost, numpy_off = FieldCostToGo(m), FieldCostToGo(m, numpy_max=0)
    assert cost._np is not None and numpy_off._np is None
    gen = torch.Generator().manual_seed(2)
    g, x = torch.rand(4, 3, generator=gen) - 0.5, torch.rand(4, 3, generator=gen) - 0.5
    xs = torch.rand(4, 6, 3, generator=gen) - 0.5
    cost.set_goals(g)
    numpy_off.set_goals(g)
    for a, b in zip(cost.time_and_grad(x), numpy_off.time_and_grad(x)):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(cost.time(xs), numpy_off.time(xs), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(cost.time_np(xs.numpy()), numpy_off.time(xs).numpy(), rtol=1e-5, atol=1e-5)


def test_the_numpy_copy_runs_its_matrix_products_on_one_blas_thread(monkeypatch):
    """Threaded BLAS products beside torch's threads fight over the cores: the copy limits BLAS
    to one thread for its own calls only."""
    from threadpoolctl import threadpool_info

    from ntrl_core.model import numpy_field
    from ntrl_core.model.numpy_field import NumpyField

    model = TimeField(2, ModelConfig(**SMALL))
    nf = NumpyField.of(model)
    seen = []
    inner = NumpyField._embed_tangent

    def blas_threads():
        return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]

    monkeypatch.setattr(NumpyField, "_embed_tangent", lambda self, q: (seen.append(blas_threads()), inner(self, q))[1])
    before = blas_threads()
    assert before  # numpy's BLAS is found
    q = np.zeros((3, 2), dtype=np.float32)
    nf.time_and_grad(q, q + 0.1, nf.embed(q + 0.1), 1.0)
    nf.embed_tangent(q)
    assert seen and all(n == [1] * len(before) for n in seen)
    assert blas_threads() == before
    # a planner holds one thread for a whole plan (FieldCostToGo.hold); calls inside it do not
    # switch threads again, and the end of the plan restores them
    cost = FieldCostToGo(model)
    ctl = numpy_field._blas()
    switches = []
    inner_limit = ctl.limit
    monkeypatch.setattr(ctl, "limit", lambda **kw: (switches.append(kw), inner_limit(**kw))[1])
    seen.clear()
    with cost.hold():
        assert blas_threads() == [1] * len(before)
        cost.set_goals(torch.zeros(2, 2))
        cost.time_and_grad(torch.zeros(2, 2))
        with cost.hold():  # re-entrant
            cost._np.embed_tangent(q)
        assert blas_threads() == [1] * len(before)
    assert seen and all(n == [1] * len(before) for n in seen)
    assert len(switches) == 1 and blas_threads() == before


def _grid_model(dof, **kw):
    m = _model(dof, grid_levels=3, grid_features=2, grid_min_res=3, grid_max_res=12, grid_table_size=100, **kw)
    with torch.no_grad():  # tables start near zero; give them values the test can see
        for p in m.grid.tables:
            p.uniform_(-0.5, 0.5)
    return m


@pytest.mark.parametrize("dof", [2, 3])
def test_grid_features_tangents_and_weight_gradients_match_autograd(dof):
    """Grid features (model/grid.py) beside the Fourier ones: the tangent pass, autograd and
    the weight gradients of grad_q T agree; with table_size 100 the finer levels are hashed."""
    m = _grid_model(dof)
    assert m.grid.hashed[-1] and not m.grid.hashed[0]
    g = torch.Generator().manual_seed(7)
    qs = torch.rand(9, dof, generator=g, dtype=torch.float64) - 0.5
    qg = torch.rand(9, dof, generator=g, dtype=torch.float64) - 0.5
    grads = []
    for fn in (m.time_and_grad, m.time_and_grad_autograd):
        m.zero_grad()
        t, gs, gg = fn(qs, qg)
        (t.sum() + (gs**2).sum() + gg.norm(dim=-1).sum()).backward()
        grads.append((t.detach(), gs.detach(), torch.cat([p.grad.flatten() for p in m.grid.parameters()])))
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-9)
    assert float(grads[0][2].abs().sum()) > 0  # the tables do get gradients
    h = 1e-6
    e = torch.zeros(dof, dtype=torch.float64)
    e[0] = h
    fd = (m(qs + e, qg) - m(qs - e, qg)) / (2 * h)
    torch.testing.assert_close(grads[0][1][:, 0], fd, atol=1e-5, rtol=1e-5)


def test_a_grid_cell_moves_the_field_only_where_it_is_read():
    """The point of grid features: one table entry changes f only in the cells around its node."""
    m = _grid_model(2)
    level = 0  # dense: 4 x 4 nodes over [-1/2, 1/2]^2, cells of 1/3
    r = m.grid.res[level]
    node = 1 * (r + 1) + 1  # the node at (-1/2 + 1/3, -1/2 + 1/3)
    q = torch.tensor([[-0.5 + 0.3, -0.5 + 0.3], [0.4, 0.4], [-0.4, 0.35]], dtype=torch.float64)
    with torch.no_grad():
        before = m.embed(q)
        m.grid.tables[level][node] += 1.0
        after = m.embed(q)
    moved = (after - before).abs().amax(-1)
    assert moved[0] > 1e-3 and float(moved[1:].max()) == 0.0


def test_groups_split_the_latent_and_a_bad_split_is_refused():
    """ModelConfig.groups sets the L1-of-L-infinity metric's a groups of latent / a: with one
    group it is a (soft) maximum over the whole latent, with one entry a group an L1 sum; unset,
    the paper's square split; a split that does not divide the latent is refused by the config
    check and by the metric itself; mazes and indoor plans default to 8 groups, c3d and arms to the
    square."""
    from ntrl_core.config import ConfigError, RunConfig

    x, y = torch.zeros(1, 64), torch.zeros(1, 64)
    y[0, :8] = 0.1  # eight entries differ, all in the first eighth
    d = torch.sqrt((x - y) ** 2 + 1e-6)  # the metric's smoothed |x - y|
    got = {}
    for a in (1, 8, 64):
        met = TimeField(2, ModelConfig(**{**SMALL, "groups": a, "sharpness": 1000.0})).metric
        assert (met.a, met.b) == (a, 64 // a)
        hard = 0.2 * float(d.reshape(a, -1).amax(-1).sum())  # c * sum of each group's maximum
        got[a] = float(met(x, y))
        assert abs(got[a] - hard) < 0.03 * hard
    assert got[1] < got[8] < 0.2 * got[64]  # 0.02, 0.021, 0.17: the split decides the distance
    assert TimeField(2, ModelConfig(**SMALL)).metric.a == 8
    for kind in ("iqe", "pqe"):  # their components stay the square split
        assert TimeField(2, ModelConfig(**{**SMALL, "metric": kind, "groups": 4})).metric.k == 8
    with pytest.raises(ConfigError, match="model.groups"):
        RunConfig.from_dict({"model": {"groups": 7}}).check()
    with pytest.raises(ValueError, match="7 equal groups"):
        TimeField(2, ModelConfig(**{**SMALL, "groups": 7}))
    from ntrl_core.config import defaults_for_kind

    assert defaults_for_kind("maze", 2).model.groups == 8  # 8 x 32: lower on every maze (RESULTS 3am)
    assert defaults_for_kind("indoor", 3).model.groups == 8  # lower on all four indoor pairs (3an)
    assert all(defaults_for_kind(k, dof).model.groups is None for k, dof in (("c3d", 3), ("arm", 7)))


def test_the_shipped_fields_have_their_kinds_default_split():
    """The shipped fields are the ones the benchmarks report, trained at their kind's
    defaults: maze_a and the indoor plans at 8 groups of 32 (reshipped in RESULTS 2aa and 2z),
    c3d at the square 16 x 16. The split has no weights, so only the saved config can carry it."""
    from pathlib import Path

    from ntrl_core.config import defaults_for_kind
    from ntrl_core.run import Run

    root = Path(__file__).resolve().parent.parent / "pretrained"
    for name, split in (("maze_a", (8, 32)), ("indoor_0", (8, 32)), ("indoor_1", (8, 32)), ("c3d_0", (16, 16))):
        run = Run.load(root / name)
        assert (run.model.metric.a, run.model.metric.b) == split, name
        assert run.config.model.groups == defaults_for_kind(run.scene.kind, run.robot.dof).model.groups, name


def test_a_checkpoint_keeps_its_groups(tmp_path):
    """The split has no weights of its own, so only the saved config can restore it: a field
    saved at 8 groups loads at 8 with the same times, and a config the metric refuses (7 groups
    of a 64-entry latent) is a corrupt checkpoint, not a traceback."""
    from ntrl_core.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
    from ntrl_core.config import RunConfig

    cfg = RunConfig(model=ModelConfig(**{**SMALL, "groups": 4}))
    m = TimeField(2, cfg.model)
    save_checkpoint(tmp_path / "g4.pt", m, cfg.to_dict())
    loaded, _ = load_checkpoint(tmp_path / "g4.pt")
    assert (loaded.metric.a, loaded.metric.b) == (4, 16)
    q = torch.rand(5, 2) - 0.5
    with torch.no_grad():
        torch.testing.assert_close(loaded(q, q.flip(0)), m.eval()(q, q.flip(0)))
    bad = cfg.to_dict()
    bad["model"]["groups"] = 7
    save_checkpoint(tmp_path / "g7.pt", m, bad)
    with pytest.raises(CheckpointError, match="does not match"):
        load_checkpoint(tmp_path / "g7.pt")


def test_sharpness_sets_the_soft_maximum_and_mazes_default_to_30():
    """ModelConfig.sharpness is the metric's k: the group maximum comes closer to the hard
    maximum as it grows; mazes default to 30, the other kinds keep the demo's 10, and a saved
    model config without the field (runs before it existed) loads with 10."""
    from ntrl_core.config import defaults_for_kind

    x = torch.zeros(1, 64)
    y = torch.zeros(1, 64)
    y[0, ::8] = 0.1  # one entry per group of 8 differs: the hard L1-of-L-infinity is 8 * 0.1 * c
    t = {k: float(TimeField(2, ModelConfig(**{**SMALL, "sharpness": k})).metric(x, y)) for k in (10.0, 30.0, 1000.0)}
    hard = 8 * 0.1 * 0.2
    # the soft maximum of one 0.1 among seven zeros: (log(e^(0.1 k) + 7) - log 8) / k
    assert t[10.0] < 0.25 * hard and t[10.0] < t[30.0] < t[1000.0] < hard and hard - t[1000.0] < 0.03 * hard
    assert TimeField(2, ModelConfig(**{**SMALL, "sharpness": 30.0})).metric.k == 30.0
    assert defaults_for_kind("maze", 2).model.sharpness == 30.0
    assert defaults_for_kind("indoor", 3).model.sharpness == defaults_for_kind("c3d", 3).model.sharpness == 10.0
    assert defaults_for_kind("arm", 7).model.sharpness == defaults_for_kind("generic", 2).model.sharpness == 10.0
    from ntrl_core.checkpoint import load_checkpoint

    old = Path(__file__).resolve().parent / "data" / "maze_a_k10" / "checkpoint.pt"
    model, meta = load_checkpoint(old)  # maze_a's shipped field until 2026-12-24, trained before the field
    assert "sharpness" not in meta["run_config"]["model"] and model.metric.k == 10.0
