"""Losses on cases with known answers, a tiny training run that must reach a stated error,
and checkpoints that load safely or refuse clearly."""
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ntrl_core.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from ntrl_core.config import ConfigError, RunConfig
from ntrl_core.losses import Batch, LossConfig, _step_cost, mean_loss, ntrl_loss
from ntrl_core.model import ModelConfig, TimeField
from ntrl_core.robot import PointRobot
from ntrl_core.samples import SampleConfig, make_samples
from ntrl_core.scene import Scene
from ntrl_core.speed import SpeedConfig, SpeedField
from ntrl_core.train import cosine_scale, train

torch.set_num_threads(1)


class ScaledEuclid:
    """A stand-in 'model' T = k |q_s - q_g|: the exact free-space field at speed 1/k."""

    def __init__(self, k: float) -> None:
        self.k = k

    def embed(self, q, ctx=None):
        return q

    def time_from_embeddings(self, qs, qg, fs, fg):
        return self.k * (fs - fg).norm(dim=-1)

    def time_grad_embed(self, qs, qg, ctx=None):
        d = qs - qg
        n = d.norm(dim=-1)
        return self.k * n, self.k * d / n[:, None], -self.k * d / n[:, None], qs, qg

    def time_grad_one_end(self, q, other, f_other, end="s", ctx=None):
        t, gs, gg, _, _ = self.time_grad_embed(*((q, other) if end == "s" else (other, q)))
        return t, (gs if end == "s" else gg)


def _free_batch(n=256, seed=0):
    g = torch.Generator().manual_seed(seed)
    qs = torch.rand(n, 2, generator=g, dtype=torch.float64) * 0.8 - 0.4
    qg = torch.rand(n, 2, generator=g, dtype=torch.float64) * 0.8 - 0.4
    ones = torch.ones(n, dtype=torch.float64)
    nrm = torch.nn.functional.normalize(torch.randn(n, 2, generator=g, dtype=torch.float64), dim=-1)
    return Batch(qs, qg, ones, ones, nrm, nrm)


LO, HI = torch.tensor([-0.5, -0.5], dtype=torch.float64), torch.tensor([0.5, 0.5], dtype=torch.float64)


def test_exact_free_space_field_has_zero_eikonal_and_td_loss():
    _, logs = ntrl_loss(ScaledEuclid(1.0), _free_batch(), LossConfig(normal=False), LO, HI)
    assert float(logs["eikonal"]) < 1e-12
    assert float(logs["td"]) < 1e-12


class Trench(ScaledEuclid):
    """A stand-in field T = |(q_s - q_g) . e_x - 0.3| + 0.5: |grad T| = 1 everywhere but on a
    spurious valley (a convex kink at T = 0.5) that runs across the box away from the goal."""

    def __init__(self) -> None:
        super().__init__(1.0)

    def time_from_embeddings(self, qs, qg, fs, fg):
        return ((fs - fg)[:, 0] - 0.3).abs() + 0.5

    def time_grad_embed(self, qs, qg, ctx=None):
        u = (qs - qg)[:, 0] - 0.3
        gs = torch.zeros_like(qs)
        gs[:, 0] = torch.sign(u)
        return u.abs() + 0.5, gs, -gs, qs, qg


def _ones(q):
    return torch.ones(q.shape[0], dtype=q.dtype)


def test_rollout_td_is_exact_in_free_space_and_needs_the_speed():
    cfg = LossConfig(eikonal=False, td=False, normal=False, causality=False, td_cost="path",
                     rollout_steps=8, rollout_share=1.0)
    _, logs = ntrl_loss(ScaledEuclid(1.0), _free_batch(), cfg, LO, HI, speed=_ones)
    assert float(logs["rollout"]) < 1e-12
    _, logs = ntrl_loss(ScaledEuclid(2.0), _free_batch(), cfg, LO, HI, speed=_ones)
    assert float(logs["rollout"]) > 0.01  # T = 2|d| falls twice as fast as time passes
    with pytest.raises(ValueError, match="speed"):
        ntrl_loss(ScaledEuclid(1.0), _free_batch(), cfg, LO, HI)


def test_rollout_steps_of_a_real_field_follow_its_gradient_at_either_end():
    """TimeField.time_grad_one_end's fast path (one tangent pass of the moving end, the other's
    embedding reused) gives what autograd gives, for each end: the metric and NTFields' closed
    forms (NTF's T also depends on the ends directly), and IQE, an asymmetric metric with no
    closed-form gradient, which checks the generic path's choice of end; the Euclidean prior's
    direct term on the fast path too."""
    g = torch.Generator().manual_seed(3)
    q, other = torch.rand(16, 2, generator=g) - 0.5, torch.rand(16, 2, generator=g) - 0.5
    for kw in ({"metric": "l1linf"}, {"metric": "iqe"}, {"kind": "ntf"}, {"euclidean_prior": True}):
        torch.manual_seed(0)
        m = TimeField(2, ModelConfig(n_freq=8, width=16, blocks=1, latent=16, **kw))
        t_ref, gs_ref, _ = (x.detach() for x in m.time_and_grad_autograd(q, other))
        t_ref_g, _, gg_ref = (x.detach() for x in m.time_and_grad_autograd(other, q))
        with torch.no_grad():
            f_other = m.embed(other)
            t, gq = m.time_grad_one_end(q, other, f_other, "s")
            t_g, gq_g = m.time_grad_one_end(q, other, f_other, "g")
        assert torch.allclose(t, t_ref, atol=1e-6) and torch.allclose(gq, gs_ref, atol=1e-5)
        assert torch.allclose(t_g, t_ref_g, atol=1e-6) and torch.allclose(gq_g, gg_ref, atol=1e-5)


def test_rollout_huber_penalty_is_the_square_near_zero_and_linear_beyond():
    from ntrl_core.losses import _penalty

    r = torch.tensor([-2.0, -0.05, 0.0, 0.1, 3.0], dtype=torch.float64)
    assert torch.equal(_penalty(r, None), r**2)
    assert _penalty(r, 0.1).tolist() == pytest.approx([0.39, 0.0025, 0.0, 0.01, 0.59])
    # the same slope either side of the knee: the penalty is smooth there
    x = torch.tensor([0.1], dtype=torch.float64, requires_grad=True)
    (g_in,) = torch.autograd.grad(_penalty(x - 1e-9, 0.1).sum(), x)
    (g_out,) = torch.autograd.grad(_penalty(x + 1e-9, 0.1).sum(), x)
    assert float(g_in) == pytest.approx(float(g_out), rel=1e-6)


def test_rollout_td_sees_a_spurious_valley_from_farther_than_the_one_step_td():
    batch = _free_batch(n=2000)
    gap = ((batch.qs - batch.qg)[:, 0] - 0.3).abs()  # distance of the start from the valley
    common = dict(eikonal=False, normal=False, causality=False, td_cost="path")
    _, one = ntrl_loss(Trench(), batch, LossConfig(td=True, **common), LO, HI, speed=_ones, per_pair=True)
    _, n = ntrl_loss(Trench(), batch, LossConfig(td=False, rollout_steps=10, rollout_share=1.0, **common),
                     LO, HI, speed=_ones, per_pair=True)
    band = (gap > 0.05) & (gap < 0.15)  # beyond one TD step (0.02) of the valley, within ten
    far = gap > 0.25
    assert float(one["per_pair"][band].max()) < 1e-12  # one step never crosses the kink
    # ten steps reach the valley, cross it and stall there while their cost grows: T looks too low
    assert float(n["per_pair"][band].min()) > 1e-3 * 0.02**2 and float(n["per_pair"][far].max()) < 1e-12
    # only the stalled: those that fold back within half their path (from closer than 0.1 here)
    cfg = LossConfig(td=False, rollout_steps=10, rollout_share=1.0, rollout_stalls_only=True, **common)
    _, st = ntrl_loss(Trench(), batch, cfg, LO, HI, speed=_ones, per_pair=True)
    near = (gap > 0.02) & (gap < 0.08)
    assert float(st["per_pair"][near].min()) > 1e-3 * 0.02**2
    assert float(st["per_pair"][(gap > 0.12) & (gap < 0.15)].max()) == 0.0
    assert torch.equal(st["per_pair"][near], n["per_pair"][near])


