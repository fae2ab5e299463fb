"""Replay a recorded bag through the trainer and planner logic, ROS-free (``ntrl replay``).

The bag's clouds (/ntrl/cloud) and plan requests (/ntrl/plan_events: PlanEvents, of which only
the request part is used) are taken in bag-time order. Clouds go to a ``TrainerLogic`` that
trains runs as the scene changes (or, with a checkpoint run, only into a CloudAccumulator);
each request is answered by a ``PlanService`` over the newest run. By default a request waits
for a training in progress (so answers are deterministic and reflect the scene seen so far;
``wait_training=False`` answers at once, NO_MODEL before the first run, as a live node would).
Every successful answer is re-validated against its run's scene with ``validate_path``.

Writes OUT/bag (RunBag: parameters, plan events with the new answers, paths, training status)
and OUT/summary.json (success rate, latency median/mean/p95, failures by error code name).
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from .bag import CLOUD, EVENTS, PATH, STATUS, RunBag, read_bag, trajectory_to_path
from .conversions import CloudAccumulator, joint_positions, joint_state_msg, pointcloud2_to_xyz
from .interfaces import MsgFactory
from .planning import ErrorCode, PlanService, PlanServiceConfig
from .trainer import TrainerConfig, TrainerLogic


class ReplayError(ValueError):
    """The bag or the output cannot be used (a user error)."""


def request_from_event(ev: Any, names: list[str], f: MsgFactory):
    """PlanPath_Request from a PlanEvent's request fields (rebuilt in our typestore)."""
    def state(js):
        try:
            return joint_state_msg(names, joint_positions(js, names), factory=f)
        except ValueError:  # malformed in the bag: pass it on as it is, PlanService reports it
            return f.new("sensor_msgs/msg/JointState", name=[str(n) for n in js.name],
                         position=f.float64s(np.asarray(js.position, dtype=np.float64)))
    return f.new("ntrl_msgs/srv/PlanPath_Request", start=state(ev.start), goal=state(ev.goal),
                 planner=str(ev.requested_planner), allowed_planning_time=float(ev.allowed_planning_time))


def _latency_stats(lat: list[float]) -> dict[str, float | None]:
    if not lat:
        return {"median": None, "mean": None, "p95": None}
    a = np.asarray(lat)
    return {"median": float(np.median(a)), "mean": float(a.mean()), "p95": float(np.percentile(a, 95))}


