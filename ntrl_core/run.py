"""The high-level API: a trained run directory (scene, robot, speed, model) and its planners.

``Run.travel_time``, ``Run.plan`` and ``Run.plan_batch`` take and give scene units, as the
command line does; everything below them works in the unit box (scene/base.py).

RUN/ holds checkpoint.pt, config.yaml (the RunConfig used), log.jsonl (one record per epoch),
run.json (what was trained on and how it went) and scene/ (a copy of the scene file and its
assets, so a run stays usable when the original files move).
"""
from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import yaml
from torch import Tensor

from .checkpoint import load_checkpoint
from .config import RunConfig
from .model.numpy_field import WeightsWatch
from .model.timefield import FieldCostToGo, TimeField, field_time_and_grad
from .planners.base import Planner, PlanResult
from .robot import PointRobot
from .scene.base import Scene, SceneError
from .scene.io import load_scene
from .speed import SpeedField

PLANNERS = ("mppi", "gradient", "fallback", "rrtconnect", "prm", "fmm")
ASSET_KEYS = ("image", "mesh", "points")


class RunError(ValueError):
    """A run directory is missing or incomplete."""


def copy_scene(scene_path: str | Path, dest: str | Path) -> Path:
    """Copy a scene YAML and the files it references into dest/; returns the new YAML path."""
    src = Path(scene_path)
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    try:
        data = yaml.safe_load(src.read_text()) or {}
    except (OSError, yaml.YAMLError) as e:
        raise SceneError(f"cannot read scene {src}: {e}") from None
    if isinstance(data, dict):
        for key in ASSET_KEYS:
            if isinstance(data.get(key), str):
                asset = (src.parent / data[key]).resolve()
                if asset.is_file():
                    shutil.copy2(asset, dest / asset.name)
                    data[key] = asset.name
    out = dest / src.name
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    return out