class Slope(ScaledEuclid):
    """A stand-in field T = 2 - x_s + x_g, whose descent at each end points out through a wall of
    the box when the start sits on the upper x bound and the goal on the lower."""

    def __init__(self) -> None:
        super().__init__(1.0)

    def time_from_embeddings(self, qs, qg, fs, fg):
        return 2.0 - fs[:, 0] + fg[:, 0]

    def time_grad_embed(self, qs, qg, ctx=None):
        e = torch.zeros_like(qs)
        e[:, 0] = 1.0
        return self.time_from_embeddings(qs, qg, qs, qg), -e, e, qs, qg


@pytest.mark.parametrize("td_cost", ["start", "path"])
def test_a_td_step_clamped_at_the_bounds_costs_only_the_length_it_moved(td_cost):
    b = _free_batch(64)
    qs, qg = b.qs.clone(), b.qg.clone()
    qs[:32, 0], qg[:32, 0] = 0.5, -0.5  # on the walls: the steps cannot move at all
    qs[32:, 0], qg[32:, 0] = 0.49, -0.49  # half a step from them: a clamped half step
    batch = Batch(qs, qg, b.ss, b.sg, b.ns, b.ng)
    cfg = LossConfig(eikonal=False, normal=False, causality=False, td_cost=td_cost)
    _, logs = ntrl_loss(Slope(), batch, cfg, LO, HI, speed=_ones)
    # charging the full h = 0.02 would leave a residual of 0.02 or 0.01 at each end
    assert float(logs["td"]) < 1e-20


def test_wrong_speed_is_penalised_by_eikonal_and_td():
    _, logs = ntrl_loss(ScaledEuclid(2.0), _free_batch(), LossConfig(normal=False), LO, HI)
    # sqrt(S* |grad T|) = sqrt(2): (sqrt 2 - 1)^2 at both ends
    assert float(logs["eikonal"]) == pytest.approx(2 * (2**0.5 - 1) ** 2, rel=1e-9)
    # with T = 2|d|, a step h costs 2h in T but h / S* = h by the speed: residual h per end
    assert float(logs["td"]) == pytest.approx(2 * 0.02**2, rel=0.05)


def test_path_costed_td_is_exact_in_free_space_and_needs_the_speed():
    cfg = LossConfig(normal=False, td_cost="path", td_points=4)
    speed = lambda q: torch.ones(len(q), dtype=q.dtype)  # noqa: E731
    _, logs = ntrl_loss(ScaledEuclid(1.0), _free_batch(), cfg, LO, HI, speed=speed)
    assert float(logs["td"]) < 1e-12
    with pytest.raises(ValueError, match="speed"):
        ntrl_loss(ScaledEuclid(1.0), _free_batch(), cfg, LO, HI)


class Valley(ScaledEuclid):
    """T = |q_s - q_g| - dip(q_s) - dip(q_g), dip(q) = 0.5 max(0, 0.1 - |q - p|): free-space
    distance with a sharp dip (a spurious minimum, a convex kink) of depth 0.05 around p."""

    def __init__(self, p) -> None:
        super().__init__(1.0)
        self.p = torch.as_tensor(p, dtype=torch.float64)

    def time_from_embeddings(self, qs, qg, fs, fg):
        dip = lambda q: 0.5 * torch.relu(0.1 - (q - self.p).norm(dim=-1))  # noqa: E731
        return (fs - fg).norm(dim=-1) - dip(fs) - dip(fg)

    def time_grad_embed(self, qs, qg, ctx=None):
        _, gs, gg, fs, fg = super().time_grad_embed(qs, qg)  # (the gradients go unused here)
        return self.time_from_embeddings(qs, qg, qs, qg), gs, gg, fs, fg


def test_semiconcavity_term_spares_the_true_field_and_charges_a_spurious_valley():
    """L_SC: the free-space distance is semiconcave (D2 <= h^2 / r), so away from its goal
    nothing is charged; a dip cut into it is a convex kink and is; where S* < 1 nothing is."""
    g = torch.Generator().manual_seed(1)
    n = 512
    qs = torch.rand(n, 2, generator=g, dtype=torch.float64) * 0.8 - 0.4
    qg = torch.full((n, 2), 0.45, dtype=torch.float64)
    ones = torch.ones(n, dtype=torch.float64)
    nrm = torch.nn.functional.normalize(torch.randn(n, 2, generator=g, dtype=torch.float64), dim=-1)
    far = Batch(qs, qg, ones, ones, nrm, nrm)
    cfg = LossConfig(eikonal=False, td=False, normal=False, causality=False, semiconcave=True)
    one = lambda q: torch.ones(len(q), dtype=q.dtype)  # noqa: E731
    _, logs = ntrl_loss(ScaledEuclid(1.0), far, cfg, LO, HI, speed=one)
    assert float(logs["semiconcave"]) == 0.0
    # the dip's bottom p is a cone of slope 0.5 (its rim is a ridge, concave): D2 / h = 1 at p,
    # above the 0.3 tolerance
    near_p = Batch(torch.tensor([[0.0, 0.0]], dtype=torch.float64).expand(n, 2).contiguous(), qg,
                   ones, ones, nrm, nrm)
    torch.manual_seed(0)
    _, logs = ntrl_loss(Valley([0.0, 0.0]), near_p, cfg, LO, HI, speed=one)
    assert float(logs["semiconcave"]) > 1e-3
    slow = lambda q: torch.full((len(q),), 0.5, dtype=q.dtype)  # noqa: E731
    _, logs = ntrl_loss(Valley([0.0, 0.0]), near_p, cfg, LO, HI, speed=slow)
    assert float(logs["semiconcave"]) == 0.0
    with pytest.raises(ValueError, match="speed"):
        ntrl_loss(ScaledEuclid(1.0), far, cfg, LO, HI)


def test_viscosity_and_semiconcavity_at_one_step_embed_the_shifted_ends_once():
    calls = []

    class Counting(ScaledEuclid):
        def embed(self, q, ctx=None):
            calls.append(len(q))
            return q

    one = lambda q: torch.ones(len(q), dtype=q.dtype)  # noqa: E731
    batch = _free_batch(n=64)
    for steps, embeds in ((0.01, [256]), (0.02, [256, 256])):  # the Laplacian's step is 0.01
        calls.clear()
        cfg = LossConfig(td=False, normal=False, viscosity=1e-3, semiconcave=True, semiconcave_step=steps)
        _, logs = ntrl_loss(Counting(1.0), batch, cfg, LO, HI, speed=one)
        assert calls == embeds and torch.isfinite(logs["eikonal"]) and torch.isfinite(logs["semiconcave"])


def test_path_costed_td_step_pays_for_a_wall_thinner_than_the_step():
    # a slab 0.004 < x < 0.016 at speed 0.01, free space (speed 1) elsewhere; a step of 0.02
    # from x = 0 across it: the demo's cost sees only the start's speed
    def speed(q):
        inside = (q[:, 0] > 0.004) & (q[:, 0] < 0.016)
        return torch.where(inside, 0.01, 1.0).to(q.dtype)

    q = torch.zeros(3, 2, dtype=torch.float64)
    q1 = q + torch.tensor([0.02, 0.0], dtype=torch.float64)
    s0 = torch.ones(3, dtype=torch.float64)
    start = _step_cost(q, q1, s0, 0.02, LossConfig(td_cost="start"), None)
    path = _step_cost(q, q1, s0, 0.02, LossConfig(td_cost="path", td_points=5), speed)
    assert torch.allclose(start, torch.full((3,), 0.02, dtype=torch.float64))
    # trapezoid over x = 0, .005, .01, .015, .02: speeds 1, .01, .01, .01, 1
    assert torch.allclose(path, torch.full((3,), 0.02 * (0.5 + 300 + 0.5) / 4, dtype=torch.float64))
    with pytest.raises(ValueError, match="td_cost"):
        _step_cost(q, q1, s0, 0.02, LossConfig(td_cost="mid"), speed)


