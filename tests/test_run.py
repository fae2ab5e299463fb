"""Run's scene-unit API: travel times, single and batched plans, in the scene's own units."""
from pathlib import Path

import numpy as np
import pytest

from ntrl_core.baselines.fmm import grid_centres, grid_points
from ntrl_core.evaluate import field_on_grid
from ntrl_core.run import Run
from ntrl_core.validate import path_length, validate_path

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def maze():
    return Run.load(ROOT / "pretrained" / "maze_a")


def test_travel_time_is_the_field_in_scene_units(maze):
    goal = np.array([8.5, 8.5])
    n = 8
    grid = field_on_grid(maze.model, maze.robot, maze.scene.to_unit(goal), n).reshape(-1)
    pts = maze.scene.from_unit(grid_points(grid_centres(maze.robot, n)))
    t = maze.travel_time(pts, np.repeat(goal[None], len(pts), axis=0))
    assert t.shape == (n * n,)
    np.testing.assert_allclose(t, grid * maze.scene.scale, rtol=1e-5, atol=1e-6)
    goals = np.repeat(goal[None], len(pts), axis=0)
    np.testing.assert_allclose(maze.travel_time(pts, goals, chunk=5), t, rtol=1e-6)  # chunks join up
    # a point to itself takes no time; maze_a is 10 x 10 units, so a far pair takes several
    assert abs(maze.travel_time([1.5, 1.5], [1.5, 1.5])[0]) < 0.05
    assert maze.travel_time([1.5, 1.5], [8.5, 8.5])[0] > np.hypot(7, 7)


