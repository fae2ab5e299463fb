"""The `ntrl` command line: train, field, plan, eval, fmm-error, plot.

Everything the user types and reads is in scene units; bad input exits with status 2 and one
line on stderr, never a traceback.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from .checkpoint import CheckpointError
from .config import ConfigError, RunConfig, defaults_for_kind
from .planners.base import PlanResult
from .run import PLANNERS, Run, RunError, copy_scene
from .scene.base import SceneError


class UsageError(ValueError):
    """Bad command-line input."""


#: the figure formats `plot` writes (matplotlib's Agg, PDF and SVG back ends)
PLOT_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg")
USER_ERRORS = (UsageError, SceneError, ConfigError, CheckpointError, RunError)


# --- helpers ------------------------------------------------------------------------------
def _point(run: Run, values: list[float] | None, what: str) -> np.ndarray:
    """Scene-unit coordinates from the command line -> unit coordinates, checked."""
    if values is None:
        raise UsageError(f"--{what} is required")
    q = np.asarray(values, dtype=np.float64)
    if q.shape != (run.robot.dof,):
        raise UsageError(f"--{what} needs {run.robot.dof} numbers (the scene is {run.scene.dim}D), got {len(q)}")
    if not np.all(np.isfinite(q)):
        raise UsageError(f"--{what} must be finite numbers")
    lo, hi = run.scene.lower, run.scene.upper
    if np.any(q < lo) or np.any(q > hi):
        raise UsageError(f"{what} {values} is outside the scene bounds {lo.tolist()} .. {hi.tolist()}")
    u = run.scene.to_unit(q)
    if run.robot.exact_clearance(u[None])[0] <= 0:
        raise UsageError(f"{what} {values} is inside an obstacle")
    return u


def _output(path: str, flag: str = "--out", suffixes: tuple[str, ...] = ()) -> Path:
    """The file ``path`` to write, checked before any work so that a typo in it costs nothing:
    not a folder, and its folder either there and writable or makeable in the nearest folder
    that is (``_ready`` makes it when the result is there). suffixes: the formats accepted."""
    out = Path(path)
    if suffixes and out.suffix.lower() not in suffixes:
        raise UsageError(f"{flag} {path}: the file type must be one of {', '.join(suffixes)}")
    if out.is_dir():
        raise UsageError(f"{flag} {path} is a directory, not a file")
    base = out.absolute().parent
    while not base.exists():
        base = base.parent
    if not base.is_dir() or not os.access(base, os.W_OK):
        raise UsageError(f"{flag} {path}: cannot write in {base}")
    return out


def _ready(out: Path) -> Path:
    """``out`` with its folder made (after _output's check)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    return out


def _at_least(value: int, least: int, flag: str) -> None:
    if value < least:
        raise UsageError(f"{flag} must be at least {least}, got {value}")


def _time_limit(args) -> float | None:
    t = args.time_limit
    if t is not None and not (np.isfinite(t) and t > 0):
        raise UsageError(f"--time-limit must be a positive number of seconds, got {t}")
    return t


def result_to_json(run: Run, r: PlanResult) -> dict:
    """A PlanResult in scene units, as `plan` prints it."""
    path = run.scene.from_unit(np.asarray(r.path, dtype=np.float64)) if len(r.path) else np.zeros((0, run.robot.dof))
    length = r.length * run.scene.scale if np.isfinite(r.length) else None
    return {
        "success": bool(r.success),
        "path": np.round(path, 9).tolist() if r.success else [],
        "length": length if r.success else None,
        "planning_time_s": float(r.planning_time_s),
        "planner": r.planner,
        "error": r.error,
    }


def _load_run(args) -> Run:
    return Run.load(args.run, device=getattr(args, "device", "cpu") or "cpu")


# --- commands -----------------------------------------------------------------------------
def _init_model(source: str, dof: int, cfg: RunConfig):
    """The model of run directory or checkpoint ``source`` to train on from; its model settings
    replace cfg.model (the weights only fit the architecture they were trained with)."""
    from .checkpoint import load_checkpoint, model_settings_differ
    from .model.timefield import ModelConfig

    path = Path(source)
    model, meta = load_checkpoint(path / "checkpoint.pt" if path.is_dir() else path)
    if model.dof != dof:
        raise UsageError(f"--init {source}: its model is for {model.dof} DOF, the scene has {dof}")
    differ = model_settings_differ(meta, cfg.model)
    if differ:
        print(f"ntrl train: --init keeps the model settings of {source} ({', '.join(differ)} differ "
              "from the config)", file=sys.stderr)
    cfg.model = ModelConfig(**meta["run_config"]["model"])
    return model


def cmd_train(args) -> int:
    from .evaluate import default_eval_goals, fmm_error
    from .robot import PointRobot
    from .samples import make_samples
    from .scene.io import load_scene
    from .speed import SpeedField
    from .train import train

    scene = load_scene(args.scene)
    robot = PointRobot(scene)
    cfg = defaults_for_kind(scene.kind, robot.dof)
    if args.config:
        cfg = RunConfig.from_yaml(args.config, base=cfg)
    if args.epochs is not None:
        cfg.train.epochs = args.epochs
    if args.device:
        cfg.train.device = args.device
    if args.seed is not None:
        cfg.train.seed = cfg.samples.seed = cfg.model.seed = args.seed
    if args.eval_every is not None:
        cfg.train.eval_every = args.eval_every
    if args.compile:
        cfg.train.compile = True
    cfg.check()  # the command line's overrides too, before anything is written
    if cfg.train.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise UsageError("--device cuda asked for, but this torch sees no CUDA device")
    goals = default_eval_goals(robot, cfg.train.eval_goals)  # refuses a scene with no free space
    init = None
    if args.init:
        init = _init_model(args.init, robot.dof, cfg)  # before --out, which may be the same run
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scene_copy = copy_scene(args.scene, out / "scene")
    (out / "config.yaml").write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))
    speed = SpeedField(robot, cfg.speed, scene.kind)
    t0 = time.perf_counter()
    samples = make_samples(robot, speed, cfg.samples)
    t_samples = time.perf_counter() - t0
    refs: dict = {}  # fast marching per goal, solved at the first evaluation only
    evaluator = ((lambda m: fmm_error(m, robot, speed, goals, cfg.train.eval_grid, ref_grid=cfg.train.eval_ref_grid,
                                      refs=refs)) if cfg.train.eval_every else None)
    meta = {"scene": str(scene_copy.relative_to(out)), "kind": scene.kind, "dof": robot.dof,
            "status": "training", "sample_time_s": round(t_samples, 3)}
    log = out / "log.jsonl"
    if init is not None:
        meta["init_from"] = str(Path(args.init).resolve())
        if log.is_file() and Path(args.init).resolve() in (out.resolve(), (out / "checkpoint.pt").resolve()):
            # continuing a run in place: its history stays beside the new log, not deleted
            n = 1
            while (out / f"log.{n}.jsonl").exists():
                n += 1
            log.rename(out / f"log.{n}.jsonl")
            meta["earlier_logs"] = [f"log.{i}.jsonl" for i in range(1, n + 1) if (out / f"log.{i}.jsonl").exists()]
    log.unlink(missing_ok=True)
    # written first so that a run can be inspected (plan, plot) while it trains
    (out / "run.json").write_text(json.dumps(meta, indent=2))
    t1 = time.perf_counter()
    model, records = train(robot, samples, cfg, out, evaluator=evaluator, progress=not args.quiet, model=init,
                           speed=speed)
    t_train = time.perf_counter() - t1
    meta.update(status="done", epochs_run=len(records), train_time_s=round(t_train, 3),
                final=records[-1] if records else {})
    (out / "run.json").write_text(json.dumps(meta, indent=2))
    print(json.dumps({"run": str(out), "epochs": len(records), "train_time_s": round(t_train, 2),
                      **{k: v for k, v in meta["final"].items() if k in ("loss", "rel_error", "abs_error")}}))
    return 0


