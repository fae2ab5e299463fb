"""The batched march from both ends: a problem the forward march cannot solve is solved
backwards, heads that meet are joined, and the reverse problems start late enough that the
easy problems never pay for them. (Frozen marches here are stuck on purpose: stall escapes off.)"""
from __future__ import annotations

import numpy as np
import torch

from ntrl_core.planners import EuclideanCostToGo, MarchConfig
from ntrl_core.planners.march import plan_by_march
from ntrl_core.robot import PointRobot
from ntrl_core.scene.base import Scene
from ntrl_core.validate import validate_path


def free_robot() -> PointRobot:
    return PointRobot(Scene(2, [-0.5, -0.5], [0.5, 0.5]))


class Stepper:
    """Moves each problem 0.05 towards its goal unless its state says it is frozen; records the
    batch sizes it was called with."""

    def __init__(self) -> None:
        self.sizes: list[int] = []

    def init(self, frozen_forward: bool, P: int):
        """init_state for plan_by_march; problems 0..P-1 are the forward ones."""

        def init_state(S: np.ndarray, G: np.ndarray):
            frozen = np.zeros(len(S), dtype=bool)
            if frozen_forward:
                frozen[:P] = True
            return {"frozen": frozen}, False

        return init_state

    def __call__(self, x: np.ndarray, g: np.ndarray, state: dict[str, np.ndarray], free: np.ndarray) -> np.ndarray:
        self.sizes.append(len(x))
        d = g - x
        u = 0.05 * d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)
        return np.where(state["frozen"][:, None], x, x + u)


def run(start, goal, cfg: MarchConfig, stepper: Stepper, frozen_forward: bool):
    rob = free_robot()
    init = stepper.init(frozen_forward, len(np.atleast_2d(start)))
    return plan_by_march("test", rob, EuclideanCostToGo(2), np.atleast_2d(start), np.atleast_2d(goal),
                         5.0, stepper, init, cfg, None)


def test_reverse_march_solves_what_the_forward_one_cannot() -> None:
    s, g = np.array([-0.4, 0.0]), np.array([0.4, 0.0])
    cfg = MarchConfig(max_iters=60, connect_radius=0.1, reverse_after=5, stall_window=0)
    (r,) = run(s, g, cfg, Stepper(), frozen_forward=True)
    assert r.success and r.info["direction"] == "backward"
    np.testing.assert_allclose(r.path[0], s)
    np.testing.assert_allclose(r.path[-1], g)
    assert validate_path(free_robot(), r.path).valid
    # one-way, the frozen forward march never gets there
    cfg.bidirectional = False
    (r1,) = run(s, g, cfg, Stepper(), frozen_forward=True)
    assert not r1.success and "max iterations" in r1.error


def test_heads_that_meet_are_joined() -> None:
    s, g = np.array([-0.4, 0.1]), np.array([0.4, -0.1])
    cfg = MarchConfig(max_iters=60, connect_radius=0.1, reverse_after=0)
    st = Stepper()
    (r,) = run(s, g, cfg, st, frozen_forward=False)
    assert r.success and r.info["direction"] == "met"
    np.testing.assert_allclose(r.path[0], s)
    np.testing.assert_allclose(r.path[-1], g)
    assert validate_path(free_robot(), r.path).valid
    # both ends moved: about half the iterations a one-way march needs
    assert r.info["iterations"] < 0.6 * (np.linalg.norm(g - s) / 0.05)
    # the path is ordered: distance to the start grows along it
    d = np.linalg.norm(r.path - s, axis=1)
    assert np.all(np.diff(d) > 0)


