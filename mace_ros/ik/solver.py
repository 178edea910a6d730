"""The IK solve pipeline: candidates → screen → obstacle-aware refine → exact check → distinct, ranked answers.

Candidates come from a model (the prior, or a posterior MACE tuned for this target and scene). The
cheap stages run on tensors over the whole batch (FK screen, refinement against the sphere model);
only the best refined candidates pay for the exact check on the robot's meshes, which decides. The
loop draws new batches until it has enough distinct verified solutions or the budget is spent, and
returns what it has then. Many requests are solved together, one refinement iteration at a time
(`BatchSolver`).

A request with an orientation is a full-pose request: its candidates come from the pose prior when
the solver has one (else the position prior at the target position), are screened by position error
plus `rotation_scale` x orientation error, refined with `refine_pose`, and answer only within both
tolerances. Position-only requests take the position path unchanged.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import Enum

import torch

from mace_ros.errors import InvalidInputError
from mace_ros.ik.refine import MIN_POLISH, RefineOptions, pose_task, position_task, probe
from mace_ros.ik.score import TargetConditioned
from mace_ros.prior.model import AutoregressiveGMM
from mace_ros.world.collision import CollisionWorld, Scene
from mace_ros.world.rotation import as_rotation_matrix, rotation_error


CHECK_RESERVE_S = 0.008  # of a request's time, kept for exact checks after refinement (a chunk takes a few ms)


class Status(str, Enum):
    SUCCESS = "success"
    UNREACHABLE = "unreachable"
    TARGET_IN_OBSTACLE = "target_in_obstacle"
    NO_COLLISION_FREE = "no_collision_free"
    NOT_CONVERGED = "not_converged"


@dataclass(frozen=True)
class SolveOptions:
    batch_size: int = 256  # candidates drawn per round
    refine_top_k: int = 64  # closest candidates refined per round
    position_tolerance: float = 1e-3  # metres
    orientation_tolerance: float = 0.01  # rad, for requests with an orientation
    refine: RefineOptions = RefineOptions()
    distinct_threshold: float = 0.1  # rad, joint-space L2 distance between returned solutions
    fallback_fraction: float = 0.25  # share of each batch drawn from the fallback model (the prior), if given

    def validate(self) -> None:
        if self.batch_size < 1 or self.refine_top_k < 1 or self.refine.iterations < 0:
            raise InvalidInputError("batch_size and refine_top_k must be positive")
        if not 0 <= self.fallback_fraction < 1:
            raise InvalidInputError("fallback_fraction must be in [0, 1)")
        if not self.position_tolerance > 0 or not self.orientation_tolerance > 0 or not self.distinct_threshold >= 0:
            raise InvalidInputError("position_tolerance and orientation_tolerance must be positive and distinct_threshold non-negative")

    def refine_options(self) -> RefineOptions:
        return replace(self.refine, position_tolerance=self.position_tolerance, orientation_tolerance=self.orientation_tolerance)


@dataclass
class SolveResult:
    status: Status
    message: str
    solutions: torch.Tensor  # (k, dof), ranked
    errors: torch.Tensor  # (k,) metres
    elapsed_s: float = 0.0
    time_to_first_s: float = math.nan
    stats: dict[str, int] = field(default_factory=dict)
    scene_version: int = -1  # the scene every solution was verified in
    orientation_errors: torch.Tensor | None = None  # (k,) rad; None for a position-only request

    @property
    def ok(self) -> bool:
        return self.status is Status.SUCCESS


def _as_model(model: AutoregressiveGMM | TargetConditioned, target: torch.Tensor) -> TargetConditioned:
    return TargetConditioned(model, target) if isinstance(model, AutoregressiveGMM) else model


@dataclass(frozen=True)
class SolveRequest:
    """One IK request as the solver takes it: already validated at the edge (see `check_request`)."""

    target: torch.Tensor  # (3,) base frame
    n_solutions: int = 1
    budget_s: float = 0.1
    seed_q: torch.Tensor | None = None  # (dof,): rank answers by distance to it
    model: TargetConditioned | None = None  # a posterior tuned for this target; None: the prior alone
    avoid_collisions: bool = True
    raw_check: int = 0  # first draws followed through refinement unscreened: how many become valid answers (of those done in time)
    orientation: torch.Tensor | None = None  # unit quaternion (x, y, z, w) or 3x3 matrix: a full-pose request


class _Job:
    """The solver's working state for one request of a batch."""

    def __init__(self, request: SolveRequest, rotation: torch.Tensor | None, prior: AutoregressiveGMM,
                 pose_prior: AutoregressiveGMM | None, options: SolveOptions, start: float, scene_version: int):
        self.request = request
        self.target = request.target
        self.rotation = rotation  # (3, 3) for a full-pose request
        self.start = start
        self.deadline = start + request.budget_s
        self.scene_version = scene_version
        self.n = request.n_solutions
        self.rotation_scale = options.refine.rotation_scale  # m per rad, to rank full-pose answers
        self.sampler = request.model
        # The prior that draws (or backs up) this request's candidates, and its condition vector.
        self.prior = pose_prior if rotation is not None and pose_prior is not None else prior
        self.condition = self.prior.condition(self.target, rotation)[0]
        self.backup = TargetConditioned(self.prior, self.target, rotation) if request.model is not None else None
        # One answer wanted: half batches, so the first round (and the first answer) comes sooner.
        self.batch, self.top_k = (options.batch_size, options.refine_top_k) if self.n > 1 else (
            max(1, options.batch_size // 2), max(1, options.refine_top_k // 2))
        self.found: list[torch.Tensor] = []
        self.errors: list[float] = []
        self.angles: list[float] = []
        self.time_to_first = math.nan
        self.stats = {"rounds": 0, "sampled": 0, "converged": 0, "clear": 0, "checked": 0, "verified": 0,
                      "raw_checked": 0, "raw_answers": 0}
        self.reserve = torch.empty(0, self.prior.dof)  # screened draws waiting for refinement (see BatchSolver._draw)
        self.result: SolveResult | None = None

    @property
    def needs_answers(self) -> bool:
        return len(self.found) < self.n

    @property
    def open(self) -> bool:
        return self.result is None and self.needs_answers and time.perf_counter() < self.deadline

    @property
    def wanted(self) -> int:
        return max(4, 2 * (self.n - len(self.found)))

    def add(self, q: torch.Tensor, error: float, distinct: float, angle: float = 0.0) -> None:
        if self.found and torch.stack(self.found).sub(q).norm(dim=1).min() <= distinct:
            return
        self.stats["verified"] += 1
        self.found.append(q)
        self.errors.append(error)
        self.angles.append(angle)
        if len(self.found) == 1:
            self.time_to_first = time.perf_counter() - self.start

    def finish(self, status: Status, message: str, dof: int, device: torch.device) -> SolveResult:
        order: list[int] = list(range(len(self.found)))
        if self.found:
            seed = self.request.seed_q
            rank = torch.stack(self.found).sub(seed).norm(dim=1) if seed is not None else (
                torch.tensor(self.errors) + self.rotation_scale * torch.tensor(self.angles))
            order = torch.argsort(rank).tolist()
        q = torch.stack([self.found[i] for i in order]) if self.found else torch.empty(0, dof, device=device)
        angles = torch.tensor([self.angles[i] for i in order]) if self.rotation is not None else None
        self.result = SolveResult(status, message, q, torch.tensor([self.errors[i] for i in order]),
                                  time.perf_counter() - self.start, self.time_to_first, self.stats, self.scene_version, angles)
        return self.result

    def conclude(self, options: SolveOptions, dof: int, device: torch.device) -> SolveResult:
        """The answer once the request has what it asked for or its time is up."""
        s, elapsed, version = self.stats, time.perf_counter() - self.start, self.scene_version
        if self.found:
            return self.finish(Status.SUCCESS, f"{len(self.found)} of {self.n} solutions in {elapsed:.3f} s (scene {version})", dof, device)
        if s["converged"] == 0:
            angle = f" and {options.orientation_tolerance:.3f} rad" if self.rotation is not None else ""
            return self.finish(Status.NOT_CONVERGED, f"no candidate converged to {options.position_tolerance * 1000:.1f} mm{angle} "
                               f"in {self.request.budget_s:.3f} s ({s['sampled']} sampled)", dof, device)
        return self.finish(Status.NO_COLLISION_FREE, f"all {s['checked']} checked of {s['converged']} converged candidates "
                           f"collide on the robot's meshes ({s['sampled']} sampled in {self.request.budget_s:.3f} s, scene {version})",
                           dof, device)


def check_request(robot_dof: int, request: SolveRequest) -> torch.Tensor | None:
    """The solver's own contract on a request (the ROS edge validates messages before this).

    Returns the request's target rotation (3, 3), None for a position-only request; a quaternion is
    normalised, one that cannot be (zero, NaN) raises InvalidInputError.
    """
    if request.target.shape != (3,) or not torch.isfinite(request.target).all():
        raise InvalidInputError(f"target must be 3 finite coordinates, got {request.target.tolist()}")
    if request.n_solutions < 1:
        raise InvalidInputError(f"n_solutions must be positive, got {request.n_solutions}")
    if not request.budget_s > 0 or not math.isfinite(request.budget_s):
        raise InvalidInputError(f"budget must be a positive number of seconds, got {request.budget_s}")
    if request.seed_q is not None and request.seed_q.shape != (robot_dof,):
        raise InvalidInputError(f"seed must have {robot_dof} joints, got shape {tuple(request.seed_q.shape)}")
    if request.orientation is None:
        return None
    return as_rotation_matrix(request.orientation, dtype=request.target.dtype, device=request.target.device)


class _Group:
    """The candidates being refined for requests that share a scene, collision awareness and task kind
    (position or pose): one tensor row per candidate, `slot` naming its request in `jobs`."""

    def __init__(self, scene: Scene, avoid: bool, pose: bool):
        self.scene, self.avoid, self.pose = scene, avoid, pose
        self.jobs: list[_Job] = []
        self.q: torch.Tensor | None = None  # (R, dof)
        self.target: torch.Tensor | None = None  # (R, 3)
        self.rotation: torch.Tensor | None = None  # (R, 3, 3), pose groups only
        self.slot: torch.Tensor | None = None  # (R,) index into `jobs`
        self.iterations: torch.Tensor | None = None  # (R,) steps with the contact descent taken
        self.polished: torch.Tensor | None = None  # (R,) task-only steps taken
        self.raw: torch.Tensor | None = None  # (R,) unscreened first draws (see SolveRequest.raw_check)

    @property
    def rows(self) -> int:
        return 0 if self.q is None else len(self.q)

    def live(self) -> list[int]:
        """Rows being refined per request, in `jobs` order."""
        if self.slot is None:
            return [0] * len(self.jobs)
        return torch.bincount(self.slot, minlength=len(self.jobs)).tolist()

    def add(self, job: _Job, q: torch.Tensor, raw: int) -> None:
        """Append candidates for `job` (the first `raw` of them unscreened draws)."""
        if job not in self.jobs:
            self.jobs.append(job)
        n, device = len(q), q.device
        slot = torch.full((n,), self.jobs.index(job), dtype=torch.long, device=device)
        zeros = torch.zeros(n, dtype=torch.long, device=device)
        raw_rows = torch.arange(n, device=device) < raw
        fields = [q, job.target.expand(n, 3), slot, zeros, zeros.clone(), raw_rows]
        if self.pose:
            fields.append(job.rotation.expand(n, 3, 3))
        names = ["q", "target", "slot", "iterations", "polished", "raw"] + (["rotation"] if self.pose else [])
        for name, value in zip(names, fields):
            current = getattr(self, name)
            setattr(self, name, value.clone() if current is None else torch.cat([current, value]))

    def keep(self, rows: torch.Tensor) -> None:
        """Keep the rows `rows` (bool) selects and the requests still open; renumber the slots."""
        if self.q is None:
            self.jobs = [job for job in self.jobs if job.result is None]
            return
        alive = [job.result is None for job in self.jobs]
        remap = torch.tensor([-1] * len(self.jobs), dtype=torch.long, device=rows.device)
        kept = [i for i, ok in enumerate(alive) if ok]
        if kept:
            remap[torch.tensor(kept, dtype=torch.long, device=rows.device)] = torch.arange(len(kept), device=rows.device)
        self.jobs = [self.jobs[i] for i in kept]
        new_slot = remap[self.slot]
        rows = rows & (new_slot >= 0)
        for name in ("q", "target", "iterations", "polished", "raw") + (("rotation",) if self.pose else ()):
            setattr(self, name, getattr(self, name)[rows])
        self.slot = new_slot[rows]


class BatchSolver:
    """Continuous batching at the granularity of one refinement iteration.

    Each `step()` is one iteration over every open request's candidates together: requests that
    need candidates get them (one sampling pass for all the targets a prior serves), every candidate
    takes one refinement step, and those that finished (converged and clear, or out of steps) get
    their exact check, split back per request. A step takes a few milliseconds, so a request that
    arrives while others are being solved starts refining within one, and one answered early leaves
    at once; no request's deadline cuts another's refinement short: each candidate stops its
    contact descent, and then its polish, by its own request's deadline. Each request reads the
    scene published when it joined.
    """

    def __init__(self, world: CollisionWorld, prior: AutoregressiveGMM, options: SolveOptions = SolveOptions(),
                 generator: torch.Generator | None = None, max_rows: int = 128, pose_prior: AutoregressiveGMM | None = None):
        options.validate()
        self.world, self.prior, self.options, self.generator = world, prior, options, generator
        self.pose_prior = pose_prior  # draws full-pose requests' candidates; None: the position prior does
        self.max_rows = max_rows  # screened candidates in refinement, over all requests: bounds a step's time
        self._jobs: list[tuple[_Job, Scene, Callable[[SolveResult], None] | None]] = []
        self._groups: dict[tuple[int, bool, bool], _Group] = {}
        self._step_s = 0.003  # running estimate of one step's wall time

    @property
    def active(self) -> int:
        return len(self._jobs)

    def admit(self, request: SolveRequest, on_done: Callable[[SolveResult], None] | None = None) -> _Job:
        """Start a request now (its budget counts from here); `on_done(result)` once it is answered."""
        robot = self.world.robot
        # The edge builds requests on the CPU; the solver works on the robot's device (cpu or cuda).
        request = replace(
            request, target=request.target.to(robot.device, robot.dtype),
            seed_q=request.seed_q.to(robot.device, robot.dtype) if request.seed_q is not None else None,
        )
        rotation = check_request(robot.dof, request)
        scene = self.world.scene
        job = _Job(request, rotation, self.prior, self.pose_prior, self.options, time.perf_counter(), scene.version)
        spec = robot.spec
        reach = (job.target - torch.tensor(spec.reach_center, dtype=robot.dtype, device=robot.device)).norm().item()
        inside = scene.obstacle_containing(tuple(job.target.tolist())) if request.avoid_collisions else None
        if reach > spec.reach_radius:
            job.finish(Status.UNREACHABLE, f"target is {reach:.3f} m from the shoulder; the arm reaches {spec.reach_radius:.3f} m",
                       robot.dof, robot.device)
        elif inside is not None:
            job.finish(Status.TARGET_IN_OBSTACLE, f"target lies inside obstacle {inside!r}", robot.dof, robot.device)
        self._jobs.append((job, scene, on_done))
        if job.result is not None:
            self._retire()
        else:
            key = (scene.version, request.avoid_collisions, rotation is not None)
            self._groups.setdefault(key, _Group(scene, request.avoid_collisions, rotation is not None)).jobs.append(job)
        return job

    def step(self) -> None:
        """One refinement iteration over every open request, then answer each that is done or out of time.

        A request whose deadline comes before another step could end is answered now, with what it
        has: never late (a step's length is a running estimate).
        """
        started = time.perf_counter()
        robot = self.world.robot
        for job, _, _ in self._jobs:
            if job.result is None and job.deadline - started < self._step_s:
                job.conclude(self.options, robot.dof, robot.device)
        self._retire()
        self._draw(started)
        for group in self._groups.values():
            if group.rows:
                self._iterate(group)
        self._step_s = 0.8 * self._step_s + 0.2 * (time.perf_counter() - started)
        self._retire()

    def abandon(self) -> None:
        """Drop every request unanswered (after a failure; the caller answers them)."""
        self._jobs = []
        self._groups = {}

    def _draw(self, now: float) -> None:
        """Candidates for the open requests that are running low: drawn, screened, added to their group."""
        open_jobs = sum(len(g.jobs) for g in self._groups.values())
        share = max(4, self.max_rows // max(1, open_jobs))
        needy: list[tuple[_Group, _Job]] = []
        for group in self._groups.values():
            for job, live in zip(group.jobs, group.live()):
                picks = min(job.top_k, share)
                time_left = job.deadline - now > CHECK_RESERVE_S + (MIN_POLISH + 1) * self._step_s
                if not (job.open and job.needs_answers and live <= picks // 4 and time_left):
                    continue
                if len(job.reserve):  # screened last time, not refined yet: no sampling pass needed
                    group.add(job, job.reserve[:picks], 0)
                    job.reserve = job.reserve[picks:]
                else:
                    needy.append((group, job))
        if not needy:
            return
        sizes = {id(j): min(j.batch, 2 * share) for _, j in needy}  # under load, sampling is the dearest stage
        drawn: dict[int, torch.Tensor] = {}
        by_prior: dict[int, list[_Job]] = {}
        for _, job in needy:
            if job.sampler is None:
                by_prior.setdefault(id(job.prior), []).append(job)
        for plain in by_prior.values():  # a prior batches over targets: one pass for every request it serves
            batch = max(sizes[id(j)] for j in plain)
            samples = plain[0].prior.sample(torch.stack([j.condition for j in plain]), batch, generator=self.generator)
            for job, q in zip(plain, samples):
                drawn[id(job)] = q[: sizes[id(job)]]
        for _, job in needy:
            if job.sampler is not None:
                n_backup = round(sizes[id(job)] * self.options.fallback_fraction)
                q = job.sampler.sample(sizes[id(job)] - n_backup, generator=self.generator)
                drawn[id(job)] = torch.cat([q, job.backup.sample(n_backup, generator=self.generator)]) if n_backup else q
        robot, scale = self.world.robot, self.options.refine.rotation_scale
        # Screen every request's draws by one forward pass: the tip pose (full-pose requests) or position.
        everything = torch.cat([drawn[id(job)] for _, job in needy])
        tips = robot.tip_pose(everything) if any(g.pose for g, _ in needy) else None
        positions = tips[:, :3, 3] if tips is not None else robot.tip_position(everything)
        offset = 0
        for group, job in needy:
            candidates = drawn[id(job)]
            span = slice(offset, offset + len(candidates))
            offset += len(candidates)
            job.stats["rounds"] += 1
            job.stats["sampled"] += len(candidates)
            error = (positions[span] - job.target).norm(dim=1)
            if group.pose:  # the pose distance refinement descends: metres plus rotation_scale x radians
                error = error + scale * rotation_error(job.rotation, tips[span, :3, :3]).norm(dim=1)
            # The closer half, best first: refined now and, once these run low, next (the reserve).
            picks = min(job.top_k, share, len(error))
            ranked = torch.topk(error, min(2 * picks, len(error)), largest=False).indices
            picked, job.reserve = ranked[:picks], candidates[ranked[picks:]]
            raw = 0
            if job.stats["rounds"] == 1 and job.request.raw_check:
                # How good is the model itself? Its first draws, unselected, go through refinement too
                # (at most half the request's share; their verdicts count as they finish).
                raw = min(job.request.raw_check, share // 2, len(candidates))
                first = torch.arange(raw, device=picked.device)
                picked = torch.cat([first, picked[~torch.isin(picked, first)]])
            group.add(job, candidates[picked], raw)

    def _iterate(self, group: _Group) -> None:
        """One refinement step for a group's candidates; exact checks for those that finished."""
        robot, options, refine_options = self.world.robot, self.options, self.options.refine_options()
        now = time.perf_counter()
        aware_scene = group.avoid and not group.scene.field.empty
        # Per request: past the time for the contact descent (the polish and the checks must fit), past all refinement.
        deadlines = torch.tensor([j.deadline for j in group.jobs], dtype=torch.float64)
        late = (now > deadlines - CHECK_RESERVE_S - MIN_POLISH * self._step_s).to(group.q.device)[group.slot]
        over = (now > deadlines - CHECK_RESERVE_S).to(group.q.device)[group.slot]
        if group.pose:
            task = pose_task(robot.spec.tip_link, group.target, group.rotation, refine_options)
        else:
            task = position_task(group.target, refine_options)
        aware = (group.iterations < refine_options.iterations) & ~late if aware_scene else None
        p = probe(robot, group.q, task, refine_options, group.scene.spheres if aware_scene else None,
                  group.scene.field if aware_scene else None, aware)
        descending = aware if aware is not None else torch.zeros_like(p.converged)
        # A candidate is done when converged (and clear, while it still descends the contact cost), or out of polish.
        finished = p.converged & ((p.contact <= 0) | ~descending)
        polish = refine_options.polish if aware_scene else refine_options.iterations + refine_options.polish
        spent = ~finished & ~descending & ((group.polished >= polish) | ((group.polished >= MIN_POLISH) & over))
        moving = ~(finished | spent)
        group.q = torch.where(moving.unsqueeze(1), p.stepped, group.q)
        group.iterations = group.iterations + (moving & descending)
        group.polished = group.polished + (moving & ~descending)
        done = finished | spent
        if done.any():
            error = p.residual[:, :3].norm(dim=1)
            angle = p.residual[:, 3:].norm(dim=1) / refine_options.rotation_scale if group.pose else torch.zeros_like(error)
            for index in torch.unique(group.slot[done]).tolist():
                rows = done & (group.slot == index)
                _check(group.jobs[index], group.q[rows], error[rows], angle[rows], finished[rows], p.contact[rows],
                       group.raw[rows], self.world, group.scene, options, group.avoid)
        group.keep(~done)

    def _retire(self) -> None:
        robot = self.world.robot
        keep = []
        for job, scene, on_done in self._jobs:
            if job.result is None and job.open:
                keep.append((job, scene, on_done))
                continue
            result = job.result or job.conclude(self.options, robot.dof, robot.device)
            if on_done is not None:
                on_done(result)
        self._jobs = keep
        for key in list(self._groups):
            group = self._groups[key]
            group.keep(torch.ones(group.rows, dtype=torch.bool, device=robot.device))
            if not group.jobs:
                del self._groups[key]


def solve_batch(
    requests: list[SolveRequest],
    world: CollisionWorld,
    prior: AutoregressiveGMM,
    options: SolveOptions = SolveOptions(),
    generator: torch.Generator | None = None,
    pose_prior: AutoregressiveGMM | None = None,
) -> list[SolveResult]:
    """Solve several requests together (a `BatchSolver` run to completion); results in request order."""
    solver = BatchSolver(world, prior, options, generator, pose_prior=pose_prior)
    jobs = [solver.admit(r) for r in requests]
    while solver.active:
        solver.step()
    return [job.result for job in jobs]


def _check(job: _Job, q: torch.Tensor, error: torch.Tensor, angle: torch.Tensor, converged: torch.Tensor, contact: torch.Tensor,
           raw: torch.Tensor, world: CollisionWorld, scene: Scene, options: SolveOptions, avoid: bool) -> None:
    """Exact checks for one request's finished candidates: its raw draws all (they measure the model),
    the others lazily, best-ranked first, in chunks, until it has its answers."""
    if raw.any():
        job.stats["raw_checked"] += int(raw.sum())
        picked = raw & converged
        if picked.any():
            valid = torch.from_numpy(world.verify(q[picked], include_world=avoid, scene=scene)).to(q.device)
            job.stats["raw_answers"] += int(valid.sum())
            job.stats["converged"] += int(picked.sum())
            job.stats["checked"] += int(picked.sum())
            for i in torch.nonzero(picked).flatten()[valid].tolist():
                if job.needs_answers:
                    job.add(q[i], float(error[i]), options.distinct_threshold, float(angle[i]))
        converged = converged & ~raw
    job.stats["converged"] += int(converged.sum())
    q, error, angle, contact = q[converged], error[converged], angle[converged], contact[converged]
    job.stats["clear"] += int((contact == 0).sum())
    if len(q) == 0:
        return
    seed = job.request.seed_q
    rank = (q - seed).norm(dim=1) if seed is not None else error + job.rotation_scale * angle
    # Candidates the sphere model sees clear go first: they are the likeliest to pass.
    order = torch.argsort(rank + (contact > 0).to(rank.dtype) * 1e3)
    position = 0
    while position < len(order) and job.open and job.needs_answers:
        chunk = order[position : position + job.wanted]
        position += len(chunk)
        job.stats["checked"] += len(chunk)
        valid = world.verify(q[chunk], include_world=avoid, scene=scene)
        for i in chunk[torch.from_numpy(valid).to(chunk.device)].tolist():
            job.add(q[i], float(error[i]), options.distinct_threshold, float(angle[i]))
            if len(job.found) >= job.n:
                break


def solve(
    target: torch.Tensor,
    world: CollisionWorld,
    model: AutoregressiveGMM | TargetConditioned,
    n_solutions: int = 1,
    budget_s: float = 0.1,
    seed_q: torch.Tensor | None = None,
    options: SolveOptions = SolveOptions(),
    generator: torch.Generator | None = None,
    fallback: AutoregressiveGMM | TargetConditioned | None = None,
    orientation: torch.Tensor | None = None,
    avoid_collisions: bool = True,
    raw_check: int = 0,
) -> SolveResult:
    """Up to `n_solutions` distinct, verified IK solutions for a tip position (with `orientation`, a
    quaternion x, y, z, w or a 3x3 matrix: for the full pose), within `budget_s` seconds.

    A batch of one (`solve_batch`). With a tuned posterior as `model`, pass the prior as `fallback`:
    a share of prior samples keeps the rest of the solution set in play. For a full pose, `model` is
    best the pose prior (a position prior samples at the target position only).
    """
    robot = world.robot
    target = robot.as_point(target)
    seed = robot.as_batch(seed_q)[0] if seed_q is not None else None
    if isinstance(model, AutoregressiveGMM):
        prior, posterior = model, None
    else:
        prior = fallback.prior if isinstance(fallback, TargetConditioned) else fallback
        posterior = model
        if prior is None:
            raise InvalidInputError("a posterior needs the prior as fallback")
    request = SolveRequest(target, n_solutions, budget_s, seed, posterior, avoid_collisions, raw_check, orientation)
    return solve_batch([request], world, prior, options, generator)[0]