def test_cosine_schedule_runs_from_one_to_the_final_ratio():
    assert cosine_scale(0.0, 0.05) == pytest.approx(1.0)
    assert cosine_scale(0.5, 0.05) == pytest.approx(0.525)
    assert cosine_scale(1.0, 0.05) == pytest.approx(0.05)
    assert cosine_scale(3.0, 0.05) == pytest.approx(0.05)  # a run past its time budget stays at the floor


def test_normal_loss_vanishes_when_motion_leaves_the_obstacle_along_its_normal():
    b = _free_batch()
    d = b.qs - b.qg
    b.ns = -d / d.norm(dim=-1, keepdim=True)  # grad_qs T = +d/|d|, so S* grad T + n = 0
    b.ng = -b.ns
    b.ss = b.sg = torch.full_like(b.ss, 0.5)
    cfg = LossConfig(eikonal=False, td=False, causality=False)
    # T = 2|d| at S* = 0.5 is exact
    _, logs = ntrl_loss(ScaledEuclid(2.0), b, cfg, LO, HI)
    assert float(logs["normal"]) < 1e-20
    b.ns = -b.ns
    _, logs = ntrl_loss(ScaledEuclid(2.0), b, cfg, LO, HI)
    assert float(logs["normal"]) > 1.0


def test_mazes_weigh_the_normal_term_at_a_fifth_ease_the_eikonal_one_average_longer_and_a_config_can_restore_them():
    from ntrl_core.config import defaults_for_kind

    maze = defaults_for_kind("maze", 2)
    assert maze.loss.w_normal == 2e-4
    assert (maze.loss.w_eikonal, maze.loss.w_eikonal_end) == (0.01, 3e-3)  # along the cosine (3y)
    for kind in ("indoor", "c3d"):
        other = defaults_for_kind(kind, 3).loss
        assert other.w_normal == 1e-3 and other.w_eikonal_end is None
    restored = RunConfig.from_dict({"loss": {"w_normal": 1e-3, "w_eikonal_end": None}}, base=maze)
    assert restored.loss.w_normal == 1e-3 and restored.loss.w_eikonal_end is None
    assert restored.model.sharpness == 30.0  # the rest stays
    assert maze.train.ema_decay == defaults_for_kind("c3d", 3).train.ema_decay == 0.9  # 3af
    assert maze.roadmap.weight == defaults_for_kind("c3d", 3).roadmap.weight == 0.25  # 3ac, 3ae
    assert defaults_for_kind("indoor", 3).roadmap.weight == 1.0


def test_causality_weight_downweights_long_pairs():
    cfg = LossConfig(td=False, normal=False)
    far = ScaledEuclid(2.0)
    loss_c, _ = ntrl_loss(far, _free_batch(), cfg, LO, HI)
    cfg.causality = False
    loss_nc, _ = ntrl_loss(far, _free_batch(), cfg, LO, HI)
    assert 0 < float(loss_c) < float(loss_nc)


def test_causality_weights_of_mean_one_reorder_pairs_without_scaling_the_loss():
    """Per pair, the weighted loss is the unweighted one times exp(-lambda T) / its batch mean:
    the near pairs still count more than the far, and the weights average to one."""
    batch, far = _free_batch(), ScaledEuclid(2.0)
    base = dict(td=False, normal=False)
    _, raw = ntrl_loss(far, batch, LossConfig(causality=False, **base), LO, HI, per_pair=True)
    _, plain = ntrl_loss(far, batch, LossConfig(**base), LO, HI, per_pair=True)
    _, one = ntrl_loss(far, batch, LossConfig(causality_mean_one=True, **base), LO, HI, per_pair=True)
    w_plain, w_one = plain["per_pair"] / raw["per_pair"], one["per_pair"] / raw["per_pair"]
    assert float(w_plain.mean()) < 0.9  # the paper's weight scales the loss down
    assert float(w_one.mean()) == pytest.approx(1.0, rel=1e-4)
    torch.testing.assert_close(w_one, w_plain / w_plain.mean(), rtol=1e-4, atol=1e-6)


def test_the_causality_lambda_passed_in_replaces_the_configs():
    batch, far = _free_batch(), ScaledEuclid(2.0)
    for lam in (0.0, 0.5, 2.0):
        want, _ = ntrl_loss(far, batch, LossConfig(td=False, normal=False, lambda_c=lam), LO, HI)
        got, _ = ntrl_loss(far, batch, LossConfig(td=False, normal=False, lambda_c=0.5), LO, HI,
                           lambda_c=torch.tensor(lam))
        assert float(got) == pytest.approx(float(want), rel=1e-6)
    # lambda 0 is no weight at all
    off, _ = ntrl_loss(far, batch, LossConfig(td=False, normal=False, causality=False), LO, HI)
    zero, _ = ntrl_loss(far, batch, LossConfig(td=False, normal=False), LO, HI, lambda_c=torch.tensor(0.0))
    assert float(zero) == pytest.approx(float(off), rel=1e-6)


def test_causality_lambda_follows_the_cosine_to_its_end_value():
    from ntrl_core.train import scheduled_value

    assert scheduled_value(0.3, 0.5, None) == 0.5
    assert scheduled_value(0.0, 0.5, 0.0) == pytest.approx(0.5)
    assert scheduled_value(0.5, 0.5, 0.0) == pytest.approx(0.25)
    assert scheduled_value(1.0, 0.5, 0.1) == pytest.approx(0.1)
    assert scheduled_value(2.0, 0.5, 0.1) == pytest.approx(0.1)  # past a time budget: stays at the end value
    lams = [scheduled_value(f, 0.5, 0.0) for f in np.linspace(0, 1, 9)]
    assert all(a > b for a, b in zip(lams, lams[1:]))


@pytest.mark.parametrize("name,schedule,want,tol", [
    ("lambda_c", {"lambda_c_end": 0.1}, (0.5, 0.3, 0.1), 2e-6),
    ("w_eikonal", {"w_eikonal": 0.02, "w_eikonal_end": 0.0}, (0.02, 0.01, 0.0), 1e-8),
    ("w_normal", {"w_normal": 1e-3, "w_normal_end": 0.0}, (1e-3, 5e-4, 0.0), 2e-9),
    ("w_td", {"w_td": 3e-3, "w_td_end": 0.0}, (3e-3, 1.5e-3, 0.0), 5e-9),
])
def test_training_with_an_end_value_logs_and_uses_the_scheduled_setting(tmp_path, monkeypatch, name, schedule,
                                                                         want, tol):
    """loss.lambda_c_end, w_eikonal_end, w_normal_end and w_td_end: the setting follows the cosine, is logged per
    epoch and reaches ntrl_loss; without an end value ntrl_loss gets None (the config's own)."""
    import ntrl_core.train as train_mod

    used = []
    real = train_mod.ntrl_loss

    def spy(*a, **k):
        used.append(k.get(name))
        return real(*a, **k)

    monkeypatch.setattr(train_mod, "ntrl_loss", spy)
    robot = PointRobot(Scene(2, [0, 0], [1, 1]))
    speed = SpeedField(robot, SpeedConfig(), "generic")
    samples = make_samples(robot, speed, SampleConfig(n_pairs=1000, cache_dir=str(tmp_path)))
    cfg = RunConfig()
    cfg.model = ModelConfig(n_freq=8, width=16, blocks=1, latent=16)
    cfg.train.epochs, cfg.train.batch_size, cfg.train.steps_per_epoch = 5, 128, 2
    _, records = train(robot, samples, cfg, progress=False, speed=speed)
    assert used == [None] * 10 and name not in records[0]  # constant: the config's own value
    used.clear()
    for k, v in schedule.items():
        setattr(cfg.loss, k, v)
    _, records = train(robot, samples, cfg, progress=False, speed=speed)
    vals = [r[name] for r in records]
    assert [vals[0], vals[2], vals[-1]] == pytest.approx(list(want), abs=1e-9)
    assert [float(x) for x in used] == pytest.approx([v for v in vals for _ in range(2)], abs=tol)