def cmd_field(args) -> int:
    from .baselines.fmm import grid_centres, grid_points
    from .evaluate import field_on_grid

    _at_least(args.grid, 2, "--grid")
    out = _output(args.out)
    speed_out = _output(args.speed_out, "--speed-out") if args.speed_out else None
    run = _load_run(args)
    goal = _point(run, args.goal, "goal")
    t = field_on_grid(run.model, run.robot, goal, args.grid, run.context()) * run.scene.scale
    pts = grid_points(grid_centres(run.robot, args.grid))
    free = (run.robot.exact_clearance(pts) > 0).reshape(t.shape)
    t = np.where(free, t, np.nan)
    with _ready(out).open("wb") as fh:  # np.save(path) would add ".npy" to a name without it
        np.save(fh, t.astype(np.float64))
    if speed_out is not None:
        import torch

        s = run.speed(torch.as_tensor(pts)).numpy().reshape(t.shape)
        with _ready(speed_out).open("wb") as fh:
            np.save(fh, np.where(free, s, np.nan))
    print(json.dumps({"out": args.out, "shape": list(t.shape), "speed_out": args.speed_out}))
    return 0


def _set_threads(args) -> None:
    """The CLI owns its process, so torch's process-wide thread count is its to set."""
    if args.threads is None:
        return
    if args.threads < 1:
        raise UsageError(f"--threads must be at least 1, got {args.threads}")
    import torch

    torch.set_num_threads(args.threads)