def test_reverse_problems_wait_for_their_turn() -> None:
    # three problems: two are solved in a few steps, one only backwards
    S = np.array([[-0.4, 0.0], [-0.1, 0.2], [0.0, -0.3]])
    G = np.array([[0.4, 0.0], [0.05, 0.2], [0.1, -0.3]])
    cfg = MarchConfig(max_iters=80, connect_radius=0.06, reverse_after=6, stall_window=0)
    st = Stepper()
    rob = free_robot()

    def init_state(S2: np.ndarray, G2: np.ndarray):
        frozen = np.zeros(len(S2), dtype=bool)
        frozen[0] = True  # the first problem's forward march is stuck
        return {"frozen": frozen}, False

    res = plan_by_march("test", rob, EuclideanCostToGo(2), S, G, 5.0, st, init_state, cfg, None)
    assert [r.success for r in res] == [True, True, True]
    assert [r.info["direction"] for r in res] == ["backward", "forward", "forward"]
    # before the wake only the three forward problems step; after it, only the stuck pair's
    # reverse joins (the solved problems' partners never start)
    assert max(st.sizes[:6]) == 3
    assert max(st.sizes[6:]) == 2
    for s, g, r in zip(S, G, res):
        np.testing.assert_allclose(r.path[0], s)
        np.testing.assert_allclose(r.path[-1], g)
        assert validate_path(rob, r.path).valid


def test_failure_reports_the_forward_path() -> None:
    s, g = np.array([-0.4, 0.0]), np.array([0.4, 0.0])
    cfg = MarchConfig(max_iters=20, connect_radius=0.01, reverse_after=0, stall_window=0)
    st = Stepper()

    def init_state(S2, G2):
        return {"frozen": np.ones(len(S2), dtype=bool)}, False

    (r,) = plan_by_march("test", free_robot(), EuclideanCostToGo(2), s[None], g[None], 5.0, st,
                         init_state, cfg, None)
    assert not r.success and r.info["direction"] == "none"
    np.testing.assert_allclose(r.path[0], s)


class WellCost(EuclideanCostToGo):
    """The free-space field with a spurious well: a local minimum at about (-0.2, 0) for goals
    on the far side, like the ones learned fields have."""

    def _T(self, x, g):
        w = torch.tensor([-0.2, 0.0], dtype=x.dtype)
        return (x - g).norm(dim=-1) - 0.25 * torch.exp(-((x - w) ** 2).sum(-1) / 0.12**2)

    def time(self, x):
        return self._T(x, self.goals[:, None, :])

    def time_and_grad(self, x):
        with torch.enable_grad():
            xx = x.detach().clone().requires_grad_(True)
            T = self._T(xx, self.goals)
            (gr,) = torch.autograd.grad(T.sum(), xx)
        return T.detach(), gr


def test_a_stalled_head_escapes_a_local_minimum() -> None:
    from ntrl_core.planners import GradientConfig, GradientPlanner, MPPIConfig, MPPIPlanner

    rob = free_robot()
    s, g = np.array([-0.4, 0.0]), np.array([0.4, 0.0])
    for make in (lambda m: GradientPlanner(rob, WellCost(2), GradientConfig(march=m)),
                 # short steps, none stretched: MPPI's rollouts then see no way out of the well either
                 lambda m: MPPIPlanner(rob, WellCost(2), MPPIConfig(max_step=0.02, long_gain=0.0, march=m))):
        # straight joins only near the goal, one way: the well is in the way
        trapped = make(MarchConfig(max_iters=150, connect_radius=0.05, bidirectional=False, stall_window=0))
        r0 = trapped.plan(s, g)
        assert not r0.success
        # stuck in the well (the gradient planner bounces there by up to a long step, 0.15)
        assert np.linalg.norm(r0.path[-1] - np.array([-0.2, 0.0])) < 0.2
        freed = make(MarchConfig(max_iters=150, connect_radius=0.05, bidirectional=False))
        r = freed.plan(s, g)
        assert r.success, r.error
        np.testing.assert_allclose(r.path[-1], g)
        assert validate_path(rob, r.path).valid