def test_the_eikonal_weight_passed_in_replaces_the_configs():
    batch, far = _free_batch(), ScaledEuclid(2.0)  # |grad T| = 2: L_E is far from zero
    for w in (0.0, 0.01, 0.5):
        want, _ = ntrl_loss(far, batch, LossConfig(td=False, normal=False, w_eikonal=w), LO, HI)
        got, _ = ntrl_loss(far, batch, LossConfig(td=False, normal=False, w_eikonal=0.01), LO, HI,
                           w_eikonal=torch.tensor(w))
        assert float(got) == pytest.approx(float(want), rel=1e-6)
    heavy, _ = ntrl_loss(far, batch, LossConfig(td=False, normal=False), LO, HI, w_eikonal=torch.tensor(0.5))
    light, _ = ntrl_loss(far, batch, LossConfig(td=False, normal=False), LO, HI, w_eikonal=torch.tensor(0.01))
    assert float(heavy) > 10 * float(light) > 0


def test_the_normal_weight_passed_in_replaces_the_configs():
    batch, far = _free_batch(), ScaledEuclid(2.0)  # S* grad T is far from -n: L_N is far from zero
    off = dict(eikonal=False, td=False, causality=False)
    for w in (0.0, 1e-3, 0.5):
        want, _ = ntrl_loss(far, batch, LossConfig(**off, w_normal=w), LO, HI)
        got, _ = ntrl_loss(far, batch, LossConfig(**off, w_normal=1e-3), LO, HI, w_normal=torch.tensor(w))
        assert float(got) == pytest.approx(float(want), rel=1e-6)
    assert float(ntrl_loss(far, batch, LossConfig(**off), LO, HI, w_normal=torch.tensor(0.5))[0]) > 100 * float(
        ntrl_loss(far, batch, LossConfig(**off), LO, HI, w_normal=torch.tensor(1e-3))[0]) > 0


def test_the_td_weight_passed_in_replaces_the_configs():
    batch, far = _free_batch(), ScaledEuclid(2.0)  # a step of h lowers T by 2h and costs h: L_TD is far from zero
    off = dict(eikonal=False, normal=False, causality=False)
    for w in (0.0, 3e-3, 0.5):
        want, _ = ntrl_loss(far, batch, LossConfig(**off, w_td=w), LO, HI)
        got, _ = ntrl_loss(far, batch, LossConfig(**off, w_td=3e-3), LO, HI, w_td=torch.tensor(w))
        assert float(got) == pytest.approx(float(want), rel=1e-6)
    assert float(ntrl_loss(far, batch, LossConfig(**off), LO, HI, w_td=torch.tensor(0.0))[0]) == 0.0


def test_tiny_training_run_learns_free_space_to_stated_error(tmp_path):
    """Free space with constant speed: T must approach |q_s - q_g| (rel. error below 8 %)."""
    scene = Scene(2, [0, 0], [1, 1])
    robot = PointRobot(scene)
    speed = SpeedField(robot, SpeedConfig(d_min=0.001, d_max=0.002), "generic")  # S* = 1 almost everywhere
    cfg = RunConfig()
    cfg.model = ModelConfig(n_freq=16, width=48, blocks=1, latent=64, sigma=0.5)
    cfg.train.epochs, cfg.train.batch_size, cfg.train.steps_per_epoch, cfg.train.lr = 60, 256, 5, 3e-3
    cfg.samples = SampleConfig(n_pairs=4000, cache_dir=str(tmp_path))
    samples = make_samples(robot, speed, cfg.samples)
    model, records = train(robot, samples, cfg, tmp_path / "run", progress=False)
    g = torch.Generator().manual_seed(9)
    qs, qg = torch.rand(500, 2, generator=g) * 0.8 - 0.4, torch.rand(500, 2, generator=g) * 0.8 - 0.4
    with torch.no_grad():
        rel = float((model(qs, qg) - (qs - qg).norm(dim=-1)).abs().mean() / (qs - qg).norm(dim=-1).mean())
    assert rel < 0.08, rel
    assert records[-1]["loss"] < records[0]["loss"]
    assert (tmp_path / "run" / "log.jsonl").read_text().count("\n") == len(records)
    # the checkpoint round-trips to the same field
    loaded, meta = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    with torch.no_grad():
        assert torch.allclose(loaded(qs, qg), model(qs, qg))
    assert meta["run_config"]["model"]["width"] == 48


def test_sample_cache_keeps_the_recently_used_within_its_size(tmp_path):
    import os
    import time

    robot = PointRobot(Scene(2, [0, 0], [1, 1]))
    speed = SpeedField(robot, SpeedConfig(), "maze")
    cfgs = [SampleConfig(n_pairs=1000, seed=k, cache_dir=str(tmp_path), cache_max_mb=0.1) for k in range(3)]
    make_samples(robot, speed, cfgs[0])
    size = next(tmp_path.glob("samples-*.npz")).stat().st_size
    assert 0.034e6 < size < 0.05e6  # so 0.1 MB holds two entries, not three
    first = next(tmp_path.glob("samples-*.npz"))
    os.utime(first, (time.time() - 100, time.time() - 100))
    make_samples(robot, speed, cfgs[1])
    second = next(f for f in tmp_path.glob("samples-*.npz") if f != first)
    os.utime(second, (time.time() - 200, time.time() - 200))
    make_samples(robot, speed, cfgs[0])  # a cache hit: the first is recent again
    make_samples(robot, speed, cfgs[2])  # over the limit: the least recently used goes
    left = set(tmp_path.glob("samples-*.npz"))
    assert first in left and second not in left and len(left) == 2
    # the entry just written stays even when it alone exceeds the limit
    tiny = SampleConfig(n_pairs=1000, seed=9, cache_dir=str(tmp_path), cache_max_mb=0.0)
    make_samples(robot, speed, tiny)
    assert len(list(tmp_path.glob("samples-*.npz"))) == 1


def test_samples_are_cached_and_repeatable(tmp_path, monkeypatch):
    import ntrl_core.samples as samples

    scene = Scene(2, [0, 0], [1, 1])
    robot = PointRobot(scene)
    speed = SpeedField(robot, SpeedConfig(), "maze")
    cfg = SampleConfig(n_pairs=1000, cache_dir=str(tmp_path))
    a = make_samples(robot, speed, cfg)
    assert len(list(tmp_path.glob("samples-*.npz"))) == 1
    b = make_samples(robot, speed, cfg)
    assert torch.equal(a.qs, b.qs) and torch.equal(a.ns, b.ns)
    assert len(list(tmp_path.glob("samples-*.npz"))) == 1
    # a changed builder never reads an older builder's entry
    monkeypatch.setattr(samples, "SAMPLES_BUILDER", samples.SAMPLES_BUILDER + 1)
    make_samples(robot, speed, cfg)
    assert len(list(tmp_path.glob("samples-*.npz"))) == 2
    lo, hi = torch.tensor(robot.lower, dtype=torch.float32), torch.tensor(robot.upper, dtype=torch.float32)
    assert torch.all(a.qg >= lo - 1e-6) and torch.all(a.qg <= hi + 1e-6)
    # near-obstacle share: walls are obstacles, so about half the starts lie in the band
    d = torch.minimum(a.qs - lo, hi - a.qs).amin(-1)
    d2 = torch.minimum(a.qg - lo, hi - a.qg).amin(-1)
    band = ((d > 0.0025) & (d < 0.025)) | ((d2 > 0.0025) & (d2 < 0.025))
    assert band.float().mean() > 0.45