@dataclass
class Run:
    path: Path
    scene: Scene
    robot: PointRobot
    speed: SpeedField
    model: TimeField
    config: RunConfig
    #: the embedding the planners' cost-to-go uses (model.embed unless compile_inference ran)
    embed: Callable[[Tensor, Tensor | None], Tensor] | None = None
    #: the compiled form of timefield.field_time_and_grad (set by compile_inference)
    compiled_grad: Callable | None = None
    #: planners that plan / plan_batch made, by name (made once: each holds a copy of the field)
    _planners: dict = field(default_factory=dict, repr=False)
    #: (model, its stamp) the planners in _planners were made for
    _planners_for: tuple | None = field(default=None, repr=False, compare=False)
    #: (model, its stamp, its encoding of the scene's cloud): context() encodes once per field
    _context: tuple | None = field(default=None, repr=False, compare=False)
    #: what _stamp reads the model's weights' version from (made again for another model)
    _watch: WeightsWatch | None = field(default=None, repr=False, compare=False)

    @classmethod
    def load(cls, run_dir: str | Path, device: str = "cpu") -> Run:
        p = Path(run_dir)
        if not p.is_dir():
            raise RunError(f"run directory {p} does not exist")
        meta_path = p / "run.json"
        if not meta_path.is_file():
            raise RunError(f"{p} is not an ntrl run (no run.json); make one with `ntrl train`")
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise RunError(f"{meta_path} is corrupt: {e}") from None
        scene = load_scene(p / meta["scene"])
        model, ck = load_checkpoint(p / "checkpoint.pt", device=device)
        cfg = RunConfig.from_dict(ck["run_config"])
        robot = PointRobot(scene)
        if model.dof != robot.dof:
            raise RunError(f"checkpoint has {model.dof} DOF but the scene has {robot.dof}")
        speed = SpeedField(robot, cfg.speed, scene.kind)
        return cls(p, scene, robot, speed, model, cfg)

    def cost_to_go(self, floor: float = 1.0, numpy_max: int = 32) -> FieldCostToGo:
        """The field as the planners see it: max(T, floor * |x - goal|) (FieldCostToGo;
        numpy_max: its numpy copy's batch limit, 0: torch only)."""
        return FieldCostToGo(self.model, self.context(), embed=self.embed, floor=floor, grad_fn=self.compiled_grad,
                             numpy_max=numpy_max)

    def context(self) -> Tensor | None:
        """What the model is conditioned on: its encoding of the scene's surface samples for a
        point-cloud model, None for the others (the ``ctx`` of every field evaluation). Encoded
        once for the run's model, on its device, and reused (encoded again after it moves or its
        weights change)."""
        if self.model.encoder is None:
            return None
        stamp = self._stamp()
        if self._context is None or self._context[0] is not self.model or self._context[1] != stamp:
            cloud = torch.as_tensor(self.scene.surface_samples(4096, np.random.default_rng(0)), dtype=torch.float32,
                                    device=stamp[0])
            with torch.no_grad():
                self._context = (self.model, stamp, self.model.encode_cloud(cloud))
        return self._context[2]

    def _stamp(self) -> tuple:
        """The model's device and, for a cloud model, its weights' version
        (numpy_field.WeightsWatch): what a cached encoding or planner was made from. Moving the
        model changes the first; training it, loading weights into it or swapping one of its
        modules the second. A plain model's planners evaluate the model itself, or a numpy copy
        that watches the weights by itself, so its stamp leaves them out (no second watch per plan)."""
        device = next(self.model.parameters()).device
        if self.model.encoder is None:
            return (device, None)
        if self._watch is None or self._watch.model is not self.model:
            self._watch = WeightsWatch(self.model)
        return (device, self._watch.version())

    def compile_inference(self, sizes: tuple[int, ...] = (1, 2, 3, 100, 200)) -> float:
        """torch.compile what the planners call: the embedding (MPPI's rollouts, the goals) and
        the gradient planner's fused cost-and-gradient step, and compile both now for batches
        of ``sizes`` points (one goal, both ends of one problem, a general batch, an MPPI
        iteration one way and both ways), so that no request pays for it. Returns the seconds it
        took. Planners made afterwards use it. Measured on a 2-core CPU: the fused step is 2-3x
        faster per call for 1-5 points, the embedding no faster for MPPI's 64-256; whole plans
        0-2 ms faster (docs/RESULTS.md 2f), hence off by default. Since then FieldCostToGo
        answers small CPU batches from a numpy copy of the model, faster than either
        (docs/RESULTS.md 2g), so compiling pays only for large batches or on a GPU."""
        import time

        t0 = time.perf_counter()
        fn = torch.compile(self.model.embed, dynamic=True)
        self.compiled_grad = torch.compile(field_time_and_grad, dynamic=True)
        cost = self.cost_to_go(numpy_max=0)  # the numpy copy would answer the small warm-up calls
        for n in sizes:
            # made outside inference mode, as the planners' are: dynamo guards on the difference
            q = torch.zeros(n, self.model.dof)
            with torch.inference_mode():
                fn(q, cost.ctx)
            if self.model.closed_form:
                cost.set_goals(torch.full((n, self.model.dof), 0.5))
                cost.time_and_grad(q)
        self.embed = fn
        self._planners.clear()  # made before: they would not use it
        return time.perf_counter() - t0

    def planner(self, name: str = "mppi", robot=None, floor: float = 1.0) -> Planner:
        """A planner over the trained field. robot: another robot with the same joints and bounds
        (e.g. ``run.robot.with_obstacles(points)``) to plan and check against; default run.robot.
        floor: see ``cost_to_go`` (0: the field as learned)."""
        return make_planner(name, robot if robot is not None else self.robot, self.speed, self.cost_to_go(floor))

    # --- scene units -----------------------------------------------------------------------
    def _unit(self, q, what: str) -> np.ndarray:
        """(B, dof) or (dof,) scene coordinates -> (B, dof) unit coordinates."""
        a = np.asarray(q, dtype=np.float64)
        a = a[None] if a.ndim == 1 else a
        if a.ndim != 2 or a.shape[1] != self.robot.dof:
            raise ValueError(f"{what} must be (B, {self.robot.dof}) or ({self.robot.dof},) scene coordinates, "
                             f"got shape {np.shape(q)}")
        return self.scene.to_unit(a)

    def travel_time(self, starts, goals, chunk: int = 65536) -> np.ndarray:
        """The learned T(q_s, q_g) in scene units (the time at unit speed, so a length).
        starts, goals: (B, dof) or (dof,) scene coordinates -> (B,). The field as trained: no
        check that the points are free or within the bounds."""
        s, g = self._unit(starts, "starts"), self._unit(goals, "goals")
        if len(s) != len(g):
            raise ValueError(f"starts and goals differ in count: {len(s)} and {len(g)}")
        ctx = self.context()
        dev = next(self.model.parameters()).device
        out = []
        with torch.no_grad():
            for i in range(0, len(s), chunk):  # bounded memory for a field's worth of pairs
                t = self.model(torch.as_tensor(s[i:i + chunk], dtype=torch.float32, device=dev),
                               torch.as_tensor(g[i:i + chunk], dtype=torch.float32, device=dev), ctx)
                out.append(t.double().cpu().numpy())
        return np.concatenate(out) * self.scene.scale if out else np.zeros(0)

    def plan_batch(self, starts, goals, planner: str = "mppi", time_limit: float | None = None) -> list[PlanResult]:
        """Plan P problems at once. starts, goals: (P, dof) scene coordinates. Each PlanResult's
        path (first = start, last = goal) and length are in scene units; its ``info`` is as the
        planner reported it (unit box). A start or goal out of bounds or in collision fails its
        own problem with an error, not the batch."""
        stamp = self._stamp()
        if self._planners_for is None or self._planners_for[0] is not self.model or self._planners_for[1] != stamp:
            # each holds the field it was made from: the model object, its device and a cloud
            # model's encoding (a plain model's numpy copy notices new weights by itself)
            self._planners.clear()
            self._planners_for = (self.model, stamp)
        if planner not in self._planners:
            self._planners[planner] = self.planner(planner)
        s, g = self._unit(starts, "starts"), self._unit(goals, "goals")
        results = self._planners[planner].plan_batch(s, g, time_limit)
        return [self._to_scene(r) for r in results]

    def plan(self, start, goal, planner: str = "mppi", time_limit: float | None = None) -> PlanResult:
        """One problem, as plan_batch. start, goal: (dof,) scene coordinates."""
        return self.plan_batch(start, goal, planner, time_limit)[0]

    def _to_scene(self, r: PlanResult) -> PlanResult:
        path = np.asarray(r.path, dtype=np.float64)
        if path.ndim == 2 and path.shape[1] == self.robot.dof:
            path = self.scene.from_unit(path)
        return dataclasses.replace(r, path=path, length=r.length * self.scene.scale)


