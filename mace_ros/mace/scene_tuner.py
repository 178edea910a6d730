"""MACE over a whole scene: the cross-entropy update of the paper, over many targets of one scene at once.

Why: the prior is conditioned on the target, so the paper's update (fit the likelihood of the samples
that succeed) applied to a batch of targets of one scene adapts the conditional model to that scene.
Every later request there draws from it, where a per-target tune takes seconds and serves one target.

An iteration draws targets (the recent requests' and reachable points of a region), samples
configurations for each (half from the model being tuned, half from the prior it started from, so
that modes the model has not found yet keep entering the elite), refines them as the solver does and
checks the converged ones exactly. The elite is every sample that became a valid answer; Adam steps
maximise its log-likelihood, each target weighted equally (a hard target's few elites count as much
as an easy target's many).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from mace_ros.errors import InvalidInputError
from mace_ros.ik.refine import RefineOptions, refine, refine_pose
from mace_ros.prior.model import AutoregressiveGMM
from mace_ros.world.collision import Scene
from mace_ros.world.robot import RobotModel

REGION_MARGIN = 0.15  # m around the obstacles' bounds: the default region
NEAR_OBSTACLES = 0.10  # m: the default region's targets lie this close to an obstacle (where clearance is tight)
DRAW_BATCH = 1024  # points drawn at a time to find targets in a region
RECENT_JITTER = 0.02  # m: a recent request's target is trained on near where it was, not only on it


@dataclass(frozen=True)
class Region:
    """An axis-aligned box of the base frame (metres)."""

    low: tuple[float, float, float]
    high: tuple[float, float, float]

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in (*self.low, *self.high)) or any(h < lo for lo, h in zip(self.low, self.high)):
            raise InvalidInputError(f"region must be a finite box with min <= max, got {self.low} .. {self.high}")

    def contains(self, points: torch.Tensor) -> torch.Tensor:
        low, high = (torch.tensor(v, dtype=points.dtype, device=points.device) for v in (self.low, self.high))
        return ((points >= low) & (points <= high)).all(dim=-1)


def region_around(scene: Scene, margin: float = REGION_MARGIN) -> Region | None:
    """The obstacles' bounding box grown by `margin`: where a scene's targets are hard. None without obstacles."""
    parts = scene.exact.parts  # every obstacle part's bounding sphere, in the base frame
    if not parts:
        return None
    points = np.stack([c for p in parts for c in (p.center - p.radius, p.center + p.radius)])
    return Region(tuple((points.min(axis=0) - margin).tolist()), tuple((points.max(axis=0) + margin).tolist()))


@dataclass(frozen=True)
class Targets:
    """Positions (T, 3) and, for full-pose tuning, rotations (T, 3, 3) of the base frame."""

    positions: torch.Tensor
    rotations: torch.Tensor | None = None

    def __len__(self) -> int:
        return len(self.positions)

    @staticmethod
    def join(parts: Sequence["Targets"]) -> "Targets":
        """One batch of several (all of one kind: positions only, or full poses)."""
        rotations = None if parts[0].rotations is None else torch.cat([p.rotations for p in parts])
        return Targets(torch.cat([p.positions for p in parts]), rotations)


def region_targets(robot: RobotModel, scene: Scene, region: Region, n: int, full_pose: bool, generator: torch.Generator,
                   near: float | None = None, max_draws: int = 64) -> Targets:
    """n targets uniform in `region` as requests draw them: outside every obstacle, within the arm's
    reach and, with `near`, at most that far from an obstacle. Some may have no collision-free answer:
    they give no elite and cost one iteration's share. Full-pose targets take the tip orientation of a
    random configuration (an orientation the hand can have)."""
    low, high = (torch.tensor(v, dtype=robot.dtype) for v in (region.low, region.high))
    centre = torch.tensor(robot.spec.reach_center, dtype=robot.dtype)
    obstacles = scene.field
    found, have = [], 0
    for _ in range(max_draws):
        points = low + torch.rand(DRAW_BATCH, 3, generator=generator, dtype=robot.dtype) * (high - low)
        keep = (points - centre).norm(dim=1) <= robot.spec.reach_radius
        if not obstacles.empty:
            distance = obstacles.distance(points.to(robot.device)).cpu()
            keep &= (distance > 0) & (distance <= near if near is not None else True)
        found.append(points[keep])
        have += int(keep.sum())
        if have >= n:
            break
    if have < n:
        raise InvalidInputError(f"only {have} targets outside the obstacles and within reach in the region {region.low} .. "
                                f"{region.high}; give a region the arm reaches")
    positions = torch.cat(found)[:n].to(robot.device)
    rotations = robot.tip_pose(robot.uniform(n, generator=generator))[:, :3, :3] if full_pose else None
    return Targets(positions, rotations)


@dataclass(frozen=True)
class SceneTuneConfig:
    targets_per_iteration: int = 16
    samples_per_target: int = 16  # half from the model being tuned, half from the prior it started from
    steps_per_iteration: int = 2  # Adam steps on each iteration's elite
    lr: float = 3e-4
    pose_lr: float = 1e-4  # pose-conditioned models move far on a step that suits position ones
    recent_share: float = 0.5  # of each iteration's targets, from recent requests (when there are any)
    validation_targets: int = 24
    validation_samples: int = 8
    # Where fewer of the prior's validation samples than this refine into valid answers, the validation
    # set cannot show a gain (the long tunnel: 0 of 192 for the prior, and 0-3 of 1,536 for a model that
    # raised compute_ik's success by 30 points); a model is judged there on its tuning's fresh draws instead.
    rare_successes: int = 10
    chunk: int = 64  # rows refined between two pauses
    # What the elite holds: "answers", the valid configurations the samples refined into (the model learns
    # to start on them); "samples", the raw samples that refined into them; or "best", the answers and, for a
    # target none of whose samples is valid, its refined sample nearest to valid (least sphere penetration,
    # tip error beyond tolerance counted in tolerances), weighted by `miss_weight`: the paper's quantile
    # elite, one per target, so that an iteration of a hard scene, which rarely holds a valid answer,
    # still teaches (the long tunnel: 2-3x the valid raw samples on certified goals after 300 iterations;
    # the slot: the same).
    elite: str = "best"
    miss_weight: float = 0.25
    seed: int = 0

    def validate(self) -> None:
        if min(self.targets_per_iteration, self.samples_per_target, self.steps_per_iteration, self.validation_targets,
               self.validation_samples, self.chunk) < 1:
            raise InvalidInputError("scene tuning sizes must be positive")
        if self.elite not in ("answers", "samples", "best"):
            raise InvalidInputError(f"elite must be 'answers', 'samples' or 'best', got {self.elite!r}")
        if not 0 <= self.miss_weight <= 1:
            raise InvalidInputError(f"miss_weight must be in [0, 1], got {self.miss_weight}")
        if not (self.lr > 0 and self.pose_lr > 0 and 0 <= self.recent_share <= 1):
            raise InvalidInputError("scene tuning needs positive learning rates and a recent_share in [0, 1]")


@dataclass(frozen=True)
class SceneProgress:
    iteration: int
    success_rate: float  # of this iteration's raw samples (model and prior), refined into valid answers
    elapsed_s: float


@dataclass(frozen=True)
class FreshDraws:
    """How many of the samples each iteration draws (half from the model, half from the prior, for the same
    fresh targets) refined into valid answers, counted before the model trained on those targets: a paired,
    held-out comparison of model and prior, thousands of samples deep where a validation set holds hundreds."""

    own_valid: int = 0
    own_rows: int = 0
    prior_valid: int = 0
    prior_rows: int = 0

    def __add__(self, other: FreshDraws) -> FreshDraws:
        return FreshDraws(self.own_valid + other.own_valid, self.own_rows + other.own_rows,
                          self.prior_valid + other.prior_valid, self.prior_rows + other.prior_rows)

    def since(self, earlier: FreshDraws) -> FreshDraws:
        return FreshDraws(self.own_valid - earlier.own_valid, self.own_rows - earlier.own_rows,
                          self.prior_valid - earlier.prior_valid, self.prior_rows - earlier.prior_rows)

    @property
    def own_share(self) -> float:
        return self.own_valid / max(1, self.own_rows)

    @property
    def prior_share(self) -> float:
        return self.prior_valid / max(1, self.prior_rows)


@dataclass
class SceneTuneRun:
    """A model being tuned for one scene version, and how far it got (continued across calls)."""

    model: AutoregressiveGMM
    base: AutoregressiveGMM  # the prior it started from: half of every iteration's samples
    scene: Scene
    full_pose: bool
    optimizer: torch.optim.Optimizer
    generator: torch.Generator
    iterations: int = 0
    tuned_s: float = 0.0
    history: list[SceneProgress] = field(default_factory=list)
    start_label: str = "prior"  # what the run started from
    fresh: FreshDraws = FreshDraws()  # over the whole run; `since` a mark gives a slice's


Verify = Callable[[torch.Tensor], np.ndarray]  # (B, dof) -> (B,) bool, exact and collision-free in the run's scene
Pause = Callable[[], None]


class SceneTuner:
    """Runs scene-level MACE in slices: `start` makes a run on a copy of a model, `tune` continues it for
    a time (until its `stop()` says so), `raw_success` measures any model on held-out targets."""

    def __init__(self, robot: RobotModel, refine_options: RefineOptions, config: SceneTuneConfig = SceneTuneConfig()):
        config.validate()
        self.robot, self.refine_options, self.config = robot, refine_options, config

    def start(self, model: AutoregressiveGMM, base: AutoregressiveGMM, scene: Scene, full_pose: bool) -> SceneTuneRun:
        """A run on a copy of `model` (the prior, or a previous scene's model to warm-start from)."""
        tuned = copy.deepcopy(model).train().requires_grad_(True)
        lr = self.config.pose_lr if full_pose else self.config.lr
        optimizer = torch.optim.Adam(tuned.parameters(), lr=lr)
        generator = torch.Generator(device=self.robot.device).manual_seed(self.config.seed + scene.version)
        return SceneTuneRun(tuned, base, scene, full_pose, optimizer, generator)

    def tune(self, run: SceneTuneRun, seconds: float, draw_targets: Callable[[int, torch.Generator], Targets], verify: Verify,
             pause: Pause = lambda: None, on_progress: Callable[[SceneProgress], None] | None = None,
             stop: Callable[[], bool] = lambda: False) -> int:
        """Iterate for `seconds` (time spent paused counts) or until `stop()`, read between chunks; returns
        the iterations done. `draw_targets(n, generator)` gives each iteration's targets."""
        cfg = self.config
        ends = time.monotonic() + seconds
        done = 0
        while time.monotonic() < ends and not stop():
            started = time.monotonic()
            pause()
            targets = draw_targets(cfg.targets_per_iteration, run.generator)
            half = max(1, cfg.samples_per_target // 2)
            condition = run.model.condition(targets.positions, targets.rotations)
            with torch.no_grad():
                own = run.model.sample(condition, half, generator=run.generator)
                prior = run.base.sample(condition, cfg.samples_per_target - half, generator=run.generator)
            samples = torch.cat([own, prior], dim=1)  # (T, K, dof)
            k = samples.shape[1]
            flat = samples.reshape(-1, self.robot.dof)
            valid, answers, miss = self._valid(flat, targets, k, run.scene, verify, pause, stop)
            elite = flat if cfg.elite == "samples" else answers
            if stop():
                break
            judged = valid.reshape(len(targets), k)
            run.fresh = run.fresh + FreshDraws(int(judged[:, :half].sum()), half * len(targets),
                                               int(judged[:, half:].sum()), (k - half) * len(targets))
            if cfg.elite == "best":  # a target none of whose samples is valid: its nearest miss, weighted down
                unsolved = ~judged.any(dim=1)
                nearest = miss.reshape(len(targets), k).argmin(dim=1) + torch.arange(len(targets)) * k
                chosen = valid.clone()
                chosen[nearest[unsolved]] = True
            else:
                chosen = valid
            if chosen.any():
                owner = torch.arange(len(targets)).repeat_interleave(k)[chosen]
                weight = 1.0 / torch.bincount(owner, minlength=len(targets)).float()[owner]
                if cfg.elite == "best":
                    weight = torch.where(valid[chosen], weight, weight * cfg.miss_weight)
                weight = weight / weight.sum()
                rows = condition.repeat_interleave(k, dim=0)[chosen]
                for _ in range(cfg.steps_per_iteration):
                    pause()
                    run.optimizer.zero_grad(set_to_none=True)
                    (-(weight * run.model.log_prob(elite[chosen], rows)).sum()).backward()
                    run.optimizer.step()
            run.iterations += 1
            done += 1
            run.tuned_s += time.monotonic() - started
            progress = SceneProgress(run.iterations, float(valid.float().mean()), run.tuned_s)
            run.history.append(progress)
            if on_progress is not None:
                on_progress(progress)
        return done

    def frozen(self, run: SceneTuneRun) -> AutoregressiveGMM:
        """A copy of the run's model to serve: frozen (it samples faster) while the run goes on."""
        return copy.deepcopy(run.model).eval().requires_grad_(False)

    def raw_success(self, model: AutoregressiveGMM, targets: Targets, scene: Scene, verify: Verify, pause: Pause = lambda: None,
                    generator: torch.Generator | None = None) -> float:
        """The share of `model`'s raw samples (`validation_samples` per target) that refine into valid answers."""
        k = self.config.validation_samples
        with torch.no_grad():
            samples = model.sample(model.condition(targets.positions, targets.rotations), k, generator=generator)
        return float(self._valid(samples.reshape(-1, self.robot.dof), targets, k, scene, verify, pause)[0].float().mean())

    def _valid(self, flat: torch.Tensor, targets: Targets, k: int, scene: Scene, verify: Verify, pause: Pause,
               stop: Callable[[], bool] = lambda: False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(T*K,) bool: each sample, refined toward its target as the solver refines, is a valid exact answer;
        the refined configurations (T*K, dof); and how far each is from valid (T*K,), for the "best" elite."""
        options = self.refine_options
        positions = targets.positions.repeat_interleave(k, dim=0).to(self.robot.dtype)
        rotations = None if targets.rotations is None else targets.rotations.repeat_interleave(k, dim=0).to(self.robot.dtype)
        spheres, obstacles = scene.spheres, scene.field
        valid = torch.zeros(len(flat), dtype=torch.bool)
        answers = flat.clone()
        miss = torch.full((len(flat),), float("inf"))
        chunk = self.config.chunk
        for start in range(0, len(flat), chunk):
            pause()
            if stop():
                return valid, answers, miss
            rows = slice(start, start + chunk)
            q = flat[rows].to(self.robot.dtype)
            if rotations is None:
                done = refine(self.robot, q, positions[rows], options, spheres, obstacles)
                converged = done.error <= options.position_tolerance
            else:
                done = refine_pose(self.robot, q, positions[rows], rotations[rows], options, spheres, obstacles)
                converged = (done.error <= options.position_tolerance) & (done.rotation_error <= options.orientation_tolerance)
            if converged.any():
                converged[converged.clone()] = torch.from_numpy(verify(done.q[converged]))
            valid[rows] = converged.cpu()
            answers[rows] = done.q.to(answers.dtype)
            short = done.contact + (done.error - options.position_tolerance).clamp(min=0) / options.position_tolerance
            if rotations is not None:
                short = short + (done.rotation_error - options.orientation_tolerance).clamp(min=0) / options.orientation_tolerance
            miss[rows] = short.cpu().float()
        return valid, answers, miss


def mixed_targets(robot: RobotModel, scene: Scene, region: Region, near: float | None, full_pose: bool, recent: Sequence[Targets],
                  share: float) -> Callable[[int, torch.Generator], Targets]:
    """Each iteration's targets: `share` of them near recent requests' targets (when there are any), the
    rest from the region."""

    pool = [t for t in recent if (t.rotations is not None) == full_pose]
    every = Targets.join(pool) if pool else None

    def draw(n: int, generator: torch.Generator) -> Targets:
        n_recent = round(n * share) if every is not None else 0
        targets = region_targets(robot, scene, region, n - n_recent, full_pose, generator, near) if n > n_recent else None
        if n_recent:
            pick = torch.randint(len(every), (n_recent,), generator=generator)
            jitter = (torch.rand(n_recent, 3, generator=generator, dtype=every.positions.dtype) * 2 - 1) * RECENT_JITTER
            close = Targets(every.positions[pick] + jitter, None if every.rotations is None else every.rotations[pick])
            targets = close if targets is None else Targets.join([targets, close])
        return targets

    return draw