def test_corrupt_or_foreign_checkpoints_are_refused(tmp_path):
    m = TimeField(2, ModelConfig(n_freq=8, width=16, blocks=1, latent=16))
    good = tmp_path / "good.pt"
    save_checkpoint(good, m, RunConfig(model=ModelConfig(n_freq=8, width=16, blocks=1, latent=16)).to_dict())
    load_checkpoint(good)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(bad)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError):
        load_checkpoint(garbage)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(CheckpointError, match="not an ntrl checkpoint"):
        load_checkpoint(foreign)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=4096), st.integers(0, 3))
def test_any_bytes_are_a_checkpoint_or_a_clear_error(tmp_path, blob, cut):
    """Junk, truncated or bit-flipped files: CheckpointError, never another exception."""
    m = TimeField(2, ModelConfig(n_freq=8, width=16, blocks=1, latent=16))
    good = tmp_path / "good.pt"
    save_checkpoint(good, m, RunConfig(model=ModelConfig(n_freq=8, width=16, blocks=1, latent=16)).to_dict())
    raw = bytearray(good.read_bytes())
    if cut == 1:
        raw = raw[: len(blob) % len(raw)]
    elif cut == 2 and blob:
        for i, b in enumerate(blob[:64]):
            raw[(i * 7919 + b) % len(raw)] ^= 1 + b % 255
    elif cut == 3:
        raw = bytearray(blob)
    if cut == 0:
        raw = bytearray(blob[:1]) + raw[1:]
    bad = tmp_path / "bad.pt"
    bad.write_bytes(bytes(raw))
    try:
        load_checkpoint(bad)
    except CheckpointError:
        pass


def test_pickled_code_in_a_checkpoint_is_never_run(tmp_path):
    class Evil:
        def __reduce__(self):
            return (exec, ("raise SystemExit('pwned')",))

    p = tmp_path / "evil.pt"
    torch.save({"format": "ntrl-checkpoint-v1", "x": Evil()}, p)
    with pytest.raises(CheckpointError):
        load_checkpoint(p)