def replay(bag: str | Path, out: str | Path, checkpoint: str | Path | None = None,
           trainer_config: TrainerConfig | None = None, service_config: PlanServiceConfig | None = None,
           wait_training: bool = True, training_timeout: float = 3600.0) -> dict[str, Any]:
    """Replay ``bag`` into directory ``out`` (must not exist); returns the summary dict (also OUT/summary.json)."""
    from ntrl_core.run import Run
    from ntrl_core.validate import validate_path

    bag, out = Path(bag), Path(out)
    if not (bag / "metadata.yaml").is_file() and not bag.is_file():
        raise ReplayError(f"{bag} is not a rosbag2 bag (no metadata.yaml)")
    if out.exists():
        raise ReplayError(f"output {out} exists already, not overwriting")
    try:
        msgs = read_bag(bag, topics=[CLOUD, EVENTS])
    except Exception as e:  # rosbags raises several kinds for corrupt bags
        raise ReplayError(f"cannot read bag {bag}: {type(e).__name__}: {e}") from None
    out.mkdir(parents=True)
    f = MsgFactory()
    service = PlanService(None, config=service_config or PlanServiceConfig(), factory=f)
    current: dict[str, Any] = {"run": None}

    def use_run(path: Path) -> None:
        run = Run.load(path)
        current["run"] = run
        service.set_source(run)

    trainer = None
    accumulator = None
    if checkpoint is not None:
        try:
            use_run(Path(checkpoint))
        except ValueError as e:  # RunError, SceneError, CheckpointError are ValueErrors
            raise ReplayError(f"cannot load checkpoint run {checkpoint}: {e}") from None
        tc = trainer_config or TrainerConfig()
        accumulator = CloudAccumulator(tc.voxel, tc.change_threshold)
    else:
        tc = trainer_config or TrainerConfig(out_dir=str(out / "runs"))
        trainer = TrainerLogic(tc, on_run=use_run)

    names_default = ["x", "y", "z"]
    results: list[dict] = []
    n_clouds = 0
    t_wall = time.perf_counter()
    with RunBag(out / "bag", split_s=0) as log:
        log.write_parameters({"bag": str(bag), "checkpoint": str(checkpoint or ""), "wait_training": wait_training,
                              "trainer": asdict(tc), "service": asdict(service.config)},
                             msgs[0][1] if msgs else 0)
        last_state = None
        for topic, t, msg in msgs:
            if topic == CLOUD:
                n_clouds += 1
                try:
                    pts = pointcloud2_to_xyz(msg)
                except ValueError:
                    continue
                if trainer is not None:
                    trainer.on_cloud(pts, t * 1e-9)
                else:
                    accumulator.replace(pts)
            else:
                if trainer is not None and wait_training:
                    trainer.wait(training_timeout)
                run = current["run"]
                names = list(run.robot.joint_names) if run is not None else names_default
                req = request_from_event(msg, names, f)
                resp = service.handle(req)
                ev = service.event(req, resp, (t // 1_000_000_000, t % 1_000_000_000), service.last_latency)
                log.write(EVENTS, ev, t)
                r = {"t_ns": int(t), "error_code": int(resp.error_code),
                     "error": _code_name(int(resp.error_code)), "latency_s": float(service.last_latency),
                     "planning_time_s": float(resp.planning_time), "planner": str(resp.planner),
                     "message": str(resp.message), "run": str(run.path) if run is not None else ""}
                if resp.error_code == ErrorCode.SUCCESS:
                    log.write(PATH, trajectory_to_path(resp.trajectory, f), t)
                    q = np.array([np.asarray(p.positions, dtype=np.float64) for p in resp.trajectory.points])
                    v = validate_path(run.robot, run.robot.to_unit(q), min_clearance=service.config.min_clearance)
                    r.update(revalidated=bool(v.valid), min_clearance=float(v.min_clearance * run.scene.scale),
                             waypoints=len(q))
                results.append(r)
            if trainer is not None:
                s = trainer.status()
                if s["state"] != last_state:
                    last_state = s["state"]
                    log.write(STATUS, trainer.status_msg(t * 1e-9, f), t)
        if trainer is not None:
            trainer.wait(training_timeout)
            end = msgs[-1][1] if msgs else 0
            log.write(STATUS, trainer.status_msg(end * 1e-9, f), end)

    ok = [r for r in results if r["error_code"] == ErrorCode.SUCCESS]
    failures: dict[str, int] = {}
    for r in results:
        if r["error_code"] != ErrorCode.SUCCESS:
            failures[r["error"]] = failures.get(r["error"], 0) + 1
    summary = {
        "bag": str(bag), "out_bag": str(out / "bag"), "checkpoint": str(checkpoint) if checkpoint else None,
        "clouds": n_clouds, "requests": len(results), "successes": len(ok),
        "success_rate": len(ok) / len(results) if results else None,
        "latency_s": _latency_stats([r["latency_s"] for r in results]),
        "planning_time_s": _latency_stats([r["planning_time_s"] for r in results]),
        "failures": failures,
        "revalidated": sum(r["revalidated"] for r in ok),
        "revalidation_failures": sum(not r["revalidated"] for r in ok),
        "trainings": trainer.trainings if trainer is not None else 0,
        "training_state": trainer.status()["state_name"] if trainer is not None else None,
        "runs": sorted({r["run"] for r in results if r["run"]}),
        "wall_s": round(time.perf_counter() - t_wall, 3),
        "results": results,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def _code_name(code: int) -> str:
    for name, value in ErrorCode.names().items():
        if value == code:
            return name
    return str(code)

