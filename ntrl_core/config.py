"""Run configuration: dataclasses with working defaults per scene kind, loaded from YAML."""
from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import yaml

from .losses import SCHEDULED_LOSS_SETTINGS, LossConfig
from .model.metrics import METRICS
from .model.timefield import ModelConfig
from .roadmap import RoadmapConfig
from .samples import SampleConfig
from .speed import SpeedConfig


class ConfigError(ValueError):
    """A configuration file is malformed (message meant for the user)."""


@dataclass
class TrainConfig:
    epochs: int = 500
    batch_size: int = 2000
    steps_per_epoch: int = 5
    lr: float = 4e-3
    #: "cosine": decay to lr * lr_final_ratio over the epochs (settles the oscillation a high lr
    #: brings late in training); "constant": the demo's fixed rate
    lr_schedule: str = "cosine"
    lr_final_ratio: float = 0.05
    weight_decay: float = 0.1
    #: divide each step's loss by the previous epoch's mean loss (the demo)
    normalise_loss: bool = True
    #: restore the best of the last ``rollback_keep`` states when the epoch loss jumps by rollback_ratio
    rollback: bool = True
    rollback_ratio: float = 1.2
    rollback_keep: int = 5
    #: give up a rollback after this many in a row and keep the epoch: when every epoch from the
    #: restored state jumps again, the jump is measured against a loss that was the lowest of
    #: noisy epochs, not caused by one bad step (a run with roadmap anchors sat at one state for
    #: 150 of its 174 epochs so; docs/RESULTS.md 3n). 0: never give up (the demo)
    rollback_max_repeats: int = 5
    device: str = "cpu"
    threads: int | None = None  # None: all cores
    #: torch.compile the loss (1.5x per step on a 2-core CPU at width 128, ~30 s to compile:
    #: worth it for runs of more than a few hundred steps)
    compile: bool = False
    #: how the loss gets grad_q T (the same values either way): "autograd", a double backward,
    #: 1.4-1.9x faster per epoch on a 2-core CPU than "tangent", forward tangents through each
    #: layer with no double backward, which is what torch.compile needs (docs/RESULTS.md 3g);
    #: "auto": tangent when compiling, else autograd
    input_grad: str = "auto"
    seed: int = 0
    #: log the error against fast marching every N epochs (0 = never; costs one grid solve)
    eval_every: int = 0
    eval_grid: int = 64
    #: compare with fast marching solved on this finer grid, read at the eval_grid cells (None:
    #: on eval_grid itself, whose own error is several percent in a maze, docs/RESULTS.md 3h)
    eval_ref_grid: int | None = None
    #: goals of that evaluation (default_eval_goals: the first three are always the same three).
    #: Ten goals move a maze field's error by up to 0.2 points from its three-goal figure, more
    #: than most gaps between variants (docs/RESULTS.md 3r); each goal costs one fast-marching
    #: solve per run and one grid of the field per evaluation
    eval_goals: int = 3
    #: stop early once the logged relative error against fast marching is below this
    target_rel_error: float | None = None
    #: stop after this many seconds of training (None = run all epochs)
    time_budget_s: float | None = None
    #: pairs per scene held out of training (the last ones of its samples); their loss is logged
    #: as val_loss every eval_every epochs. A loss that falls on the training pairs while it
    #: rises here means the field fits its samples, not the PDE between them
    val_pairs: int = 0
    #: draw training pairs by their last loss (residual-based resampling): a pair's chance goes
    #: as (its loss / its batch's mean loss) ** priority; 0 = uniform draws, the default
    priority: float = 0.0
    #: with priority > 0, this share of every batch is still drawn uniformly, so every pair is seen
    priority_uniform: float = 0.5
    #: continuation in the wall speed: the loss sees max(S*, floor), the floor falling
    #: geometrically from wall_speed_start to S*'s own minimum over the first wall_speed_until
    #: share of the epochs, then S* itself. At floor 1 the field is Euclidean and easy; lowering
    #: the floor moves the PDE, and its solution, continuously to the scene's. None = off
    wall_speed_start: float | None = None
    wall_speed_until: float = 0.5
    #: an exponential moving average of the weights, updated once an epoch (after the rollback
    #: decision) with this decay, warmed up over the first epochs (0 = off; 0.9 averages over
    #: about the last ten epochs). The average is what gets evaluated, checkpointed and
    #: returned; with eval_every, the trained weights' own error is logged beside it as
    #: raw_rel_error, and their last state is kept in checkpoint_raw.pt
    ema_decay: float = 0.0
    #: keep the trained weights of the last N epochs (after each epoch's rollback decision) as
    #: RUN/snapshots/eNNNN.pt, so that other averages of them can be scored after the run
    #: (scripts/diag_weight_average.py); ~1 MB each for a point robot's field, the older ones
    #: deleted as training goes (so a run stopped by time_budget_s keeps its last N), and an
    #: earlier run's in the same folder when training starts. 0 = none
    snapshots: int = 0