def make_planner(name: str, robot, speed: SpeedField, cost=None) -> Planner:
    """One of PLANNERS over ``robot``; the learned planners need ``cost`` (a CostToGo)."""
    if name not in PLANNERS:
        raise ValueError(f"unknown planner {name!r}; choose from {', '.join(PLANNERS)}")
    if name in ("mppi", "gradient", "fallback") and cost is None:
        raise ValueError(f"planner {name!r} needs a trained field")
    if name in ("mppi", "gradient", "fallback"):
        from .planners.march import MarchConfig

        # the tensors a field planner hands its cost go where the field's weights are (a run
        # loaded on a GPU gets its queries there; the loop and the steps stay on the host)
        march = MarchConfig(device=getattr(cost, "device", "cpu"))
    if name in ("mppi", "fallback"):
        from .planners.mppi import MPPIConfig, MPPIPlanner

        mppi = MPPIPlanner(robot, cost, MPPIConfig(march=march))
        if name == "mppi":
            return mppi
        from .baselines.ompl_planners import OMPLPlanner
        from .planners.fallback import FallbackPlanner

        return FallbackPlanner(mppi, OMPLPlanner(robot, "rrtconnect"))
    if name == "gradient":
        from .planners.gradient import GradientConfig, GradientPlanner

        return GradientPlanner(robot, cost, GradientConfig(march=march))
    if name in ("rrtconnect", "prm"):
        from .baselines.ompl_planners import OMPLPlanner

        return OMPLPlanner(robot, name)
    from .planners.fmm_planner import FMMPlanner

    return FMMPlanner(robot, speed)