def cmd_plan(args) -> int:
    _set_threads(args)
    time_limit = _time_limit(args)
    run = _load_run(args)
    start, goal = _point(run, args.start, "start"), _point(run, args.goal, "goal")
    planner = run.planner(args.planner)
    r = planner.plan(start, goal, time_limit)
    print(json.dumps(result_to_json(run, r)))
    return 0 if r.success else 1


def read_problems(run: Run, path: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        data = json.loads(Path(path).read_text())
    except OSError as e:
        raise UsageError(f"cannot read problems file {path}: {e.strerror or e}") from None
    except json.JSONDecodeError as e:
        raise UsageError(f"problems file {path} is not valid JSON: {e}") from None
    if not isinstance(data, dict) or not isinstance(data.get("problems"), list) or not data["problems"]:
        raise UsageError(f"{path} must hold {{\"problems\": [{{\"start\": [...], \"goal\": [...]}}, ...]}}")
    starts, goals = [], []
    for i, p in enumerate(data["problems"]):
        if not isinstance(p, dict) or "start" not in p or "goal" not in p:
            raise UsageError(f"problem {i} in {path} needs 'start' and 'goal'")
        try:
            starts.append(_point(run, p["start"], "start"))
            goals.append(_point(run, p["goal"], "goal"))
        except (UsageError, TypeError, ValueError) as e:
            raise UsageError(f"problem {i} in {path}: {e}") from None
    return np.array(starts), np.array(goals)


def cmd_eval(args) -> int:
    from .evaluate import summarise

    _set_threads(args)
    time_limit = _time_limit(args)
    out_path = _output(args.out)
    run = _load_run(args)
    starts, goals = read_problems(run, args.problems)
    planner = run.planner(args.planner)
    results = [planner.plan(s, g, time_limit) for s, g in zip(starts, goals)]
    out = {"planner": args.planner, "results": [result_to_json(run, r) for r in results],
           "summary": summarise(results)}
    out["summary"]["mean_length"] *= run.scene.scale
    _ready(out_path).write_text(json.dumps(out, indent=1))
    print(json.dumps(out["summary"]))
    return 0


def cmd_fmm_error(args) -> int:
    from .evaluate import default_eval_goals, fmm_error

    _at_least(args.grid, 2, "--grid")
    _at_least(args.goals, 1, "--goals")
    if args.ref_grid is not None and args.ref_grid < args.grid:
        raise UsageError(f"--ref-grid ({args.ref_grid}) must be at least --grid ({args.grid})")
    run = _load_run(args)
    goals = default_eval_goals(run.robot, args.goals)
    e = fmm_error(run.model, run.robot, run.speed, goals, args.grid, run.context(), ref_grid=args.ref_grid)
    print(json.dumps({"mean_abs_error": e["abs_error"] * run.scene.scale, "mean_rel_error": e["rel_error"],
                      "spurious_minima": e["spurious_minima"], "rel_error_per_goal": e["rel_error_per_goal"],
                      "grid": args.grid,
                      "ref_grid": args.ref_grid or args.grid, "goals": len(goals),
                      "units": "scene"}))
    return 0


def cmd_plot(args) -> int:
    from .plots import plot_field

    _at_least(args.grid, 2, "--grid")
    out = _output(args.out, suffixes=PLOT_SUFFIXES)
    run = _load_run(args)
    goal = _point(run, args.goal, "goal")
    plot_field(run, goal, _ready(out), grid=args.grid)
    print(json.dumps({"out": args.out}))
    return 0


def cmd_replay(args) -> int:
    # ntrl_ros (rosbags, mcap) is optional: imported only by this command
    try:
        from ntrl_ros.planning import PlanServiceConfig
        from ntrl_ros.replay import ReplayError, replay
        from ntrl_ros.trainer import TrainerConfig, load_node_params
    except ImportError as e:
        raise UsageError(f"replay needs the ros extras (pip install rosbags mcap mcap-ros2-support): {e}") from None
    if args.planner not in PLANNERS:
        raise UsageError(f"unknown planner {args.planner!r}; choose from {', '.join(PLANNERS)}")
    tc = None
    if args.trainer_config:
        try:
            params = load_node_params(args.trainer_config, "ntrl_trainer")
            tc = TrainerConfig.from_params({**params, "out_dir": str(Path(args.out) / "runs")})
        except (OSError, ValueError, TypeError, yaml.YAMLError) as e:
            raise UsageError(f"trainer config {args.trainer_config}: {e}") from None
    if args.epochs is not None:
        tc = tc or TrainerConfig(out_dir=str(Path(args.out) / "runs"))
        tc.epochs = args.epochs
    sc = PlanServiceConfig(default_planner=args.planner, default_planning_time=args.planning_time)
    try:
        s = replay(args.bag, args.out, checkpoint=args.checkpoint, trainer_config=tc, service_config=sc,
                   wait_training=not args.no_wait)
    except ReplayError as e:
        raise UsageError(str(e)) from None
    print(json.dumps({k: s[k] for k in ("requests", "successes", "success_rate", "latency_s", "failures",
                                        "revalidation_failures", "trainings")}))
    return 0


# --- parser -------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ntrl", description="NTRL time fields for robot motion planning")
    sub = p.add_subparsers(dest="cmd", required=True)

    t = sub.add_parser("train", help="train a time field for a scene")
    t.add_argument("scene")
    t.add_argument("--out", required=True, help="run directory to write")
    t.add_argument("--config", help="YAML overriding the defaults of the scene kind")
    t.add_argument("--epochs", type=int)
    t.add_argument("--device", help="cpu or cuda")
    t.add_argument("--seed", type=int)
    t.add_argument("--eval-every", type=int, help="log the error against fast marching every N epochs")
    t.add_argument("--compile", action="store_true", help="torch.compile the training step (long runs)")
    t.add_argument("--init", metavar="RUN", help="start from this run's (or checkpoint's) weights: train a run "
                   "longer, or again after its scene changed (its model settings are kept)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(fn=cmd_train)

    f = sub.add_parser("field", help="T(q, goal) on a grid, NaN inside obstacles")
    f.add_argument("run")
    f.add_argument("--goal", type=float, nargs="+", required=True)
    f.add_argument("--grid", type=int, required=True)
    f.add_argument("--out", required=True)
    f.add_argument("--speed-out")
    f.set_defaults(fn=cmd_field)

    for name, fn, hlp in (("plan", cmd_plan, "plan one path"), ("eval", cmd_eval, "plan a problem set")):
        q = sub.add_parser(name, help=hlp)
        q.add_argument("run")
        if name == "plan":
            q.add_argument("--start", type=float, nargs="+", required=True)
            q.add_argument("--goal", type=float, nargs="+", required=True)
        else:
            q.add_argument("--problems", required=True)
            q.add_argument("--out", required=True)
        q.add_argument("--planner", default="mppi", choices=PLANNERS)
        q.add_argument("--time-limit", type=float, default=None, help="seconds per problem")
        q.add_argument("--threads", type=int, default=None, help="torch threads (default: one per core); 1 "
                       "keeps plans fast while other processes load the cores (docs/RESULTS.md 4g)")
        q.set_defaults(fn=fn)

    e = sub.add_parser("fmm-error", help="error of T against fast marching")
    e.add_argument("run")
    e.add_argument("--grid", type=int, default=128)
    e.add_argument("--goals", type=int, default=3)
    e.add_argument("--ref-grid", type=int, default=None,
                   help="solve fast marching on this finer grid, compared at the --grid cells")
    e.set_defaults(fn=cmd_fmm_error)

    pl = sub.add_parser("plot", help="T contours over the speed field, fast marching beside")
    pl.add_argument("run")
    pl.add_argument("--goal", type=float, nargs="+", required=True)
    pl.add_argument("--out", required=True)
    pl.add_argument("--grid", type=int, default=200)
    pl.set_defaults(fn=cmd_plot)

    r = sub.add_parser("replay", help="replay a bag's clouds and plan requests through trainer and planner")
    r.add_argument("bag", help="rosbag2 directory (MCAP) with /ntrl/cloud and /ntrl/plan_events")
    r.add_argument("--checkpoint", help="plan with this run directory instead of training on the clouds")
    r.add_argument("--out", required=True, help="directory to write (bag/ and summary.json)")
    r.add_argument("--planner", default="fallback", help="planner for requests that name none")
    r.add_argument("--planning-time", type=float, default=5.0, help="seconds for requests that say 0")
    r.add_argument("--trainer-config", help="trainer parameters YAML (config/trainer.yaml layout)")
    r.add_argument("--epochs", type=int, help="epochs per training (overrides the trainer config)")
    r.add_argument("--no-wait", action="store_true", help="do not wait for a training before answering")
    r.set_defaults(fn=cmd_replay)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except USER_ERRORS as e:
        print(f"ntrl {args.cmd}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ntrl {args.cmd}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