@dataclass
class RunConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    speed: SpeedConfig = field(default_factory=SpeedConfig)
    samples: SampleConfig = field(default_factory=SampleConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    roadmap: RoadmapConfig = field(default_factory=RoadmapConfig)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None, base: RunConfig | None = None) -> RunConfig:
        """Overlay ``d`` (nested sections) on ``base`` (default: RunConfig())."""
        cfg = base or cls()
        if d is None:
            return cfg
        if not isinstance(d, dict):
            raise ConfigError("a config must be a mapping of sections (model, loss, speed, samples, train, roadmap)")
        out = {}
        for f in dataclasses.fields(cls):
            section = getattr(cfg, f.name)
            vals = d.get(f.name) or {}
            if not isinstance(vals, dict):
                raise ConfigError(f"config section {f.name!r} must be a mapping")
            names = {x.name for x in dataclasses.fields(section)}
            unknown = sorted(set(vals) - names)
            if unknown:
                raise ConfigError(f"unknown key(s) in config section {f.name!r}: {', '.join(unknown)}")
            out[f.name] = dataclasses.replace(section, **vals)
        unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ConfigError(f"unknown config section(s): {', '.join(unknown)}")
        cfg = cls(**out)
        cfg.check()
        return cfg

    def check(self) -> None:
        """Raise ConfigError for settings that are spelled right but cannot work."""
        choices = {("loss", "td_cost"): ("start", "path"), ("train", "lr_schedule"): ("cosine", "constant"),
                   ("train", "input_grad"): ("auto", "autograd", "tangent")}
        for (section, key), allowed in choices.items():
            value = getattr(getattr(self, section), key)
            if value not in allowed:
                raise ConfigError(f"{section}.{key} must be one of {', '.join(allowed)}; got {value!r}")
        if self.train.compile and self.train.input_grad == "autograd":
            raise ConfigError("train.compile needs train.input_grad 'tangent' or 'auto': torch.compile "
                              "cannot trace autograd's double backward")
        if not isinstance(self.loss.td_points, int) or self.loss.td_points < 2:
            raise ConfigError(f"loss.td_points must be an integer of at least 2; got {self.loss.td_points!r}")
        m = self.model
        if m.kind not in ("metric", "ntf") or (m.kind == "metric" and m.metric not in METRICS):
            raise ConfigError(f"model.kind must be metric or ntf, and a metric model's model.metric one of "
                              f"{', '.join(sorted(METRICS))}; got {m.kind!r}, {m.metric!r}")
        if m.kind == "ntf" and m.euclidean_prior:
            raise ConfigError("model.euclidean_prior is for metric models, not kind 'ntf'")
        if (m.kind, m.metric) == ("metric", "l1linf") and m.groups is not None and not (
                isinstance(m.groups, int) and not isinstance(m.groups, bool) and m.groups >= 1
                and m.latent % m.groups == 0):
            raise ConfigError(f"model.groups must be null or a whole divisor of model.latent ({m.latent}); "
                              f"got {m.groups!r}")
        if not (m.sigma_high >= 0 and 0 <= m.high_share <= 1):
            raise ConfigError(f"model.sigma_high must be >= 0 and model.high_share in [0, 1]; got "
                              f"{m.sigma_high!r}, {m.high_share!r}")
        if not (isinstance(m.grid_levels, int) and m.grid_levels >= 0) or (m.grid_levels and not (
                m.grid_features >= 1 and 1 <= m.grid_min_res <= m.grid_max_res and m.grid_table_size >= 1)):
            raise ConfigError(f"model.grid_levels must be an integer >= 0; with grid levels, grid_features >= 1, "
                              f"1 <= grid_min_res <= grid_max_res and grid_table_size >= 1; got {m.grid_levels!r}, "
                              f"{m.grid_features!r}, {m.grid_min_res!r}, {m.grid_max_res!r}, {m.grid_table_size!r}")
        lc = self.loss
        for name in SCHEDULED_LOSS_SETTINGS:
            start, end = getattr(lc, name), getattr(lc, name + "_end")
            if not (start >= 0 and (end is None or end >= 0)):
                raise ConfigError(f"loss.{name} and loss.{name}_end must be >= 0 ({name}_end may be null); "
                                  f"got {start!r}, {end!r}")
        if not (isinstance(lc.rollout_steps, int) and lc.rollout_steps >= 0 and 0 < lc.rollout_share <= 1
                and (lc.rollout_step is None or lc.rollout_step > 0)
                and (lc.rollout_huber is None or lc.rollout_huber > 0)):
            raise ConfigError(f"loss.rollout_steps must be an integer >= 0, loss.rollout_share in (0, 1], "
                              f"loss.rollout_step and loss.rollout_huber > 0 (or null); got {lc.rollout_steps!r}, "
                              f"{lc.rollout_share!r}, {lc.rollout_step!r}, {lc.rollout_huber!r}")
        r = self.roadmap
        if not (isinstance(r.nodes, int) and r.nodes >= 0) or (r.nodes and not (
                r.nodes > r.neighbours >= 1 and r.sources >= 1 and r.edge_samples >= 2 and r.pairs >= 1
                and r.weight >= 0 and 0 <= r.stretch < 1)):
            raise ConfigError(f"roadmap.nodes must be an integer >= 0; with nodes, nodes > neighbours >= 1, "
                              f"sources >= 1, edge_samples >= 2, pairs >= 1, weight >= 0 and stretch in [0, 1); "
                              f"got {r.nodes!r}, {r.neighbours!r}, {r.sources!r}, {r.edge_samples!r}, {r.pairs!r}, "
                              f"{r.weight!r}, {r.stretch!r}")
        t = self.train
        counts = {"epochs": (t.epochs, 1), "batch_size": (t.batch_size, 1), "steps_per_epoch": (t.steps_per_epoch, 1),
                  "eval_every": (t.eval_every, 0), "eval_grid": (t.eval_grid, 2)}
        for name, (value, least) in counts.items():
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= least):
                raise ConfigError(f"train.{name} must be an integer of at least {least}; got {value!r}")
        if not (isinstance(t.lr, (int, float)) and t.lr > 0):
            raise ConfigError(f"train.lr must be a number > 0; got {t.lr!r}")
        if t.time_budget_s is not None and not (isinstance(t.time_budget_s, (int, float)) and t.time_budget_s > 0):
            raise ConfigError(f"train.time_budget_s must be > 0 seconds, or null; got {t.time_budget_s!r}")
        rm = self.train.rollback_max_repeats
        if not (isinstance(rm, int) and rm >= 0):
            raise ConfigError(f"train.rollback_max_repeats must be an integer >= 0; got {rm!r}")
        eg, er = self.train.eval_grid, self.train.eval_ref_grid
        if er is not None and not (isinstance(er, int) and er >= eg):
            raise ConfigError(f"train.eval_ref_grid must be an integer of at least train.eval_grid ({eg}), or null; "
                              f"got {er!r}")
        ng = self.train.eval_goals
        if not (isinstance(ng, int) and ng >= 1):
            raise ConfigError(f"train.eval_goals must be an integer of at least 1; got {ng!r}")
        vp = self.train.val_pairs
        if not isinstance(vp, int) or vp < 0 or (vp and not self.train.eval_every):
            raise ConfigError(f"train.val_pairs must be an integer >= 0, and needs train.eval_every > 0; got {vp!r}")
        if not (t.priority >= 0 and 0 <= t.priority_uniform <= 1):
            raise ConfigError(f"train.priority must be >= 0 and train.priority_uniform in [0, 1]; got "
                              f"{t.priority!r}, {t.priority_uniform!r}")
        if not (isinstance(t.ema_decay, (int, float)) and 0 <= t.ema_decay < 1):
            raise ConfigError(f"train.ema_decay must be in [0, 1) (0 = off); got {t.ema_decay!r}")
        if not (isinstance(t.snapshots, int) and t.snapshots >= 0):
            raise ConfigError(f"train.snapshots must be an integer >= 0 (0 = none); got {t.snapshots!r}")
        if t.wall_speed_start is not None and not (0 < t.wall_speed_start <= 1 and 0 < t.wall_speed_until <= 1):
            raise ConfigError(f"train.wall_speed_start must be in (0, 1] (or null) and train.wall_speed_until "
                              f"in (0, 1]; got {t.wall_speed_start!r}, {t.wall_speed_until!r}")

    @classmethod
    def from_yaml(cls, path: str | Path, base: RunConfig | None = None) -> RunConfig:
        try:
            text = Path(path).read_text()
        except OSError as e:
            raise ConfigError(f"cannot read config {path}: {e.strerror or e}") from None
        try:
            d = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise ConfigError(f"config {path} is not valid YAML: {str(e).splitlines()[0]}") from None
        try:
            return cls.from_dict(d, base)
        except TypeError as e:
            raise ConfigError(f"config {path}: {e}") from None