def test_wrong_shapes_raise_a_clear_error(maze):
    with pytest.raises(ValueError, match=r"\(B, 2\)"):
        maze.travel_time([1.0, 2.0, 3.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="differ in count"):
        maze.travel_time([[1.0, 2.0], [2.0, 2.0]], [1.0, 2.0])


def test_plan_answers_in_scene_units_and_checks_the_path(maze):
    start, goal = np.array([1.5, 1.5]), np.array([8.5, 8.5])
    r = maze.plan(start, goal)
    assert r.success and r.error is None
    np.testing.assert_allclose(r.path[0], start, atol=1e-9)
    np.testing.assert_allclose(r.path[-1], goal, atol=1e-9)
    assert np.isclose(r.length, path_length(r.path))
    # the same path in the unit box passes the exact check
    assert validate_path(maze.robot, maze.scene.to_unit(r.path)).valid
    # it is the unit planner's answer, converted
    u = maze.planner("mppi").plan(maze.scene.to_unit(start), maze.scene.to_unit(goal))
    np.testing.assert_allclose(maze.scene.to_unit(r.path), u.path, atol=1e-9)


def test_plan_batch_fails_only_the_bad_problem(maze):
    starts = np.array([[1.5, 1.5], [12.0, 1.0], [1.5, 8.5]])
    goals = np.array([[8.5, 8.5], [8.5, 8.5], [8.5, 1.5]])
    rs = maze.plan_batch(starts, goals, planner="gradient")
    assert [r.success for r in rs] == [True, False, True]
    assert "out of bounds" in rs[1].error
    for r, s, g in zip(rs[::2], starts[::2], goals[::2]):
        np.testing.assert_allclose([r.path[0], r.path[-1]], [s, g], atol=1e-9)
    made = maze._planners["gradient"]
    assert maze.plan(starts[0], goals[0], planner="gradient").success
    assert maze._planners["gradient"] is made  # made once, reused


def test_a_cloud_conditioned_run_is_evaluated_on_its_own_scene(maze):
    """Run.context(): a point-cloud model's field is conditioned on the encoding of its scene's
    surface, the same for travel_time as for the planners' cost-to-go; others get None."""
    import dataclasses

    import torch

    from ntrl_core.model.timefield import ModelConfig, TimeField

    assert maze.context() is None
    torch.manual_seed(0)
    model = TimeField(2, ModelConfig(point_cloud=True, tokens=8, token_dim=16, width=32, blocks=1, n_freq=16))
    torch.nn.init.normal_(model.attention.wo.weight, std=0.5)  # untrained attention starts as identity
    run = dataclasses.replace(maze, model=model, _planners={})
    ctx = run.context()
    assert ctx is not None and torch.equal(ctx, run.cost_to_go().ctx)
    s, g = np.array([[1.5, 1.5]]), np.array([[8.5, 8.5]])
    qs, qg = (torch.as_tensor(maze.scene.to_unit(x), dtype=torch.float32) for x in (s, g))
    want = model(qs, qg, ctx).detach().numpy() * maze.scene.scale
    # the conditioning moves this field, so a travel_time that lost or replaced it would differ
    assert abs(float(want[0]) - float(model(qs, qg, torch.zeros_like(ctx))[0]) * maze.scene.scale) > 0.1
    np.testing.assert_allclose(run.travel_time(s, g), want, rtol=1e-5)


def test_a_cloud_conditioned_run_encodes_its_cloud_once_per_model(maze, monkeypatch):
    """Run.context() is computed once and reused (travel_time and every planner made ask for
    it); a run given another model encodes again, for that model, and so does a model moved to
    another device in place."""
    import dataclasses

    import torch

    from ntrl_core.model.timefield import ModelConfig, TimeField

    cfg = ModelConfig(point_cloud=True, tokens=8, token_dim=16, width=32, blocks=1, n_freq=16)
    torch.manual_seed(0)
    run = dataclasses.replace(maze, model=TimeField(2, cfg), _planners={})
    calls = []
    sample = type(maze.scene).surface_samples
    monkeypatch.setattr(type(maze.scene), "surface_samples", lambda self, *a: calls.append(1) or sample(self, *a))
    ctx = run.context()
    assert run.context() is ctx and run.cost_to_go().ctx is ctx
    run.travel_time([[1.5, 1.5]], [[8.5, 8.5]])
    assert len(calls) == 1
    other = TimeField(2, cfg)
    with torch.no_grad():
        for p in other.encoder.parameters():  # a fresh encoder may encode alike: make it differ
            p.normal_()
    run.model = other
    ctx2 = run.context()
    assert len(calls) == 2 and not torch.equal(ctx2, ctx)
    with torch.no_grad():
        want = other.encode_cloud(torch.as_tensor(maze.scene.surface_samples(4096, np.random.default_rng(0)),
                                                  dtype=torch.float32))
    torch.testing.assert_close(ctx2, want)
    # the model moved in place after encoding (CI has no GPU: the cached encoding moves instead)
    run._context = (other, (torch.device("meta"), *run._context[1][1:]), ctx2.to("meta"))
    n = len(calls)
    ctx3 = run.context()
    assert len(calls) == n + 1 and ctx3.device == ctx2.device
    torch.testing.assert_close(ctx3, want)
    # new weights loaded into the same model (as training or load_state_dict do): encoded anew
    state = {k: v + 0.1 if k.startswith("encoder.") else v for k, v in other.state_dict().items()}
    other.load_state_dict(state)
    ctx4 = run.context()
    assert len(calls) == n + 2 and not torch.equal(ctx4, ctx3)
    assert run.context() is ctx4 and len(calls) == n + 2


def test_plan_batch_makes_its_planners_again_for_a_new_model_or_new_weights(maze):
    """plan_batch's planners hold the field they were made from: a run given another model,
    whose model's weights changed in place or which had a module swapped in, plans as a planner
    made afresh on it would."""
    import copy
    import dataclasses

    import torch

    def nudge(model, seed):  # a nearby field that still solves the problem, by another path
        g = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for p in model.parameters():
                p.mul_(1 + 0.01 * torch.randn(p.shape, generator=g))

    run = dataclasses.replace(maze, _planners={}, _planners_for=None)
    s, g = np.array([1.5, 1.5]), np.array([8.5, 8.5])
    first = run.plan(s, g, planner="gradient")
    made = run._planners["gradient"]
    assert run.plan(s, g, planner="gradient").success and run._planners["gradient"] is made
    model = type(maze.model)(maze.model.dof, maze.model.cfg)
    model.load_state_dict(maze.model.state_dict())
    nudge(model, 0)
    run.model = model
    swap = copy.deepcopy(model.trunk.out)
    nudge(swap, 2)
    # another model, new weights in the same model, a module swapped in, new weights in that module
    for change in (lambda: nudge(model, 1), lambda: setattr(model.trunk, "out", swap),
                   lambda: nudge(swap, 3), lambda: None):
        got = run.plan(s, g, planner="gradient")
        fresh = run.planner("gradient").plan(run.scene.to_unit(s), run.scene.to_unit(g))
        assert got.success and fresh.success
        np.testing.assert_allclose(run.scene.to_unit(got.path), fresh.path, atol=1e-9)
        assert not np.isclose(got.length, first.length)
        first = got
        change()