def test_a_head_jumps_uphill_out_of_a_minimum_wider_than_the_escape_radius() -> None:
    """Within 0.19 of the well's bottom every point is higher, so the downhill escape never
    jumps; a random certified jump lands outside the basin now and then, and descent goes on."""
    from ntrl_core.planners import MPPIConfig, MPPIPlanner

    rob = free_robot()
    s, g = np.array([-0.4, 0.0]), np.array([0.4, 0.0])
    out = {}
    for uphill in (False, True):
        m = MarchConfig(max_iters=400, connect_radius=0.05, bidirectional=False, escape_radius=0.19,
                        escape_uphill=uphill)
        out[uphill] = MPPIPlanner(rob, WellCost(2), MPPIConfig(max_step=0.02, long_gain=0.0, march=m)).plan(s, g)
    assert not out[False].success
    assert np.linalg.norm(out[False].path[-1] - np.array([-0.2, 0.0])) < 0.05  # still in the well
    assert out[True].success, out[True].error
    assert validate_path(rob, out[True].path).valid


class CountingWell(WellCost):
    def __init__(self, dof: int, with_subset: bool) -> None:
        super().__init__(dof)
        self.sets = 0
        if not with_subset:
            self.subset = None  # the protocol's minimum: escapes swap the goals and restore them

    def set_goals(self, goals):
        self.sets += 1
        super().set_goals(goals)


def test_escapes_use_the_costs_goal_subset_instead_of_setting_goals_again() -> None:
    from ntrl_core.planners import GradientConfig, GradientPlanner

    rob = free_robot()
    s, g = np.array([-0.4, 0.0]), np.array([0.4, 0.0])
    cfg = MarchConfig(max_iters=150, connect_radius=0.05, bidirectional=False)
    runs = {}
    for with_subset in (True, False):
        cost = CountingWell(2, with_subset)
        r = GradientPlanner(rob, cost, GradientConfig(march=cfg)).plan(s, g)
        assert r.success and validate_path(rob, r.path).valid
        runs[with_subset] = (cost.sets, r.path)
    assert runs[True][0] == 1  # the goals were set once, for the whole plan
    assert runs[False][0] >= 3  # at least one escape: swapped and restored
    np.testing.assert_allclose(runs[True][1], runs[False][1])  # same escapes either way


def test_an_escape_jump_is_certified_from_the_last_state_of_the_path() -> None:
    """The jump replaces this iteration's step, so the path goes from the pre-step position x
    to the jump target: that segment, not one from the post-step x_new, must be clear."""
    import dataclasses

    from ntrl_core.planners.march import _escape_stalls
    from ntrl_core.scene.boxes import Boxes

    # unit box; a wall at x = -0.1 (|y| < 0.2) between the head and its goal
    rob = PointRobot(Scene(2, [-0.5, -0.5], [0.5, 0.5], [Boxes([[-0.1, 0.0]], [[0.04, 0.4]])]))
    x = np.array([[-0.3, 0.0]])  # the last state of the path, left of the wall
    x_new = np.array([[0.05, 0.02]])  # a head placed right of the wall
    g = np.array([[0.4, 0.0]])
    cost = EuclideanCostToGo(2)
    cost.set_goals(torch.from_numpy(g).float())
    idx = np.array([0])
    cfg = dataclasses.replace(MarchConfig(), escape_samples=256)
    lo, hi = np.asarray(rob.lower, dtype=np.float64), np.asarray(rob.upper, dtype=np.float64)
    jumped = 0
    for seed in range(20):
        anchor = x_new.copy()  # no net move over the window: stalled
        out = _escape_stalls(rob, cost, x, x_new, g, idx, anchor, np.zeros(1), cfg,
                             np.random.default_rng(seed), lo, hi)
        if not np.array_equal(out, x_new):
            jumped += 1
            assert validate_path(rob, np.stack([x[0], out[0]])).valid, out
    assert jumped >= 10  # around the wall's ends there is always somewhere lower to go