def test_config_rejects_unknown_keys(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("train: {epochs: 3, learning_rate: 1}\n")
    with pytest.raises(ConfigError, match="learning_rate"):
        RunConfig.from_yaml(p)
    p.write_text("train: [1, 2]\n")
    with pytest.raises(ConfigError, match="mapping"):
        RunConfig.from_yaml(p)
    p.write_text("model: {width: 64}\n")
    assert RunConfig.from_yaml(p).model.width == 64
    assert np.isclose(RunConfig.from_yaml(p).train.lr, 4e-3)


@pytest.mark.parametrize("text, match", [("loss: {td_cost: mid}", "td_cost"),
                                         ("loss: {td_points: 1}", "td_points"),
                                         ("train: {lr_schedule: linear}", "lr_schedule"),
                                         ("train: {input_grad: finite}", "input_grad"),
                                         ("train: {compile: true, input_grad: autograd}", "compile"),
                                         ("model: {high_share: 1.5}", "high_share"),
                                         ("model: {kind: factorised}", "model.kind"),
                                         ("model: {metric: foo}", "model.metric"),
                                         ("model: {kind: ntf, euclidean_prior: true}", "euclidean_prior"),
                                         ("train: {val_pairs: -1, eval_every: 10}", "val_pairs"),
                                         ("train: {priority: -1}", "priority"),
                                         ("train: {priority: 1, priority_uniform: 2}", "priority"),
                                         ("model: {grid_levels: 4, grid_min_res: 64, grid_max_res: 16}", "grid"),
                                         ("model: {grid_levels: -2}", "grid_levels"),
                                         ("train: {wall_speed_start: 0}", "wall_speed"),
                                         ("loss: {rollout_steps: -1}", "rollout"),
                                         ("loss: {rollout_steps: 4, rollout_share: 0}", "rollout"),
                                         ("loss: {rollout_steps: 4, rollout_huber: 0}", "rollout"),
                                         ("train: {wall_speed_start: 0.5, wall_speed_until: 1.5}", "wall_speed"),
                                         ("train: {eval_grid: 64, eval_ref_grid: 32}", "eval_ref_grid"),
                                         ("train: {eval_ref_grid: 256.5}", "eval_ref_grid"),
                                         ("train: {rollback_max_repeats: -1}", "rollback_max_repeats"),
                                         ("train: {eval_goals: 0}", "eval_goals"),
                                         ("train: {epochs: 0}", "train.epochs"),
                                         ("train: {epochs: 2.5}", "train.epochs"),
                                         ("train: {batch_size: 0}", "batch_size"),
                                         ("train: {steps_per_epoch: -1}", "steps_per_epoch"),
                                         ("train: {eval_every: -5}", "eval_every"),
                                         ("train: {eval_grid: 1}", "eval_grid"),
                                         ("train: {lr: 0}", "train.lr"),
                                         ("train: {lr: abc}", "train.lr"),
                                         ("train: {time_budget_s: 0}", "time_budget_s"),
                                         ("loss: {lambda_c_end: -0.1}", "lambda_c"),
                                         ("loss: {lambda_c: -1}", "lambda_c"),
                                         ("loss: {w_eikonal_end: -0.01}", "w_eikonal"),
                                         ("loss: {w_eikonal: -1}", "w_eikonal"),
                                         ("loss: {w_normal_end: -1.0e-4}", "w_normal"),
                                         ("loss: {w_normal: -1}", "w_normal"),
                                         ("loss: {w_td_end: -1.0e-3}", "w_td")])
def test_config_rejects_values_that_cannot_work(tmp_path, text, match):
    p = tmp_path / "c.yaml"
    p.write_text(text + "\n")
    with pytest.raises(ConfigError, match=match):
        RunConfig.from_yaml(p)


def test_train_refuses_a_config_built_in_code_that_cannot_work():
    cfg = RunConfig()
    cfg.loss.td_cost = "mid"
    with pytest.raises(ConfigError, match="td_cost"):
        train(PointRobot(Scene(2, [0, 0], [1, 1])), _free_batch(), cfg, progress=False)


def test_point_cloud_model_trains_on_several_scenes_at_once(tmp_path):
    """The generalising model: one network, two scenes, each step conditioned on each cloud."""
    from ntrl_core.scene.boxes import Boxes

    rng = np.random.default_rng(0)
    robots, samples, clouds = [], [], []
    for cx in (0.3, 0.7):
        scene = Scene(2, [0, 0], [1, 1], [Boxes(np.array([[cx, 0.5]]), np.array([[0.1, 0.4]]))])
        robot = PointRobot(scene)
        speed = SpeedField(robot, SpeedConfig(), "generic")
        robots.append(robot)
        samples.append(make_samples(robot, speed, SampleConfig(n_pairs=2000, cache_dir=str(tmp_path))))
        clouds.append(torch.as_tensor(scene.surface_samples(256, rng), dtype=torch.float32))
    cfg = RunConfig()
    cfg.model = ModelConfig(n_freq=16, width=32, blocks=1, latent=64, point_cloud=True, tokens=8, token_dim=16)
    cfg.train.epochs, cfg.train.batch_size, cfg.train.steps_per_epoch = 12, 256, 4
    model, records = train(robots, samples, cfg, progress=False, cloud=clouds)
    assert records[-1]["loss"] < records[0]["loss"]
    # the field now depends on which scene's cloud conditions it
    q = torch.tensor([[0.2, -0.1]])
    with torch.no_grad():
        t = [float(model(q, -q, model.encode_cloud(c))) for c in clouds]
    assert abs(t[0] - t[1]) > 1e-4
    with pytest.raises(ValueError, match="point-cloud model"):
        cfg.model = ModelConfig(n_freq=8, width=16, blocks=1, latent=16)
        train(robots, samples, cfg, progress=False)


def test_the_epoch_that_ends_a_time_budgeted_run_is_evaluated(tmp_path):
    scene = Scene(2, [0, 0], [1, 1])
    robot = PointRobot(scene)
    speed = SpeedField(robot, SpeedConfig(), "generic")
    cfg = RunConfig()
    cfg.model = ModelConfig(n_freq=8, width=16, blocks=1, latent=16)
    cfg.train.epochs, cfg.train.batch_size, cfg.train.steps_per_epoch = 1000, 64, 1
    cfg.train.eval_every, cfg.train.time_budget_s = 1000, 0.5
    samples = make_samples(robot, speed, SampleConfig(n_pairs=500, cache_dir=str(tmp_path)))
    calls = []
    _, records = train(robot, samples, cfg, tmp_path / "run", progress=False,
                       evaluator=lambda m: calls.append(1) or {"rel_error": 0.5})
    assert len(records) < 1000 and len(calls) == 1 and "rel_error" in records[-1]


def test_held_out_pairs_are_never_trained_on_and_their_loss_is_logged(tmp_path):
    """The last val_pairs samples are poisoned with NaN: training on them would make the loss
    NaN (or roll back); held out, only val_loss sees them. seen_loss is the trained pairs'."""
    robot = PointRobot(Scene(2, [0, 0], [1, 1]))
    samples = _free_batch(n=600)
    samples = Batch(*(x.float() for x in (samples.qs, samples.qg, samples.ss, samples.sg, samples.ns, samples.ng)))
    samples.ss[-100:] = float("nan")
    cfg = RunConfig()
    cfg.model = ModelConfig(n_freq=8, width=16, blocks=1, latent=16)
    cfg.train.epochs, cfg.train.batch_size, cfg.train.steps_per_epoch = 6, 64, 3
    cfg.train.eval_every, cfg.train.val_pairs = 3, 100
    cfg.train.rollback = False
    _, records = train(robot, samples, cfg, progress=False)
    assert all(np.isfinite(r["loss"]) for r in records)
    assert [r["epoch"] for r in records if "val_loss" in r] == [3, 6]
    assert np.isnan(records[-1]["val_loss"]) and np.isfinite(records[-1]["seen_loss"])
    with pytest.raises(ValueError, match="val_pairs"):
        cfg.train.val_pairs = 600
        train(robot, samples, cfg, progress=False)
    with pytest.raises(ConfigError, match="val_pairs"):
        cfg.train.val_pairs, cfg.train.eval_every = 10, 0
        train(robot, samples, cfg, progress=False)


def test_mean_loss_in_uneven_chunks_equals_the_loss_of_the_whole_batch():
    m = TimeField(2, ModelConfig(n_freq=8, width=16, blocks=1, latent=16))
    b = _free_batch(n=256)
    b = Batch(*(x.float() for x in (b.qs, b.qg, b.ss, b.sg, b.ns, b.ng)))
    lo, hi = LO.float(), HI.float()
    whole, terms = ntrl_loss(m, b, LossConfig(), lo, hi, input_grad="autograd")
    got = mean_loss(m, b, LossConfig(), lo, hi, chunk=100)  # 100 + 100 + 56
    assert got["loss"] == pytest.approx(float(whole), rel=1e-5)
    for k, v in terms.items():
        assert got[k] == pytest.approx(float(v), rel=1e-5)


NTF_TERMS = {"td": False, "normal": False, "causality": False}


@pytest.mark.parametrize("model,terms", [({}, {}), ({"kind": "ntf"}, NTF_TERMS),
                                         ({"kind": "ntf"}, {**NTF_TERMS, "viscosity": 1e-3})])
def test_the_loss_is_the_same_whichever_way_it_gets_grad_t(model, terms, monkeypatch):
    """train.input_grad picks autograd's double backward or forward tangents for grad_q T: the
    loss and its weight gradients must not depend on it (ours, NTF, P-NTF's viscosity). The
    tangent path takes no input gradient by autograd: torch.compile (train.compile) cannot trace
    a double backward, which NTF models used to take on either path."""
    m = TimeField(2, ModelConfig(n_freq=16, width=32, blocks=2, latent=64, **model)).double()
    b = _free_batch()
    out = {}
    for how in ("tangent", "autograd"):
        m.zero_grad()
        torch.manual_seed(1)  # the viscosity's random directions
        with monkeypatch.context() as mp:
            if how == "tangent":
                mp.setattr(m, "time_and_grad_autograd", None)  # called, it would raise
            loss, _ = ntrl_loss(m, b, LossConfig(**terms), LO, HI, input_grad=how)
        loss.backward()
        out[how] = (loss.detach(), torch.cat([p.grad.flatten() for p in m.parameters() if p.grad is not None]))
    torch.testing.assert_close(out["tangent"][0], out["autograd"][0], rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(out["tangent"][1], out["autograd"][1], rtol=1e-7, atol=1e-10)
    with pytest.raises(ValueError, match="input_grad"):
        ntrl_loss(m, b, LossConfig(), LO, HI, input_grad="finite")


def test_viscosity_laplacians_estimate_the_laplacian_at_each_end():
    """P-NTFields' viscosity term: the finite-difference Hutchinson estimate dof * v^T H v, one
    random direction per sample, averages to the Laplacian of T in q_s and in q_g. Checked on a
    smooth T with a known answer (the learned fields have near-kinks where central differences
    converge slowly: the L1 metric's |.| is smoothed at the scale of sqrt(eps))."""
    from ntrl_core.losses import _laplacians_fd

    a = torch.tensor([1.0, 3.0], dtype=torch.float64)

    class Smooth:  # embed = identity; T = (qs - qg)^T diag(a) (qs - qg) + sum(sin(qs))
        def embed(self, q, ctx=None):
            return q

        def time_from_embeddings(self, qs, qg, fs, fg):
            return ((fs - fg) ** 2 * a).sum(-1) + torch.sin(fs).sum(-1)

    m, n = Smooth(), 20000
    torch.manual_seed(0)
    qs = torch.tensor([[0.4, -0.7]], dtype=torch.float64).repeat(n, 1)
    qg = torch.tensor([[-0.3, 0.25]], dtype=torch.float64).repeat(n, 1)
    t = m.time_from_embeddings(qs, qg, qs, qg)
    lap_s, lap_g = _laplacians_fd(m, qs, qg, qs, qg, t, None)
    for est, exact in ((lap_s, float(2 * a.sum() - torch.sin(qs[0]).sum())), (lap_g, float(2 * a.sum()))):
        assert float(est.std()) > 0.5  # one random direction per sample, not a fixed one
        assert abs(float(est.mean()) - exact) < 4 * float(est.std()) / n ** 0.5


def test_p_ntf_loss_adds_the_viscosity_term_and_trains():
    """The P-NTF configuration (NTF model, L_E with viscosity): finite loss and weight gradients,
    and the viscosity changes the loss."""
    torch.manual_seed(0)
    m = TimeField(2, ModelConfig(kind="ntf", n_freq=16, width=32, blocks=1, latent=64))
    g = torch.Generator().manual_seed(0)
    b = 64
    batch = Batch(torch.rand(b, 2, generator=g) - 0.5, torch.rand(b, 2, generator=g) - 0.5,
                  torch.full((b,), 0.5), torch.full((b,), 0.8), torch.zeros(b, 2), torch.zeros(b, 2))
    lo, hi = -0.5 * torch.ones(2), 0.5 * torch.ones(2)
    off = dict(td=False, normal=False, causality=False)
    losses = []
    for visc in (0.0, 1e-3):
        torch.manual_seed(1)
        loss, parts = ntrl_loss(m, batch, LossConfig(**off, viscosity=visc), lo, hi, input_grad="autograd")
        grads = torch.autograd.grad(loss, list(m.parameters()), allow_unused=True)
        assert torch.isfinite(loss) and all(torch.isfinite(x).all() for x in grads if x is not None)
        losses.append(float(loss))
    assert losses[0] != losses[1]


def test_priority_draws_favour_the_pairs_with_the_largest_last_loss():
    """train.priority: a pair's chance goes as its loss over its batch's mean, to the power;
    priority_uniform of every draw stays uniform, so no pair is starved."""
    from ntrl_core.train import PairDraw

    gen = torch.Generator().manual_seed(0)
    flat = PairDraw(1000, 0.0, 0.5, torch.Generator().manual_seed(0))
    assert flat.score is None  # the default draws as before: uniformly, nothing recorded
    torch.testing.assert_close(flat.draw(64), torch.randint(1000, (64,), generator=torch.Generator().manual_seed(0)))
    d = PairDraw(1000, 1.0, 0.25, gen)
    idx = torch.arange(1000)
    d.update(idx, torch.where(idx < 10, 100.0, 1.0))  # ten pairs with 100x the loss of the rest
    picks = torch.cat([d.draw(400) for _ in range(50)])
    uniform, weighted = picks.view(50, 400)[:, :100], picks.view(50, 400)[:, 100:]
    # weighted draws: the ten hold 10 * 100 / (10 * 100 + 990) = 50 % of the mass; uniform ones 1 %
    assert 0.45 < float((weighted < 10).float().mean()) < 0.55
    assert float((uniform < 10).float().mean()) < 0.03
    # scores are relative to the batch's mean, so a later batch of smaller losses compares alike
    d.update(idx[:10], torch.full((10,), 1e-3))
    assert torch.allclose(d.score[:10], torch.ones(10))
    d.update(idx[:3], torch.tensor([float("nan"), float("inf"), 1.0]))  # a bad step's losses
    assert torch.isfinite(d.score).all() and len(d.draw(100)) == 100


def test_priority_training_runs_and_records_each_drawn_pairs_loss(tmp_path, monkeypatch):
    import ntrl_core.train as train_mod

    made, updates = [], []
    real = train_mod.PairDraw

    class Spy(real):
        def update(self, idx, per_pair):
            updates.append((idx.clone(), per_pair.detach().clone()))
            super().update(idx, per_pair)

    def spy(*a):
        made.append(Spy(*a))
        return made[-1]

    monkeypatch.setattr(train_mod, "PairDraw", spy)
    robot = PointRobot(Scene(2, [0, 0], [1, 1]))
    cfg = RunConfig()
    cfg.model = ModelConfig(n_freq=8, width=16, blocks=1, latent=16)
    cfg.train.epochs, cfg.train.batch_size, cfg.train.steps_per_epoch = 4, 64, 2
    cfg.train.priority = 1.0
    samples = _free_batch(n=300)
    samples = Batch(*(x.float() for x in (samples.qs, samples.qg, samples.ss, samples.sg, samples.ns, samples.ng)))
    _, records = train(robot, samples, cfg, progress=False)
    assert all(np.isfinite(r["loss"]) for r in records) and "per_pair" not in records[-1]
    score = made[0].score
    assert score is not None and int((score != 1.0).sum()) > 50  # drawn pairs carry their own scores
    idx, loss = updates[-1]  # the last step's pairs hold its losses over its batch's mean
    once = torch.bincount(idx, minlength=300)[idx] == 1  # (a pair drawn twice in the step is skipped)
    assert int(once.sum()) > 20
    assert torch.allclose(score[idx[once]], (loss / loss.mean())[once].float(), rtol=1e-5)


def test_grid_tables_train_without_weight_decay():
    from ntrl_core.train import param_groups

    m = TimeField(2, ModelConfig(n_freq=8, width=16, blocks=1, latent=16, grid_levels=2, grid_min_res=4,
                                 grid_max_res=8))
    groups = param_groups(m, 0.1)
    assert [g["weight_decay"] for g in groups] == [0.1, 0.0]
    assert {id(p) for p in groups[1]["params"]} == {id(p) for p in m.grid.parameters()}
    assert sum(len(g["params"]) for g in groups) == len(list(m.parameters()))
    assert len(param_groups(TimeField(2, ModelConfig(n_freq=8, width=16, blocks=1, latent=16)), 0.1)) == 1


def test_wall_speed_floor_falls_geometrically_to_the_scenes_own_minimum_then_stops():
    from ntrl_core.train import speed_floor

    assert speed_floor(0.3, None, 0.01, 0.5) == 0.0
    floors = [speed_floor(f, 1.0, 0.01, 0.5) for f in np.linspace(0, 0.5, 11)[:-1]]
    assert floors[0] == 1.0 and all(a > b for a, b in zip(floors, floors[1:]))
    assert np.isclose(speed_floor(0.25, 1.0, 0.01, 0.5), 0.1)  # halfway in log speed
    assert np.isclose(speed_floor(0.5 - 1e-9, 1.0, 0.01, 0.5), 0.01)  # meets S*'s clip: no jump
    assert speed_floor(0.5, 1.0, 0.01, 0.5) == 0.0 and speed_floor(0.9, 1.0, 0.01, 0.5) == 0.0


def test_wall_speed_continuation_trains_on_the_raised_speed_then_the_scenes(tmp_path, monkeypatch):
    import ntrl_core.train as train_mod
    from ntrl_core.scene.boxes import Boxes

    seen = []
    real = train_mod.ntrl_loss

    def spy(model, batch, cfg, lower, upper, ctx=None, speed=None, *a, **k):
        probe = torch.tensor([[0.5, 0.5], [0.2, 0.2]])  # inside the box, and clear of it
        seen.append((float(batch.ss.min()), float(batch.sg.min()), speed(probe).tolist()))
        return real(model, batch, cfg, lower, upper, ctx, speed, *a, **k)

    monkeypatch.setattr(train_mod, "ntrl_loss", spy)
    scene = Scene(2, [0, 0], [1, 1], [Boxes(np.array([[0.5, 0.5]]), np.array([[0.2, 0.6]]))])
    robot = PointRobot(scene)
    speed = SpeedField(robot, SpeedConfig(), "generic")
    samples = make_samples(robot, speed, SampleConfig(n_pairs=2000, cache_dir=str(tmp_path)))
    cfg = RunConfig()
    cfg.model = ModelConfig(n_freq=8, width=16, blocks=1, latent=16)
    cfg.loss.td_cost = "path"
    cfg.train.epochs, cfg.train.batch_size, cfg.train.steps_per_epoch = 5, 256, 1
    cfg.train.wall_speed_start, cfg.train.wall_speed_until = 1.0, 0.5
    _, records = train(robot, samples, cfg, progress=False, speed=speed)
    floors = [r["wall_speed_floor"] for r in records]
    assert floors[0] == 1.0 and floors[1] == pytest.approx(speed.s_min ** 0.5) and floors[2:] == [0.0] * 3
    # epoch 1: free space everywhere, in the batch and along the TD steps
    assert seen[0][0] == 1.0 and seen[0][1] == 1.0 and seen[0][2] == [1.0, 1.0]
    assert seen[1][2][0] == pytest.approx(speed.s_min ** 0.5)
    # after the continuation: the scene's own speed, slow inside the box
    assert seen[-1][2] == pytest.approx([speed.s_min, 1.0]) and min(seen[-1][:2]) < 0.5


def test_any_speed_callable_trains_but_continuation_needs_its_minimum():
    robot = PointRobot(Scene(2, [0, 0], [1, 1]))
    cfg = RunConfig()
    cfg.model = ModelConfig(n_freq=8, width=16, blocks=1, latent=16)
    cfg.train.epochs, cfg.train.batch_size, cfg.train.steps_per_epoch = 2, 64, 1
    samples = _free_batch(n=300)
    samples = Batch(*(x.float() for x in (samples.qs, samples.qg, samples.ss, samples.sg, samples.ns, samples.ng)))
    ones = lambda q: torch.ones(len(q), dtype=q.dtype)  # noqa: E731
    _, records = train(robot, samples, cfg, progress=False, speed=ones)
    assert len(records) == 2 and "wall_speed_floor" not in records[0]
    cfg.train.wall_speed_start = 1.0
    with pytest.raises(ValueError, match="wall_speed_start"):
        train(robot, samples, cfg, progress=False, speed=ones)


@pytest.mark.parametrize("repeats, expected", [(3, [False, True, True, True, False, True, True, True, False]),
                                               (0, [False] + [True] * 8)])
def test_rollback_gives_up_after_its_repeats_and_keeps_the_epoch(monkeypatch, repeats, expected):
    """Every epoch's loss doubles: each is rolled back, but never more than ``repeats`` in a row
    (0: forever, the demo)."""
    import ntrl_core.train as tr

    calls = []

    def doubling(model, batch, *a, **k):
        calls.append(1)
        zero = sum(p.sum() for p in model.parameters()) * 0.0
        return zero + 2.0 ** ((len(calls) - 1) // 2), {}

    monkeypatch.setattr(tr, "ntrl_loss", doubling)
    cfg = RunConfig()
    cfg.model = ModelConfig(n_freq=8, width=16, blocks=1, latent=16)
    cfg.train.epochs, cfg.train.batch_size, cfg.train.steps_per_epoch = 9, 64, 2
    cfg.train.rollback_max_repeats = repeats
    _, records = train(PointRobot(Scene(2, [0, 0], [1, 1])), _free_batch(), cfg, progress=False)
    assert [r["rolled_back"] for r in records] == expected


def test_weight_average_follows_the_trained_weights_and_is_what_is_kept(tmp_path):
    """train.ema_decay d: after epoch k the average is d_k * itself + (1 - d_k) * the trained
    weights, d_k = min(d, (1 + n) / (10 + n)) after n earlier updates (the first epoch copies
    them); it is what gets evaluated, saved and returned, and the trained weights' own
    evaluation is logged as raw_*. A grid model has integer buffers: they are not averaged."""
    d = 0.3  # warm-up below it for two updates (2 / 11, 3 / 12), then d itself (4 / 13 > 0.3)
    cfg = RunConfig()
    cfg.model = ModelConfig(n_freq=8, width=16, blocks=1, latent=16, grid_levels=2, grid_min_res=3,
                            grid_max_res=6, grid_table_size=50)
    cfg.train.epochs, cfg.train.batch_size, cfg.train.steps_per_epoch = 5, 64, 2
    cfg.train.eval_every, cfg.train.ema_decay = 1, d
    b = _free_batch()
    batch = Batch(*(x.float() for x in (b.qs, b.qg, b.ss, b.sg, b.ns, b.ng)))
    seen = []  # the state of each model the evaluator is given: raw, then average, each epoch

    def evaluator(m):
        seen.append({k: v.detach().clone() for k, v in m.state_dict().items()})
        return {"rel_error": 1.0 / len(seen)}  # every evaluation better than the last: the last is kept

    model, records = train(PointRobot(Scene(2, [0, 0], [1, 1])), batch, cfg, tmp_path / "run",
                           evaluator=evaluator, progress=False)
    raw, avg = seen[0::2], seen[1::2]
    assert len(raw) == len(avg) == 5
    w = "trunk.out.weight"
    assert torch.equal(avg[0][w], raw[0][w])
    for k in range(1, 5):
        dk = min(d, (1 + k) / (10 + k))  # n = k updates before this one
        assert torch.allclose(avg[k][w], dk * avg[k - 1][w] + (1 - dk) * raw[k][w], atol=1e-6)
    assert not torch.allclose(avg[-1][w], raw[-1][w])
    assert records[-1]["raw_rel_error"] == 1.0 / 9 and records[-1]["rel_error"] == 1.0 / 10
    assert torch.equal(model.state_dict()[w], avg[-1][w])
    loaded, _ = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert torch.equal(loaded.state_dict()[w], avg[-1][w])
    raw_loaded, _ = load_checkpoint(tmp_path / "run" / "checkpoint_raw.pt")
    assert torch.equal(raw_loaded.state_dict()[w], raw[-1][w])
    assert model.grid is not None and torch.equal(model.grid.corners, raw_loaded.grid.corners)
    # without an evaluator the average is still what comes back
    cfg.train.eval_every = 0
    model2, _ = train(PointRobot(Scene(2, [0, 0], [1, 1])), batch, cfg, progress=False)
    cfg.train.ema_decay = 0.0
    plain, _ = train(PointRobot(Scene(2, [0, 0], [1, 1])), batch, cfg, progress=False)
    assert not torch.allclose(model2.state_dict()[w], plain.state_dict()[w])
    with pytest.raises(ConfigError, match="ema_decay"):
        cfg.train.ema_decay = 1.0
        train(PointRobot(Scene(2, [0, 0], [1, 1])), batch, cfg, progress=False)


def _tiny_run(epochs: int, steps: int) -> tuple[RunConfig, Batch]:
    """A tiny field's config and a free-space batch, for tests of what a run writes."""
    cfg = RunConfig()
    cfg.model = ModelConfig(n_freq=8, width=16, blocks=1, latent=16)
    cfg.train.epochs, cfg.train.batch_size, cfg.train.steps_per_epoch = epochs, 64, steps
    b = _free_batch()
    return cfg, Batch(*(x.float() for x in (b.qs, b.qg, b.ss, b.sg, b.ns, b.ng)))


def test_snapshots_keep_the_trained_weights_of_the_last_epochs(tmp_path):
    """train.snapshots N: RUN/snapshots/eNNNN.pt for the last N epochs, each the trained (not
    the averaged) weights of that epoch as the evaluator saw them; none without it, and a bad
    value is refused."""
    cfg, batch = _tiny_run(5, 2)
    cfg.train.eval_every, cfg.train.ema_decay, cfg.train.snapshots = 1, 0.5, 3
    seen = []

    def evaluator(m):
        seen.append({k: v.detach().clone() for k, v in m.state_dict().items()})
        return {"rel_error": 1.0}

    train(PointRobot(Scene(2, [0, 0], [1, 1])), batch, cfg, tmp_path / "run", evaluator=evaluator, progress=False)
    files = sorted((tmp_path / "run" / "snapshots").glob("*.pt"))
    assert [f.name for f in files] == ["e0003.pt", "e0004.pt", "e0005.pt"]
    raw = seen[0::2]  # the trained weights of each epoch (the average follows each)
    w = "trunk.out.weight"
    for f, epoch in zip(files, (3, 4, 5), strict=True):
        assert torch.equal(torch.load(f, weights_only=True)[w], raw[epoch - 1][w])
    assert not torch.equal(raw[2][w], raw[4][w])
    cfg.train.snapshots = 0
    train(PointRobot(Scene(2, [0, 0], [1, 1])), batch, cfg, tmp_path / "plain", progress=False)
    assert not (tmp_path / "plain" / "snapshots").exists()
    with pytest.raises(ConfigError, match="snapshots"):
        cfg.train.snapshots = -1
        train(PointRobot(Scene(2, [0, 0], [1, 1])), batch, cfg, progress=False)


def test_snapshots_are_the_last_epochs_run_when_training_stops_early(tmp_path):
    """A run that stops before train.epochs (here its target; a time budget alike) keeps the
    snapshots of the last N epochs it ran, not those of epochs it never reached."""
    cfg, batch = _tiny_run(50, 1)
    cfg.train.eval_every, cfg.train.snapshots, cfg.train.target_rel_error = 6, 3, 0.5
    train(PointRobot(Scene(2, [0, 0], [1, 1])), batch, cfg, tmp_path / "run",
          evaluator=lambda m: {"rel_error": 0.1}, progress=False)
    files = sorted(f.name for f in (tmp_path / "run" / "snapshots").glob("*.pt"))
    assert files == ["e0004.pt", "e0005.pt", "e0006.pt"]
    # a second run in the same folder (stopped at its first evaluation, epoch 2) keeps only its own
    cfg.train.eval_every = 2
    train(PointRobot(Scene(2, [0, 0], [1, 1])), batch, cfg, tmp_path / "run",
          evaluator=lambda m: {"rel_error": 0.1}, progress=False)
    assert sorted(f.name for f in (tmp_path / "run" / "snapshots").glob("*.pt")) == ["e0001.pt", "e0002.pt"]
