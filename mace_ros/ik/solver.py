"""The IK solve pipeline: candidates → screen → obstacle-aware refine → exact check → distinct, ranked answers.

Candidates come from a model (the prior, or a posterior MACE tuned for this target and scene) and,
first of all, the request's seed. The cheap stages run on tensors over the whole batch (FK screen,
refinement against the sphere model); only refined candidates pay for the exact check on the robot's
meshes, which decides. Many requests are solved together, one refinement iteration at a time
(`BatchSolver`).

The solver is anytime: verified answers are the state that survives, and every stage is sized to the
time left from its measured cost (`budget.StageCosts`). The first round always starts; near its
deadline a request's candidates that are within tolerance get their exact check in the time kept
for it, and it is answered with what it has. Work that cannot finish by its deadline is not started:
such a request is answered OVERLOADED at once, so that the others get the slices they need.

A request with an orientation is a full-pose request: its candidates come from the pose prior when
the solver has one (else the position prior at the target position), are screened by position error
plus `rotation_scale` x orientation error, refined on the 6-D task, and answer only within both
tolerances. Position-only requests take the position path.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from enum import Enum

import numpy as np
import torch

from mace_ros.errors import InvalidInputError
from mace_ros.ik.budget import StageCosts
from mace_ros.ik.refine import MIN_POLISH, RefineOptions, Task, advance, pose_task, position_task, probe
from mace_ros.prior.conditioned import TargetConditioned
from mace_ros.prior.model import AutoregressiveGMM
from mace_ros.world.collision import CollisionWorld, Scene
from mace_ros.world.rotation import as_rotation_matrix, rotation_error


CHECK_CHUNK = 8  # configurations per exact check call: the clock is read between chunks
STEP_MARGIN = 1.5  # a step may take this much longer than predicted before a request's final checks are late
OVERRUN_SHARE = 0.25  # of a request's time, at most, kept for a recent overrun of the stages (see `step`)
MIN_STEPS = 4  # refinement iterations a new round of candidates needs at the least to converge
MIN_ROWS = 4  # candidate rows a request's first round needs at the least
EVIDENCE_CHECKS = 16  # converged candidates that all collide: enough to answer "no collision-free solution", not "timed out"
DRAW_SHARE = 0.3  # of the time left, at most, for one sampling pass
PREFETCH_DRAWS = 1024  # draws one sampling pass may make in all, batch goals waiting for rows included (see `_draw`)
SPLIT_MARGIN = 3.0  # a pass drawn in one call must be predicted to fit this many times in its time (else it is split)


class Status(str, Enum):
    SUCCESS = "success"  # k >= 1 verified solutions (of the n asked)
    TIMED_OUT = "timed_out"  # none found before the deadline; the message says how far it got
    OVERLOADED = "overloaded"  # not started (or not given candidates): it could not have finished in time
    NO_COLLISION_FREE = "no_collision_free"  # a cause: at least EVIDENCE_CHECKS candidates reached the target, every one collided
    UNREACHABLE = "unreachable"
    TARGET_IN_OBSTACLE = "target_in_obstacle"


@dataclass(frozen=True)
class SolveOptions:
    batch_size: int = 256  # candidates drawn per round, at most
    refine_top_k: int = 64  # closest candidates refined per round
    position_tolerance: float = 1e-3  # metres
    orientation_tolerance: float = 0.01  # rad, for requests with an orientation
    refine: RefineOptions = RefineOptions()
    distinct_threshold: float = 0.1  # rad, joint-space L2 distance between returned solutions
    # Share of each batch drawn from the fallback model (the prior), if given; for a one-answer request,
    # from its second round on (see `BatchSolver._draw`).
    fallback_fraction: float = 0.25
    # Rows (draws: twice as many) of a one-answer request where no obstacle matters (none in the scene, or
    # collisions ignored): nearly every candidate that converges is valid there, and a quarter of the
    # draws and half the rows of `batch_size` and `refine_top_k` cost a free-space answer ~3 ms of a
    # core (8 closed-loop clients: 560 answers/s on two cores). Later rounds follow if these all fail.
    free_space_rows: int = 8
    # The prior's draws for a request of many full-pose answers come from it broadened by this temperature
    # (`AutoregressiveGMM.sample`): a full pose has few solutions (a 6-joint arm's branches; a 7-joint arm's
    # self-motion about each), and a sharp prior's draws refine onto the same ones. In process, sample_ik(16)
    # within 0.1 s at 2 against 1: UR5 answers +5-15 % (the same branches, more of their turns of its
    # +-2 pi joints; branches found the same), Panda table and shelf +1-6 % and sooner. Not for positions:
    # their answers form a continuum the prior covers, and broader draws only start farther from it.
    pose_answers_temperature: float = 2.0

    def validate(self) -> None:
        if self.batch_size < 1 or self.refine_top_k < 1 or self.free_space_rows < 1 or self.refine.iterations < 0:
            raise InvalidInputError("batch_size, refine_top_k and free_space_rows must be positive")
        if not self.pose_answers_temperature > 0:
            raise InvalidInputError("pose_answers_temperature must be positive")
        if not 0 <= self.fallback_fraction < 1:
            raise InvalidInputError("fallback_fraction must be in [0, 1)")
        if not self.position_tolerance > 0 or not self.orientation_tolerance > 0 or not self.distinct_threshold >= 0:
            raise InvalidInputError("position_tolerance and orientation_tolerance must be positive and distinct_threshold non-negative")

    def refine_options(self, position_tolerance: float | None = None, orientation_tolerance: float | None = None,
                       padding: float = 0.0) -> RefineOptions:
        """Refinement as the solver runs it, converging to these tolerances (default: the options') and
        keeping the spheres `padding` (the exact check's) farther from obstacles: with 2 cm of padding and
        the margin left out, side_box goals at 0.1 s were 12 of 30 solved, 23 with it."""
        return replace(self.refine, position_tolerance=position_tolerance or self.position_tolerance,
                       orientation_tolerance=orientation_tolerance or self.orientation_tolerance,
                       clearance=self.refine.clearance + padding)


@dataclass
class SolveStats:
    """What one request's search did: how far its candidates got, stage by stage."""

    rounds: int = 0
    sampled: int = 0
    converged: int = 0  # within tolerance after refinement
    clear: int = 0  # of those, out of contact on the sphere model
    checked: int = 0  # given the exact check
    verified: int = 0  # valid on the meshes and distinct: answers
    raw_checked: int = 0  # unscreened first draws followed through (SolveRequest.raw_check)
    raw_answers: int = 0  # of those, valid answers

    def summary(self) -> str:
        return (f"sampled {self.sampled}, raw answers {self.raw_answers}/{self.raw_checked}, converged {self.converged}, "
                f"checked {self.checked}, verified {self.verified}")


@dataclass
class SolveResult:
    status: Status
    message: str
    solutions: torch.Tensor  # (k, dof), ranked
    errors: torch.Tensor  # (k,) metres
    elapsed_s: float = 0.0
    time_to_first_s: float = math.nan
    stats: SolveStats = field(default_factory=SolveStats)
    scene_version: int = -1  # the scene every solution was verified in
    orientation_errors: torch.Tensor | None = None  # (k,) rad; None for a position-only request
    requested: int = 1  # solutions asked for
    stopped: str = ""  # why the search ended: "enough", "deadline", "overloaded" or the failure's cause
    served_by: str = "prior"  # what drew the candidates: "prior", "tuned posterior" or a scene model's label

    @property
    def ok(self) -> bool:
        return self.status is Status.SUCCESS


@dataclass(frozen=True)
class SceneModel:
    """A prior fine-tuned for one scene version (`mace/scene_tuner.py`): it serves requests of that
    version only, position or full-pose ones as it was tuned."""

    model: AutoregressiveGMM
    scene_version: int
    full_pose: bool
    label: str  # what answers say served them


@dataclass(frozen=True)
class SolveRequest:
    """One IK request as the solver takes it, made and validated at the edge; the solver asserts its contract."""

    target: torch.Tensor  # (3,) base frame
    deadline: float  # time.monotonic() by which the answer leaves the solver
    n_solutions: int = 1
    seed_q: torch.Tensor | None = None  # (dof,): refined as the first candidate; answers ranked by distance to it
    model: TargetConditioned | None = None  # a posterior tuned for this target; None: the prior alone
    avoid_collisions: bool = True
    raw_check: int = 0  # first draws followed through refinement unscreened: how many become valid answers (of those done in time)
    rotation: torch.Tensor | None = None  # (3, 3) target orientation: a full-pose request
    position_tolerance: float | None = None  # m; None: the solver's options
    orientation_tolerance: float | None = None  # rad; None: the solver's options
    rows: int | None = None  # candidate rows refined at once, drawing twice that: many goals of one batch share the rows; None: the rule below
    scene_model: bool = True  # drawn from the scene model of its scene version, when there is one


class _Job:
    """The solver's working state for one request of a batch."""

    def __init__(self, request: SolveRequest, prior: AutoregressiveGMM, pose_prior: AutoregressiveGMM | None,
                 options: SolveOptions, start: float, scene_version: int, scene_model: "SceneModel | None" = None):
        self.request = request
        self.target = request.target
        self.rotation = request.rotation  # (3, 3) for a full-pose request
        self.start = start
        self.deadline = request.deadline
        self.scene_version = scene_version
        self.n = request.n_solutions
        self.position_tolerance = request.position_tolerance or options.position_tolerance
        self.orientation_tolerance = request.orientation_tolerance or options.orientation_tolerance
        self.rotation_scale = options.refine.rotation_scale  # m per rad, to rank full-pose answers
        self.sampler = request.model
        # The model that draws this request's candidates (unless its posterior does), its condition vector,
        # and the prior that draws `fallback_fraction` of them when a posterior or a scene model draws the rest.
        self.prior = pose_prior if self.rotation is not None and pose_prior is not None else prior
        self.fallback: AutoregressiveGMM | None = None
        self.served_by = "prior"
        if request.model is not None:
            self.fallback, self.served_by = self.prior, "tuned posterior"
        elif scene_model is not None:
            self.prior, self.fallback, self.served_by = scene_model.model, self.prior, scene_model.label
        self.condition = self.prior.condition(self.target, self.rotation)[0]
        # One answer wanted: a quarter of the draws and half the rows, so the first round (and the first
        # answer) comes sooner; in-process, 30 goals a scene: as many solved, medians 1-4 ms lower than half the draws.
        self.batch, self.top_k = (options.batch_size, options.refine_top_k) if self.n > 1 else (
            max(1, options.batch_size // 4), max(1, options.refine_top_k // 2))
        if request.rows is not None:
            self.batch, self.top_k = 2 * request.rows, request.rows
        self.found: list[torch.Tensor] = []
        self.errors: list[float] = []
        self.angles: list[float] = []
        self.time_to_first = math.nan
        self.rows_at = math.nan  # when it first got candidate rows
        self.solve_s = math.nan  # from then to its first verified answer
        self.stats = SolveStats()
        self.reserve = torch.empty(0, self.prior.dof)  # screened draws waiting for refinement (see BatchSolver._draw)
        self.seed_pending = False  # the seed's row is being refined: the answer waits for it (it ranks first)
        self.result: SolveResult | None = None

    @property
    def needs_answers(self) -> bool:
        return len(self.found) < self.n

    def still_working(self, now: float | None = None) -> bool:
        """Not answered, something left to find (or its seed's row pending), and before its deadline
        (`now`, default: the clock read here)."""
        return (self.result is None and (self.needs_answers or self.seed_pending)
                and (time.monotonic() if now is None else now) < self.deadline)

    def running_low(self, live: int) -> bool:
        """Wants more answers and has few candidate rows left (`live`): it gets new ones in the next pass."""
        return self.needs_answers and live <= self.top_k // 4

    @property
    def checks_wanted(self) -> int:
        """Exact checks a round wants: twice the answers still missing, at least 4."""
        return max(4, 2 * (self.n - len(self.found)))

    def add(self, q: torch.Tensor, error: float, distinct: float, angle: float) -> None:
        if self.found and torch.stack(self.found).sub(q).norm(dim=1).min() <= distinct:
            return
        self.stats.verified += 1
        self.found.append(q)
        self.errors.append(error)
        self.angles.append(angle)
        if len(self.found) == 1:
            now = time.monotonic()
            self.time_to_first = now - self.start
            self.solve_s = now - self.rows_at

    def answer(self, status: Status, message: str, stopped: str, dof: int, device: torch.device) -> SolveResult:
        """Rank what was found (nearest the seed first, else by error) and make the request's result."""
        order: list[int] = list(range(len(self.found)))
        if len(self.found) > 1:
            seed = self.request.seed_q
            rank = torch.stack(self.found).sub(seed).norm(dim=1) if seed is not None else (
                torch.tensor(self.errors) + self.rotation_scale * torch.tensor(self.angles))
            order = torch.argsort(rank).tolist()
            order = order[: self.n]  # the seed's answer may have come on top of the n others
        q = torch.stack([self.found[i] for i in order]) if self.found else torch.empty(0, dof, device=device)
        angles = torch.tensor([self.angles[i] for i in order]) if self.rotation is not None else None
        self.result = SolveResult(status, message, q, torch.tensor([self.errors[i] for i in order]),
                                  time.monotonic() - self.start, self.time_to_first, self.stats, self.scene_version, angles,
                                  self.n, stopped, self.served_by)
        return self.result

    def final_answer(self, dof: int, device: torch.device) -> SolveResult:
        """The answer once the request has what it asked for or its time is up."""
        s, elapsed, version = self.stats, time.monotonic() - self.start, self.scene_version
        stopped = "deadline" if self.needs_answers else "enough"
        if self.found:
            return self.answer(Status.SUCCESS, f"{min(len(self.found), self.n)} of {self.n} solutions in {elapsed:.4f} s "
                               f"(stopped: {stopped}; scene {version})", stopped, dof, device)
        if s.converged == 0:
            angle = f" and {self.orientation_tolerance:.3f} rad" if self.rotation is not None else ""
            why = f"no candidate converged to {self.position_tolerance * 1000:.1f} mm{angle}"
        else:
            why = f"all {s.checked} checked of {s.converged} converged candidates collide on the robot's meshes"
            if s.checked >= EVIDENCE_CHECKS:
                return self.answer(Status.NO_COLLISION_FREE, f"0 of {self.n} solutions in {elapsed:.4f} s: {why} ({s.sampled} "
                                   f"sampled; scene {version})", "collisions", dof, device)
        return self.answer(Status.TIMED_OUT, f"0 of {self.n} solutions in {elapsed:.4f} s: {why} ({s.sampled} sampled; "
                           f"stopped: deadline; scene {version})", "deadline", dof, device)


def check_request(robot_dof: int, n_solutions: int, budget_s: float, seed_q: torch.Tensor | None) -> None:
    """The library edge's checks (`solve`, after `RobotModel.as_point` checked the target), for callers
    that do not come through the ROS edge."""
    if n_solutions < 1:
        raise InvalidInputError(f"n_solutions must be positive, got {n_solutions}")
    if not budget_s > 0 or not math.isfinite(budget_s):
        raise InvalidInputError(f"budget must be a positive number of seconds, got {budget_s}")
    if seed_q is not None and seed_q.shape != (robot_dof,):
        raise InvalidInputError(f"seed must have {robot_dof} joints, got shape {tuple(seed_q.shape)}")


class _Group:
    """The candidates being refined for requests that share a scene, collision awareness, task kind
    (position or pose) and tolerances: one tensor row per candidate, `slot` naming its request in `jobs`."""

    def __init__(self, scene: Scene, avoid: bool, pose: bool, options: RefineOptions, tip_link: str):
        self.scene, self.avoid, self.pose, self.options, self.tip_link = scene, avoid, pose, options, tip_link
        self.jobs: list[_Job] = []
        self.q: torch.Tensor | None = None  # (R, dof)
        self.target: torch.Tensor | None = None  # (R, 3)
        self.rotation: torch.Tensor | None = None  # (R, 3, 3), pose groups only
        self.slot: torch.Tensor | None = None  # (R,) index into `jobs`
        self.iterations: torch.Tensor | None = None  # (R,) steps with the contact descent taken
        self.polished: torch.Tensor | None = None  # (R,) task-only steps taken
        self.raw: torch.Tensor | None = None  # (R,) unscreened first draws (see SolveRequest.raw_check)
        self.seed: torch.Tensor | None = None  # (R,) the request's seed

    @property
    def rows(self) -> int:
        return 0 if self.q is None else len(self.q)

    @property
    def aware(self) -> bool:
        """Refinement descends the contact cost: collisions matter and there are obstacles."""
        return self.avoid and not self.scene.field.empty

    def rows_per_job(self) -> list[int]:
        """Rows being refined per request, in `jobs` order."""
        if self.slot is None:
            return [0] * len(self.jobs)
        return torch.bincount(self.slot, minlength=len(self.jobs)).tolist()

    def task(self, rows: torch.Tensor | slice = slice(None)) -> Task:
        if self.pose:
            return pose_task(self.tip_link, self.target[rows], self.rotation[rows], self.options)
        return position_task(self.target[rows], self.options)

    def add(self, entries: Sequence[tuple[_Job, torch.Tensor, int, int]]) -> None:
        """Append candidates, (request, q, raw, seed_row) each: the first `raw` of q unscreened draws, row
        `seed_row` its seed (-1: none). All in one concatenation: one per request cost a 1,000-goal batch
        ~25 µs a goal."""
        if not entries:
            return
        index_of = {id(job): i for i, job in enumerate(self.jobs)}
        for job, _, _, _ in entries:
            if id(job) not in index_of:
                index_of[id(job)] = len(self.jobs)
                self.jobs.append(job)
        q = torch.cat([rows for _, rows, _, _ in entries])
        device = q.device
        counts = torch.tensor([len(rows) for _, rows, _, _ in entries], device=device)

        def per_row(values: list[int]) -> torch.Tensor:
            return torch.tensor(values, dtype=torch.long, device=device).repeat_interleave(counts)

        starts = torch.cumsum(counts, 0) - counts
        index = torch.arange(len(q), device=device) - starts.repeat_interleave(counts)
        zeros = torch.zeros(len(q), dtype=torch.long, device=device)
        fields = {"q": q, "target": torch.stack([job.target for job, _, _, _ in entries]).repeat_interleave(counts, dim=0),
                  "slot": per_row([index_of[id(job)] for job, _, _, _ in entries]), "iterations": zeros, "polished": zeros.clone(),
                  "raw": index < per_row([raw for _, _, raw, _ in entries]),
                  "seed": index == per_row([seed_row for _, _, _, seed_row in entries])}
        if self.pose:
            fields["rotation"] = torch.stack([job.rotation for job, _, _, _ in entries]).repeat_interleave(counts, dim=0)
        for name, value in fields.items():
            current = getattr(self, name)
            setattr(self, name, value if current is None else torch.cat([current, value]))

    def keep(self, rows: torch.Tensor) -> None:
        """Keep the rows `rows` (bool) selects and the requests still open; renumber the slots."""
        if self.q is None:
            self.jobs = [job for job in self.jobs if job.result is None]
            return
        alive = [job.result is None for job in self.jobs]
        if all(alive):  # the common case: only rows go, the slots stay
            if not bool(rows.all()):
                for name in ("q", "target", "iterations", "polished", "raw", "seed", "slot") + (("rotation",) if self.pose else ()):
                    setattr(self, name, getattr(self, name)[rows])
            return
        remap = torch.tensor([-1] * len(self.jobs), dtype=torch.long, device=rows.device)
        kept = [i for i, ok in enumerate(alive) if ok]
        if kept:
            remap[torch.tensor(kept, dtype=torch.long, device=rows.device)] = torch.arange(len(kept), device=rows.device)
        self.jobs = [self.jobs[i] for i in kept]
        new_slot = remap[self.slot]
        rows = rows & (new_slot >= 0)
        for name in ("q", "target", "iterations", "polished", "raw", "seed") + (("rotation",) if self.pose else ()):
            setattr(self, name, getattr(self, name)[rows])
        self.slot = new_slot[rows]


@dataclass
class _Checks:
    """One request's refined candidates waiting for their exact check, in the order they are checked."""

    job: _Job
    q: torch.Tensor  # in the order they are checked, the likeliest to pass first
    error: torch.Tensor  # m
    angle: torch.Tensor  # rad (zeros for a position request)
    clear: int  # the first `clear` of q are clear on the sphere model
    position: int = 0

    def next_chunk(self) -> torch.Tensor | None:
        """The next candidates to check, or None: none left, enough answers, or out of time (by the clock;
        a request that has nothing yet checks one chunk even at its deadline, a few ms of its reply
        reserve: an answer found is worth more than a TIMED_OUT on time). Those clear go in chunks of
        the answers still missing (they nearly all pass: chunks of four for one answer checked 2.2
        configurations per goal of a 1,000-goal full-pose batch), the others in larger chunks."""
        job, start = self.job, self.position
        if start >= len(self.q) or not job.needs_answers or not (job.still_working() or (not job.found and start == 0)):
            return None
        end = min(start + job.n - len(job.found), self.clear) if start < self.clear else start + min(job.checks_wanted, CHECK_CHUNK)
        chunk = torch.arange(start, min(end, len(self.q)), device=self.q.device)
        self.position = start + len(chunk)
        job.stats.checked += len(chunk)
        return chunk


class BatchSolver:
    """Continuous batching at the granularity of one refinement iteration, anytime and deadline-aware.

    Each `step()` is one iteration over every open request's candidates together: requests that
    need candidates get them (one sampling pass for all the targets a prior serves), every candidate
    takes one refinement step, and those that finished (converged and clear, or out of steps) get
    their exact check, split back per request. Rows go to requests in deadline order, each a full
    slice (`refine_top_k`), up to `max_rows`; a request that could not finish even if it started now
    is answered OVERLOADED at admission, one waiting for rows as soon as its time left no longer holds
    a solve. A request whose deadline is nearer than the next
    step and its final checks is finished now: its candidates within tolerance are checked exactly,
    in small chunks that read the clock, and it is answered with what it has. Each request reads the
    scene published when it joined.
    """

    def __init__(self, world: CollisionWorld, prior: AutoregressiveGMM, options: SolveOptions = SolveOptions(),
                 generator: torch.Generator | None = None, max_rows: int = 512, pose_prior: AutoregressiveGMM | None = None,
                 costs: StageCosts | None = None, answered: Callable[[], None] | None = None):
        """`answered()` is called after each round of answers (each request's `on_done` first): a
        caller that sends answers elsewhere sends that round's together."""
        options.validate()
        self.world, self.prior, self.options, self.generator = world, prior, options, generator
        self.pose_prior = pose_prior  # draws full-pose requests' candidates; None: the position prior does
        # Candidates in refinement, over all requests: bounds a step's time. A compiled iteration costs
        # ~1 us a row, so a step's fixed cost is the solver's own bookkeeping: 1,000 full-pose goals in
        # process took 0.59 s at 128 rows (163 steps), 0.48 s at 256 and 0.40 s at 512.
        self.max_rows = max_rows
        self.costs = costs or StageCosts.defaults()  # what each stage, and a request's solve, takes here: measured as it runs
        self._answered = answered
        self._jobs: list[tuple[_Job, Callable[[SolveResult], None] | None]] = []
        self._groups: dict[tuple, _Group] = {}
        self.scene_models: dict[bool, SceneModel] = {}  # by full_pose

    def set_scene_model(self, scene_model: SceneModel) -> None:
        """Serve the requests of its scene version (and kind) from it, from the next admitted on."""
        self.scene_models[scene_model.full_pose] = scene_model

    @property
    def active(self) -> int:
        return len(self._jobs)

    def admit(self, request: SolveRequest, on_done: Callable[[SolveResult], None] | None = None) -> _Job:
        """Start a request now; `on_done(result)` once it is answered (at once when it is shed)."""
        robot = self.world.robot
        assert request.target.shape == (3,) and request.n_solutions >= 1, request
        assert request.rotation is None or request.rotation.shape == (3, 3), request.rotation
        # The edge builds requests on the CPU; the solver works on the robot's device (cpu or cuda).
        to = dict(device=robot.device, dtype=robot.dtype)
        if any(t is not None and (t.device != robot.device or t.dtype != robot.dtype) for t in (request.target, request.seed_q, request.rotation)):
            request = replace(request, target=request.target.to(**to),
                              seed_q=request.seed_q.to(**to) if request.seed_q is not None else None,
                              rotation=request.rotation.to(**to) if request.rotation is not None else None)
        scene, now = self.world.scene, time.monotonic()
        scene_model = self.scene_models.get(request.rotation is not None)
        if scene_model is not None and (scene_model.scene_version != scene.version or not request.avoid_collisions
                                        or not request.scene_model):
            scene_model = None  # made for another scene (or a request that ignores the scene, or asks for the prior)
        job = _Job(request, self.prior, self.pose_prior, self.options, now, scene.version, scene_model)
        unreachable = robot.beyond_reach(job.target)
        inside = scene.obstacle_containing(tuple(job.target.tolist())) if request.avoid_collisions else None
        if unreachable:
            job.answer(Status.UNREACHABLE, unreachable, "unreachable", robot.dof, robot.device)
        elif inside is not None:
            job.answer(Status.TARGET_IN_OBSTACLE, f"target lies inside obstacle {inside!r}", "target in obstacle", robot.dof, robot.device)
        else:
            alone = not any(j.result is None and j.needs_answers for j, _ in self._jobs)  # alone, a request always starts
            late = "" if alone else self._too_late(job, now)
            if late:
                job.answer(Status.OVERLOADED, f"overloaded: {self.active} requests in the solver; {late}", "overloaded", robot.dof, robot.device)
        self._jobs.append((job, on_done))
        if job.result is not None:
            self._retire()
        else:
            pose = job.rotation is not None
            key = (scene.version, request.avoid_collisions, pose, job.position_tolerance, job.orientation_tolerance)
            if key not in self._groups:
                refine_options = self.options.refine_options(job.position_tolerance, job.orientation_tolerance, self.world.padding)
                self._groups[key] = _Group(scene, request.avoid_collisions, pose, refine_options, robot.spec.tip_link)
            group = self._groups[key]
            group.jobs.append(job)
            if job.n == 1 and request.rows is None and not group.aware:
                job.batch, job.top_k = 2 * self.options.free_space_rows, self.options.free_space_rows
        return job

    def admit_many(self, requests: Sequence[tuple[SolveRequest, Callable[[SolveResult], None] | None]]) -> list[_Job]:
        """`admit` each (request, on_done), in order."""
        return [self.admit(request, on_done) for request, on_done in requests]

    def step(self) -> None:
        """One refinement iteration over every open request; answer each that is done or out of time."""
        now = time.monotonic()
        open_jobs = sorted(((job, live) for group in self._groups.values() for job, live in zip(group.jobs, group.rows_per_job())
                            if job.result is None), key=lambda entry: entry[0].deadline)
        next_step = STEP_MARGIN * self._next_step_s(open_jobs, now)
        # On a core shared with other work a stage overruns its measured cost by the time this thread
        # was not running: the largest recent overrun is kept too (`StageCosts.overrun_s`), up to a
        # share of each request's time, so that a short request still gets to search.
        overrun = self.costs.overrun_s
        # Requests finalised in one step are finalised one after another: each one's time left must hold
        # the next step and the final reserves of all those due before it, not its own alone.
        # A request that has no rows yet has nothing to finalise: it is shed in `_draw` when even a quick
        # solve no longer fits (or here once its deadline passed), not by the cost of a step it is not in:
        # under load that step holds other requests' sampling pass, and it shed new requests on arrival
        # (8 closed-loop clients: most requests shed 1 ms after they reached the solver).
        # Over every open request at once (a 1,000-goal batch keeps ~128 in a solver, and this ran each step).
        deadline = np.array([job.deadline for job, _ in open_jobs])
        started = np.array([bool(job.stats.rounds) for job, _ in open_jobs], dtype=bool)
        reserves = np.cumsum(np.where(started, self._final_reserves(open_jobs), 0.0))
        guard = np.minimum(overrun, OVERRUN_SHARE * (deadline - np.array([job.start for job, _ in open_jobs])))
        due = np.where(started, deadline - now <= next_step + guard + reserves, deadline <= now)
        for i in np.flatnonzero(due).tolist():
            self._finalise(open_jobs[i][0])
        self._retire()
        self._draw(time.monotonic())
        self._retire()
        for group in self._groups.values():
            if group.rows:
                self._iterate(group)
        self._retire()

    def cancel(self, job: _Job) -> None:
        """Stop solving `job` (another solver answered it): it is answered now, with what it found."""
        if job.result is None:
            robot = self.world.robot
            job.answer(Status.TIMED_OUT, "cancelled: answered by another solver", "cancelled", robot.dof, robot.device)
            self._retire()

    def abandon(self) -> None:
        """Drop every request unanswered (after a failure; the caller answers them)."""
        self._jobs = []
        self._groups = {}

    # ---- how the time is spent -----------------------------------------------------------------
    def _next_step_s(self, open_jobs: list[tuple[_Job, int]], now: float) -> float:
        """What the coming step costs: the sampling pass for the requests running low on rows (cut as
        `_draw` cuts it) and one iteration over every row then."""
        rows = sum(live for _, live in open_jobs)
        room = max(0, self.max_rows - rows)
        needy = [job for job, live in open_jobs if job.running_low(live) and not len(job.reserve)]
        draws = min(sum(job.top_k for job in needy), room)
        if not draws:
            return self.costs.iterate(rows)
        # The pass is cut to its share of the soonest deadline (`_draw`), never below MIN_ROWS a request.
        floor = self.costs.sample(min(room, MIN_ROWS * len(needy)))
        sample = max(floor, min(self.costs.sample(draws), DRAW_SHARE * self._soonest(now)))
        return sample + self.costs.iterate(rows + draws)

    def _soonest(self, now: float) -> float:
        """The time left to the earliest deadline among the open requests."""
        return min((job.deadline for job, _ in self._jobs if job.result is None), default=now) - now

    def _final_reserve(self, job: _Job, rows: int) -> float:
        """The time kept at the end of a request for its last probe and exact checks (scalar: it runs per
        request in the admission and pick loops, where `_final_reserves`' arrays cost 9 against 1.5 µs)."""
        return self.costs.final_reserve(max(rows, 1), min(job.checks_wanted, CHECK_CHUNK))

    def _final_reserves(self, jobs: Sequence[tuple[_Job, int]]) -> np.ndarray:
        """`_final_reserve` of many (request, rows) at once."""
        rows = np.maximum(np.array([rows for _, rows in jobs], dtype=float), 1.0)
        checks = np.minimum(np.array([job.checks_wanted for job, _ in jobs], dtype=float), CHECK_CHUNK)
        return self.costs.final_reserve(rows, checks)

    def _round_time(self, job: _Job, rows: int) -> float:
        """The least time a new round of `job`'s candidates needs: a sampling pass and MIN_STEPS steps."""
        return self.costs.sample(job.top_k) + MIN_STEPS * self.costs.iterate(rows)

    def _too_late(self, job: _Job, now: float, known: dict[tuple[int, int], float] | None = None) -> str:
        """Why a solve started now could not answer `job` by its deadline ("" if it could): the time left
        against a quick solve and the final checks.

        Only that is certain. A request that could finish but must wait for rows waits, in deadline
        order, and is shed once this says so: shedding on a forecast of the queue answered requests that
        would have been served, and closed-loop clients sent them again at once (8 clients: 31 verified
        answers/s shedding on the forecast, 59/s holding them). `known`: the time needed by (rows,
        checks), for a caller that asks for many requests at once.
        """
        key = (job.top_k, job.checks_wanted)
        needed = None if known is None else known.get(key)
        if needed is None:
            needed = self.costs.solve.needed_s + self._final_reserve(job, job.top_k)
            if known is not None:
                known[key] = needed
        left = job.deadline - now
        return "" if left >= needed else f"a solve takes about {needed * 1000:.0f} ms of the {left * 1000:.0f} ms left"

    # ---- the stages ----------------------------------------------------------------------------
    def _draw(self, now: float) -> None:
        """Candidates for the open requests that are running low, earliest deadline first, while rows are
        free: drawn (as many as the time allows), screened, added to their group."""
        in_use = sum(g.rows for g in self._groups.values())
        room = self.max_rows - in_use
        waiting = sorted(((job, group, live) for group in self._groups.values() for job, live in zip(group.jobs, group.rows_per_job())),
                         key=lambda entry: entry[0].deadline)
        needy: list[tuple[_Group, _Job, int]] = []  # (group, job, rows to refine)
        robot = self.world.robot
        unanswered = sum(1 for other, _ in self._jobs if other.result is None and other.needs_answers)
        needed: dict[tuple[int, int], float] = {}
        refilled: dict[int, list[tuple[_Job, torch.Tensor, int, int]]] = {}  # by group: rows from requests' reserves
        for job, group, live in waiting:
            if not (job.still_working(now) and job.running_low(live)):
                continue
            picks = min(job.top_k, room)
            if not job.stats.rounds:  # the first round starts when there are rows for it and time to use them (alone: always)
                late = "" if unanswered <= 1 else self._too_late(job, now, needed)  # alone, a request always starts
                if picks < min(job.top_k, MIN_ROWS) or late:
                    if late:
                        job.answer(Status.OVERLOADED, f"overloaded: waited {(now - job.start) * 1000:.0f} ms for candidate rows "
                                   f"({self.active} requests in the solver); {late}", "overloaded", robot.dof, robot.device)
                        unanswered -= 1
                    continue
            elif picks < 1 or job.deadline - now - self._final_reserve(job, picks) < self._round_time(job, in_use + picks):
                if live == 0 and not len(job.reserve):  # nothing left to refine and no time for more: answer now
                    job.final_answer(robot.dof, robot.device)
                    unanswered -= 1
                continue
            room -= picks
            in_use += picks
            if not job.stats.rounds:
                job.rows_at = now
            if len(job.reserve):  # screened last time, not refined yet: no sampling pass needed
                picks = min(picks, len(job.reserve))
                refilled.setdefault(id(group), []).append((job, job.reserve[:picks], 0, -1))
                job.reserve = job.reserve[picks:]
                job.stats.rounds = max(job.stats.rounds, 1)  # a goal drawn ahead starts its first round here
            else:
                needy.append((group, job, picks))
        self._retire()  # those shed or answered above leave now, not after the pass drawn for the others
        for group in self._groups.values():
            group.add(refilled.get(id(group), []))
        if not needy:
            return
        ahead = self._ahead(waiting, needy)
        # One sampling pass draws for every needy request, and every open request waits for it: the pass
        # is what must fit, a share of the soonest deadline's time left among all of them. The pass draws
        # as many for each target as for the largest, so the draws are split evenly (a request with a
        # larger batch got no more, only the pass longer). The first round always starts, with the draws
        # the time allows (MIN_ROWS at the least): under load many small rounds, not a few large ones
        # that left the requests already refining two iterations each (8 clients on 2 busy cores).
        soonest = self._soonest(now)
        floors = {id(j): min(picks, MIN_ROWS) for _, j, picks in needy}
        total = self.costs.draw_size(DRAW_SHARE * soonest, sum(floors.values()), sum(j.batch for _, j, _ in needy))
        even = total // len(needy)
        sizes = {id(j): max(floors[id(j)], min(j.batch, even)) for _, j, _ in needy}
        needy = [(group, j, min(picks, sizes[id(j)])) for group, j, picks in needy]
        # Batch goals still waiting for rows draw in this pass too, where its time holds them: a pass
        # costs ~1.7 ms before its first row and ~10 µs a row after (the pose prior, 1 thread), and a
        # 1,000-goal batch otherwise drew for a few goals at a time, as rows came free.
        spare = min(PREFETCH_DRAWS, self.costs.draw_size(DRAW_SHARE * soonest, 0, PREFETCH_DRAWS)) - sum(sizes.values())
        for group, job in ahead:
            if job.batch > spare:
                break
            sizes[id(job)], spare = job.batch, spare - job.batch
            needy.append((group, job, 0))
        drawn: dict[int, torch.Tensor] = {}
        # (model, temperature) -> (model, [(request, draws)])
        by_model: dict[tuple[int, float], tuple[AutoregressiveGMM, list[tuple[_Job, int]]]] = {}
        shares: dict[int, list[tuple[int, float]]] = {}  # per request: the (model, temperature) keys it draws from, in order
        own: dict[int, torch.Tensor] = {}  # a tuned posterior's draws: it serves one target, so it samples alone
        started, sampled = time.monotonic(), 0
        for _, job, _ in needy:
            size = sizes[id(job)]
            # The prior's share comes from the second round on where one answer is wanted: a model's pass
            # costs ~1 ms before its first row, and a second model's pass in every first round made a
            # scene model's answers 2 ms slower than the prior's (shelf, in process, with the prior's copy).
            first_of_one = job.n == 1 and not job.stats.rounds
            n_fallback = round(size * self.options.fallback_fraction) if job.fallback is not None and not first_of_one else 0
            if job.sampler is not None:
                own[id(job)] = job.sampler.sample(size - n_fallback, generator=self.generator)
                sampled += size - n_fallback
            split = [(m, n) for m, n in ((None if job.sampler is not None else job.prior, size - n_fallback), (job.fallback, n_fallback))
                     if m is not None and n > 0]
            keys = [(id(m), self._temperature(job, m)) for m, _ in split]
            shares[id(job)] = keys
            for (model, n), key in zip(split, keys):
                by_model.setdefault(key, (model, []))[1].append((job, n))
        parts: dict[tuple[int, int], torch.Tensor] = {}
        picks_of = {id(j): picks for _, j, picks in needy}
        until = started + DRAW_SHARE * soonest
        for key, (model, wants) in by_model.items():  # a model batches over targets: one pass for every request it serves
            least = max(max(min(n, picks_of[id(job)]) for job, n in wants), 1)
            samples = self._sample_until(model, torch.stack([job.condition for job, _ in wants]),
                                         max(n for _, n in wants), least, until, temperature=key[1])
            sampled += samples.shape[0] * samples.shape[1]
            for (job, n), q in zip(wants, samples):
                parts[(id(job), key)] = q[:n]
        for job_id, keys in shares.items():
            drawn[job_id] = torch.cat(([own[job_id]] if job_id in own else []) + [parts[(job_id, key)] for key in keys])
        scale = self.options.refine.rotation_scale
        # Screen every request's draws by one forward pass: the tip pose (full-pose requests) or position.
        everything = torch.cat([drawn[id(job)] for _, job, _ in needy])
        tips = robot.tip_pose(everything) if any(g.pose for g, _, _ in needy) else None
        positions = tips[:, :3, 3] if tips is not None else robot.tip_position(everything)
        # Each draw's distance to its request's goal, for every request at once (per request, the small
        # rotation ops cost a tenth of a 1,000-goal batch): metres, plus rotation_scale x radians for a full pose.
        counts = torch.tensor([len(drawn[id(job)]) for _, job, _ in needy], device=everything.device)
        distances = (positions - torch.stack([job.target for _, job, _ in needy]).repeat_interleave(counts, dim=0)).norm(dim=1)
        if tips is not None:
            is_pose = torch.tensor([group.pose for group, _, _ in needy], device=everything.device)
            pose_rows = is_pose.repeat_interleave(counts)
            goals = torch.stack([job.rotation for group, job, _ in needy if group.pose]).repeat_interleave(counts[is_pose], dim=0)
            distances[pose_rows] += scale * rotation_error(goals, tips[pose_rows, :3, :3]).norm(dim=1)
        self.costs.sample.observe(sampled, time.monotonic() - started)
        offset = 0
        added: dict[int, list[tuple[_Job, torch.Tensor, int, int]]] = {}  # by group
        for group, job, picks in needy:
            candidates = drawn[id(job)]
            span = slice(offset, offset + len(candidates))
            offset += len(candidates)
            if not picks:  # drawn ahead: ranked, waiting in its reserve for rows
                job.stats.sampled += len(candidates)
                job.reserve = candidates[torch.argsort(distances[span])]
                continue
            first_round = job.stats.rounds == 0
            job.stats.rounds += 1
            job.stats.sampled += len(candidates)
            error = distances[span]
            # The closer half, best first: refined now and, once these run low, next (the reserve).
            picks = min(picks, len(error))
            ranked = torch.topk(error, min(2 * picks, len(error)), largest=False).indices
            picked, job.reserve = ranked[:picks], candidates[ranked[picks:]]
            raw = 0
            if first_round and job.request.raw_check:
                # How good is the model itself? Its first draws, unselected, go through refinement too
                # (at most half the request's rows; their verdicts count as they finish).
                raw = min(job.request.raw_check, picks // 2, len(candidates))
                first = torch.arange(raw, device=picked.device)
                picked = torch.cat([first, picked[~torch.isin(picked, first)]])[:picks]
            rows, seed_row = candidates[picked], -1
            if first_round and job.request.seed_q is not None:
                # The seed is the first candidate, as in MoveIt's solvers: a request near the current
                # state gets the answer nearest to it, not the nearest of random ones.
                rows, seed_row, job.seed_pending = torch.cat([rows[:raw], job.request.seed_q.unsqueeze(0), rows[raw:]]), raw, True
            added.setdefault(id(group), []).append((job, rows, raw, seed_row))
        for group in self._groups.values():
            group.add(added.get(id(group), []))

    def _ahead(self, waiting: list[tuple[_Job, _Group, int]], needy: list[tuple[_Group, _Job, int]]) -> list[tuple[_Group, _Job]]:
        """Batch goals (rows set by the caller) that wait for their first rows with nothing drawn,
        earliest deadline first: the coming pass may draw for them too. Not a seeded goal (its seed
        goes in with its first draws), nor one whose raw draws are measured or a posterior draws."""
        drawing = {id(job) for _, job, _ in needy}
        return [(group, job) for job, group, live in waiting
                if job.request.rows is not None and not job.stats.rounds and not len(job.reserve) and id(job) not in drawing
                and job.request.seed_q is None and not job.request.raw_check and job.sampler is None and job.still_working()]

    def _temperature(self, job: _Job, model: AutoregressiveGMM) -> float:
        """The temperature `model` draws at for `job`: the options' for the prior's share of a request for
        many full-pose answers, 1 otherwise (a tuned or scene model draws as tuned)."""
        prior = job.fallback if job.fallback is not None else job.prior
        many_poses = job.n > 1 and job.rotation is not None
        return self.options.pose_answers_temperature if many_poses and model is prior else 1.0

    def _sample_until(self, model: AutoregressiveGMM, conditions: torch.Tensor, batch: int, least: int,
                      until: float, temperature: float = 1.0) -> torch.Tensor:
        """`batch` draws per condition, (T, batch, dof), or fewer (`least` at the least) where this
        pass's own pace says the rest would end after `until`: the pass was sized by the measured cost,
        which follows a core that just became several times slower only over a few passes, and a pass
        that overran made every request in the solver late.

        Split only where the time is short: a pass pays a fixed cost (some hundred dispatches) as large
        as 64 draws', and one request's 64 draws in two calls took twice one call's time (8 requests
        in closed loop: half the solver's time went to sampling)."""
        started = time.monotonic()
        cost, targets = self.costs.sample, len(conditions)
        if batch <= least or SPLIT_MARGIN * cost(batch * targets) <= until - started:
            return model.sample(conditions, batch, generator=self.generator, temperature=temperature)
        first = model.sample(conditions, least, generator=self.generator, temperature=temperature)
        pace = (time.monotonic() - started) / cost.shape(least * targets)  # this pass's scale
        more = batch - least
        if pace > 0:
            more = int(min(more, cost.units_in(until - time.monotonic(), pace) / targets))
        if more < 1:
            return first
        return torch.cat([first, model.sample(conditions, more, generator=self.generator, temperature=temperature)], dim=1)

    def _iterate(self, group: _Group) -> None:
        """One refinement step for a group's candidates; exact checks for those that finished."""
        robot = self.world.robot
        started = time.monotonic()
        # A request near its end stops the contact descent: its polish and its final checks must fit.
        step = self.costs.iterate(group.rows)
        time_left = np.array([job.deadline for job in group.jobs]) - started
        near_end = torch.from_numpy(time_left < self._final_reserves([(job, 1) for job in group.jobs]) + (MIN_POLISH + 1) * step)
        near_end = near_end.to(group.q.device)
        scene = group.scene
        a = advance(robot, group.q, group.iterations, group.polished, group.task(), group.options,
                    scene.spheres if group.aware else None, scene.field if group.aware else None, stop_descent=near_end[group.slot])
        self.costs.iterate.observe(group.rows, time.monotonic() - started)
        group.q, group.iterations, group.polished = a.q, a.iterations, a.polished
        done = a.done
        if done.any():
            self._check_rows(group, done, a.probe.residual, a.finished, a.probe.contact, q=a.q)
        group.keep(~done)

    def _finalise(self, job: _Job) -> None:
        """A request at its end: one probe of its rows, exact checks of those within tolerance (by
        the clock), and its answer with what it has. One that never got rows was overloaded."""
        robot = self.world.robot
        if not job.stats.rounds:
            job.answer(Status.OVERLOADED, f"overloaded: waited {(time.monotonic() - job.start) * 1000:.0f} ms for candidate rows "
                       f"({self.active} requests in the solver) until its deadline", "overloaded", robot.dof, robot.device)
            return
        for group in self._groups.values():
            if job not in group.jobs or not group.rows:
                continue
            rows = group.slot == group.jobs.index(job)
            if not rows.any():
                continue
            scene = group.scene
            everyone = torch.ones(int(rows.sum()), dtype=torch.bool, device=rows.device)
            p = probe(robot, group.q[rows], group.task(rows), group.options, scene.spheres if group.aware else None,
                      scene.field if group.aware else None, everyone if group.aware else None)
            self._run_checks(self._checks(group, group.slot[rows], group.q[rows], p.residual, p.converged, p.contact, group.raw[rows],
                                          group.seed[rows]), group)
        job.final_answer(robot.dof, robot.device)

    def _check_rows(self, group: _Group, done: torch.Tensor, residual: torch.Tensor, converged: torch.Tensor,
                    contact: torch.Tensor, q: torch.Tensor) -> None:
        """Exact checks of the `done` rows, split by request; `converged` rows are the candidates."""
        self._run_checks(self._checks(group, group.slot[done], q[done], residual[done], converged[done], contact[done],
                                      group.raw[done], group.seed[done]), group)

    def _checks(self, group: _Group, slot: torch.Tensor, q: torch.Tensor, residual: torch.Tensor, converged: torch.Tensor,
                contact: torch.Tensor, raw: torch.Tensor, seed: torch.Tensor) -> list[_Checks]:
        """Exact checks for finished candidates of a group's requests (`slot`: each row's request;
        `residual`: the task's, at `q`): seeds and raw draws (they measure the model) now; the others
        are returned per request, best-ranked first, for `_run_checks` to check lazily until each has its
        answers. Ranked for all requests at once: one request at a time, this cost a 1,000-goal batch
        ~0.1 ms a goal."""
        error = residual[:, :3].norm(dim=1)
        angle = residual[:, 3:].norm(dim=1) / group.options.rotation_scale if group.pose else torch.zeros_like(error)
        special = seed | raw
        if special.any():
            for index in torch.unique(slot[special]).tolist():
                rows = slot == index
                self._check_seed_and_raw(group.jobs[index], group, q[rows], error[rows], angle[rows], converged[rows],
                                         raw[rows], seed[rows])
            converged = converged & ~special
        q, error, angle, contact, slot = q[converged], error[converged], angle[converged], contact[converged], slot[converged]
        jobs, clear = group.jobs, contact <= 0
        found = torch.bincount(slot, minlength=len(jobs)).tolist()
        seen_clear = torch.bincount(slot[contact == 0], minlength=len(jobs)).tolist()
        for job, n, c in zip(jobs, found, seen_clear):
            job.stats.converged += n
            job.stats.clear += c
        if not len(q):
            return []
        # Nearest the seed first where a request has one, else by error; those the sphere model sees clear
        # go first, then those in contact, least first: in the slot, 86 % of those under 1e-4 m^2 passed,
        # 0.5 % of those over 1e-3 (the most of them).
        rank = error + self.options.refine.rotation_scale * angle
        for index in {i for i in slot.tolist() if jobs[i].request.seed_q is not None}:
            rows = slot == index
            rank[rows] = (q[rows] - jobs[index].request.seed_q).norm(dim=1)
        order = torch.argsort(torch.where(clear, rank, contact), stable=True)
        order = order[torch.argsort((~clear[order]).to(torch.uint8), stable=True)]
        order = order[torch.argsort(slot[order], stable=True)]
        q, error, angle, clear = q[order], error[order], angle[order], clear[order]
        checks, first = [], 0
        for index, n in enumerate(found):
            if n:
                clear_n = int(clear[first : first + n].sum())
                # Of those in contact, only the `checks_wanted` least: where a round's candidates hold a
                # valid one, it is nearly always among the first by contact (first rounds of one answer in
                # the tunnel, slot, back_cubby and side_box: 88 of 93 the first or second, 92 within four),
                # and checking all ~30 of a round that held none cost 6-12 ms before its next round began.
                span = slice(first, first + clear_n + min(n - clear_n, jobs[index].checks_wanted))
                checks.append(_Checks(jobs[index], q[span], error[span], angle[span], clear_n))
                first += n
        return checks

    def _check_seed_and_raw(self, job: _Job, group: _Group, q: torch.Tensor, error: torch.Tensor, angle: torch.Tensor,
                            converged: torch.Tensor, raw: torch.Tensor, seed: torch.Tensor) -> None:
        """One request's finished seed row (its answer if valid) and raw draws (each valid one counts)."""
        distinct, scene, avoid = self.options.distinct_threshold, group.scene, group.avoid
        if seed.any():
            job.seed_pending = False
            picked = seed & converged
            if picked.any() and self._verify(q[picked], avoid, scene).all():
                i = int(torch.nonzero(picked)[0])
                job.add(q[i], float(error[i]), distinct, float(angle[i]))
        if raw.any():
            job.stats.raw_checked += int(raw.sum())
            picked = raw & converged & ~seed
            if picked.any():
                valid = torch.from_numpy(self._verify(q[picked], avoid, scene)).to(q.device)
                job.stats.raw_answers += int(valid.sum())
                job.stats.converged += int(picked.sum())
                job.stats.checked += int(picked.sum())
                for i in torch.nonzero(picked).flatten()[valid].tolist():
                    if job.needs_answers:
                        job.add(q[i], float(error[i]), distinct, float(angle[i]))

    def _run_checks(self, checks: list["_Checks"], group: _Group) -> None:
        """The lazy exact checks of several requests of one group, a chunk of each per call: one call
        checks them all (a call costs ~0.1 ms before its first configuration; a 1,000-goal batch made one
        per goal)."""
        distinct = self.options.distinct_threshold
        while checks:
            chunks = [(c, chunk) for c in checks if (chunk := c.next_chunk()) is not None]
            if not chunks:
                return
            valid = torch.from_numpy(self._verify(torch.cat([c.q[chunk] for c, chunk in chunks]), group.avoid, group.scene))
            offset = 0
            for c, chunk in chunks:
                passed, offset = valid[offset : offset + len(chunk)].to(chunk.device), offset + len(chunk)
                for i in chunk[passed].tolist():
                    c.job.add(c.q[i], float(c.error[i]), distinct, float(c.angle[i]))
                    if len(c.job.found) >= c.job.n:
                        break
            checks = [c for c, _ in chunks]

    def _verify(self, q: torch.Tensor, avoid: bool, scene: Scene):
        started = time.monotonic()
        valid = self.world.verify(q, include_world=avoid, scene=scene)
        self.costs.check.observe(len(q), time.monotonic() - started)
        return valid

    def _retire(self) -> None:
        robot, now = self.world.robot, time.monotonic()
        keep = []
        for job, on_done in self._jobs:
            if job.still_working(now):
                keep.append((job, on_done))
                continue
            result = job.result or job.final_answer(robot.dof, robot.device)
            if not math.isnan(job.solve_s):
                self.costs.solve.observe(job.solve_s)
                job.solve_s = math.nan
            if on_done is not None:
                on_done(result)
        if len(keep) == len(self._jobs):
            return  # nobody left: the groups stay as they are
        if self._answered is not None:
            self._answered()
        self._jobs = keep
        for key in list(self._groups):
            group = self._groups[key]
            group.keep(torch.ones(group.rows, dtype=torch.bool, device=robot.device))
            if not group.jobs:
                del self._groups[key]


MACHINE_COSTS = StageCosts.defaults()  # what `solve_batch` has measured on this machine so far, shared by its calls


def solve_batch(
    requests: list[SolveRequest],
    world: CollisionWorld,
    prior: AutoregressiveGMM,
    options: SolveOptions = SolveOptions(),
    generator: torch.Generator | None = None,
    pose_prior: AutoregressiveGMM | None = None,
    costs: StageCosts = MACHINE_COSTS,
) -> list[SolveResult]:
    """Solve several requests together (a `BatchSolver` run to completion); results in request order.
    `costs` are measured as it runs; by default one set for every call in this process."""
    solver = BatchSolver(world, prior, options, generator, pose_prior=pose_prior, costs=costs)
    jobs = [solver.admit(r) for r in requests]
    while solver.active:
        solver.step()
    return [job.result for job in jobs]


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

    A batch of one (`solve_batch`), for callers without the ROS edge: it validates its arguments.
    With a tuned posterior as `model`, pass the prior as `fallback`: a share of prior samples keeps
    the rest of the solution set in play. For a full pose, `model` is best the pose prior (a position
    prior samples at the target position only).
    """
    robot = world.robot
    target = robot.as_point(target)
    seed = robot.as_batch(seed_q)[0] if seed_q is not None else None
    check_request(robot.dof, n_solutions, budget_s, seed)
    rotation = None if orientation is None else as_rotation_matrix(orientation, dtype=target.dtype, device=target.device)
    if isinstance(model, AutoregressiveGMM):
        prior, posterior = model, None
    else:
        prior = fallback.prior if isinstance(fallback, TargetConditioned) else fallback
        posterior = model
        if prior is None:
            raise InvalidInputError("a posterior needs the prior as fallback")
    request = SolveRequest(target, time.monotonic() + budget_s, n_solutions, seed, posterior, avoid_collisions, raw_check, rotation)
    return solve_batch([request], world, prior, options, generator)[0]