def defaults_for_kind(kind: str, dof: int) -> RunConfig:
    """Settings that work per scene kind (the paper's and demo's where they exist)."""
    cfg = RunConfig()
    if kind != "arm":
        # point robots: the demo's reshaping makes the slow band around obstacles ~8x slower
        # than the plain clip (S* ~ 0.012 at d_min), so no geodesic tunnels through thin walls
        cfg.speed = SpeedConfig(reshape_a=1.025)
        # a 2-core CPU trains width 128 several times faster than 256 (docs/RESULTS.md)
        cfg.model.width = 128
        # TD steps costed along their length: a 0.02 step crosses a maze's 0.02-thick walls, and
        # charging it the start's speed taught T to leak through them; with the honest cost the
        # TD term can carry 3x the paper's weight (mazes 10-15 points better, docs/RESULTS.md 3e)
        cfg.loss.td_cost = "path"
        cfg.loss.td_points = 5
        cfg.loss.w_td = 3e-3
        # a moving average of the weights: lower error than the trained weights at every
        # evaluation of five maze_c runs (ours and NTF), 0.05-0.11 points at the end of 250
        # epochs and up to 2 points mid-run (docs/RESULTS.md 3r); below them too on maze_a and
        # c3d_0 at the end, level on indoor_0, up to 0.06 points above on maze_b (3t)
        cfg.train.ema_decay = 0.9
    if kind in ("maze", "indoor"):
        # the metric's 256 entries in 8 groups of 32, not the paper's 16 x 16. Mazes: lower on all
        # ten paired runs (six seeds on maze_c, two on maze_a and maze_b), 0.073 points on
        # average, which puts ours ahead of NTF on maze_c (1.184 % over six seeds against 1.228);
        # 4 groups level with 8 there (+0.037 over two seeds), 32 worse (docs/RESULTS.md 3am,
        # 3an). Indoors: lower on all four pairs (two plans, two seeds) after 150 epochs, 0.19
        # points (3.3 se). c3d keeps the square split: level over five pairs (-0.009, se 0.025)
        # with more spurious minima (3an)
        cfg.model.groups = 8
    if kind == "maze":
        # a sharper soft maximum in the L1-of-L-infinity metric than the demo's k = 10, at whose
        # small per-entry differences a group's maximum is nearly its mean: 0.06 points lower
        # on the mazes over six paired runs (maze_c 1.39-1.41 against 1.47-1.52 % on three
        # seeds); no better in 3D, where k stays 10 (docs/RESULTS.md 3v)
        cfg.model.sharpness = 30.0
        # L_N at a fifth of the demo's weight: at or below the full weight in seven of eight
        # paired runs over the three mazes and three seeds, 0.02 points lower on average (maze_b
        # 0.07); the term's pull across narrow corridors costs more than it aligns there
        # (docs/RESULTS.md 3x). Kept on with the divided anchors: dropping it was 0.030 points
        # lower over thirteen paired runs (2.2 standard errors, 3ai), 0.024 over fifteen once
        # maze_a's and maze_b's fifth seeds were in (1.8, under the 2-se rule for dropping it;
        # maze_a level, maze_b -0.02, maze_c -0.06), and ten minutes on maze_a had it 0.17
        # higher without (3aj). 3D kinds keep 1e-3: without, c3d_0 +0.20, indoor_0 +0.02 (3aj)
        cfg.loss.w_normal = 2e-4
        # L_E's weight eased from 0.01 to 0.003 along the cosine: lower on maze_a (three seeds,
        # 1.21 against 1.32 %) and maze_b (1.15 against 1.17), level on maze_c (1.40 against
        # 1.38); 0.04 points lower over eight paired runs. Late in training the anchors and the
        # TD term carry T across a maze's corridors, and the Eikonal term's pull matters less
        # (to zero it cost maze_c 0.1, docs/RESULTS.md 3w; 3y)
        cfg.loss.w_eikonal_end = 3e-3
        # ten minutes revisit 100k pairs some 70 times; 1M fresh ones (12 s to draw) ended 2 points
        # lower on two seeds each (docs/RESULTS.md 3g)
        cfg.samples.n_pairs = 1_000_000
    if kind in ("maze", "c3d", "indoor"):
        # anchors from a roadmap of the free space: the local terms alone leave whole branches
        # at the wrong level (maze_a 9.3 % after ten minutes against converged fast marching);
        # with them, 1.5-2.0 % on all three mazes (docs/RESULTS.md 3n), and in 3D 150 epochs
        # reach 5-6 % where they reach 7-22 % without (docs/RESULTS.md 3o).
        # Indoors twice the neighbours: the graph sits 2.5 % above the truth, not 3.5-4 %
        # (median, indoor_0), and the field was lower on all four indoor pairs (two plans, two
        # seeds), 0.53 points on average; the graph builds in 19 s against 11 (3ae).
        # A graph path is a path, so the anchors sit above the truth and the field followed
        # them up; their targets are divided by the graph's measured excess (3af): 0.5-0.8 % in
        # the mazes against fast marching on 1024 cells (medians per source), 3-4 % in c3d and
        # 2.5 % indoors against 256 cells (3ae). Mazes at 1.008, with the point robots' 0.9
        # average (below 0.97 on all six runs once the anchors are divided; without, 0.97 had
        # been best, 3z): lower than the former defaults on all six paired runs (three mazes,
        # two seeds), 0.27 points on average; 1.012 was worse on maze_a (0.88 against 0.75).
        # c3d at 1.03, indoors at 1.02: lower on all seven scenes after 150 epochs, 0.51 points
        # on average, and falling to the last epoch, where all 24 undivided runs with 64
        # neighbours rose over the last third (3ae)
        cfg.roadmap = RoadmapConfig(nodes=20_000, neighbours=128 if kind == "indoor" else 64,
                                    stretch={"maze": 0.008, "c3d": 0.03, "indoor": 0.02}[kind])
    if kind in ("maze", "c3d"):
        # the anchors at a quarter of the weight: lower than at 1.0 in seven of eight paired runs
        # over the three mazes, 0.07 points on average; 0.5 is level with it (maze_c prefers it)
        # and 0.1 worse (docs/RESULTS.md 3ac, 3ad). The causality weight scales the paper's terms,
        # not the anchors, so the two together set their balance. In c3d lower on every one of
        # the five scenes and two seeds, by 0.5 points on average, measured with the anchors
        # undivided. Indoors 0.25 was higher on both plans (3ae)
        cfg.roadmap.weight = 0.25
    if kind == "arm":
        cfg.model.sigma = 0.2
        cfg.model.scale = 0.1
        cfg.loss.td_step = 0.005
        cfg.loss.w_normal = 2e-4
        cfg.speed = SpeedConfig(reshape_a=1.0, safety_margin=0.01)
    return cfg
