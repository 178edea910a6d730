"""The IK service without ROS: scene edits, IK requests and tuning jobs, over three parts named for what
they hold: the scene mirror (`scene_mirror.py`), the posterior cache (`posteriors.py`) and the tune
queue (`tune_queue.py`).

The ROS node is a thin adapter over this class; everything here is testable with plain Python.
IK requests go to one solver thread in earliest-deadline-first order (`scheduler.py`), which solves
them together, one refinement iteration at a time (`BatchSolver`: requests join between
iterations and are answered the moment they are done, by their deadline, never late). Tuning jobs run one at a time in a second
thread on a copy of the prior, pause while requests wait, and their posteriors are cached per (scene
version, target). Scene edits take effect at once; every answer names the scene version its
solutions were verified in (the solver reads one published scene per solve).
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import torch

from mace_ros.errors import InvalidInputError, MaceError
from mace_ros.ik.budget import REPLY_RESERVE_S
from mace_ros.ik.score import SCORES, tuning_score
from mace_ros.ik.solver import BatchSolver, SolveOptions, SolveRequest, SolveResult
from mace_ros.mace import MaceTuner, TunerConfig
from mace_ros.prior.conditioned import TargetConditioned
from mace_ros.prior.model import AutoregressiveGMM
from mace_ros.service.posteriors import Posterior, PosteriorCache
from mace_ros.service.query import IKQuery, make_query
from mace_ros.service.scene_mirror import SceneMirror
from mace_ros.service.scene_models import SceneModels, SceneTuningConfig
from mace_ros.service.scheduler import DeadlineScheduler, Ticket
from mace_ros.service.solver_pool import SolverPool
from mace_ros.service.tune_queue import TuneJob, TuneQueue, TuneSummary
from mace_ros.world.collision import CollisionWorld, Edit

log = logging.getLogger(__name__)


TUNING_NICE = 10  # the tuning thread's nice value (the node's threads run at 0)
# A batch's goal takes a sixteenth of a place in the solver (`max_batch`): its rows are few, and the
# solver draws for the goals waiting for rows in the pass it makes anyway (1,000 full-pose goals, one
# solver in process: 1.25 s with 32 goals in it at once, 0.80 s with 64; through the service with two
# solver processes, alternating in one process: 0.61 s with 128 goals in them, 0.49 s with 512).
BATCH_GOAL_WEIGHT = 0.0625


class UnreachableTargetError(MaceError):
    """A target outside the arm's reach: no tuning can find an answer for it."""


@dataclass(frozen=True)
class ServiceConfig:
    tuner: TunerConfig = TunerConfig()
    default_time_budget_s: float = 3.0
    default_target_success_rate: float = 0.95
    default_timeout_s: float = 0.1
    max_solutions: int = 256
    cache_size: int = 16
    target_resolution: float = 1e-3  # targets closer than this share a cached posterior
    solve: SolveOptions = SolveOptions()
    goal_solutions: int = 8  # verified solutions published after a ~/goal job
    reply_reserve_s: float = REPLY_RESERVE_S  # of each request's timeout (at most a fifth), kept for the answer's trip back
    tune_queue_size: int = 2  # tune (action) jobs that may wait behind the running one
    max_batch: int = 32  # requests in the solver at once (it gives them rows by deadline and sheds what cannot finish)
    # What a tune optimises: "refined" (samples that refine into valid exact answers) or "paper" (Table 1's).
    tuning_score: str = "refined"
    # Pose-conditioned posteriors move far on a step that suits position ones: tunes for a full pose use this rate.
    pose_learning_rate: float = 1e-4
    scene_tuning: SceneTuningConfig = SceneTuningConfig()

    def validate(self) -> None:
        checks = [
            (self.solve.position_tolerance > 0, "position_tolerance must be > 0"),
            (self.default_timeout_s > 0, "default_timeout must be > 0"),
            (1 <= self.max_solutions <= 100_000, "max_solutions must be in [1, 100000]"),
            (self.cache_size >= 1, "cache_size must be >= 1"),
            (self.tuning_score in SCORES, f"mace.score must be one of {sorted(SCORES)}"),
            (self.goal_solutions >= 1, "goal_solutions must be >= 1"),
            (self.tune_queue_size >= 0, "tune_queue_size must be >= 0"),
            (1 <= self.max_batch <= 256, "max_batch must be in [1, 256]"),
            (self.default_time_budget_s > 0, "mace.default_time_budget must be > 0"),
            (0 <= self.default_target_success_rate <= 1, "mace.default_target_success_rate must be in [0, 1]"),
            (self.pose_learning_rate > 0, "mace.pose_learning_rate must be > 0"),
            (self.scene_tuning.budget_s >= 0 and self.scene_tuning.settle_s >= 0, "scene_model.budget and scene_model.settle_time must be >= 0"),
        ]
        for ok, message in checks:
            if not ok:
                raise InvalidInputError(message)
        self.solve.validate()
        self.tuner.validate()
        self.scene_tuning.tuner.validate()


@dataclass(frozen=True)
class Answer:
    """What one IK request got. `result` is None when it never ran: `timed_out` then says why."""

    result: SolveResult | None
    source: str  # which model answered
    scene_version: int  # the scene every returned solution was verified in
    timed_out: str = ""  # why it never ran (its deadline came while it waited for a place in the solver)
    error: str = ""  # an internal failure, logged

    @property
    def ok(self) -> bool:
        return self.result is not None and self.result.ok


class IKService:
    def __init__(self, world: CollisionWorld, prior: AutoregressiveGMM, config: ServiceConfig = ServiceConfig(),
                 pose_prior: AutoregressiveGMM | None = None, solver_process: SolverPool | None = None):
        """`pose_prior` draws full-pose requests' candidates and is what their tunes start from; without
        one, full-pose requests are served from the position prior (far fewer answers).
        `solver_process`: solve in that pool of solver processes (built from the same robot, priors and padding) instead
        of this one's solver thread; this service then forwards every scene change to it, in order."""
        config.validate()
        self.world = world
        self.robot = world.robot
        self.prior = prior
        self.pose_prior = pose_prior
        self.config = config  # replaced whole by `reconfigure`; each request reads it once
        self.scene = SceneMirror(world, solver_process)
        self.posteriors = PosteriorCache(config.cache_size, config.target_resolution)
        self._background_stop = threading.Event()  # set when background scene tuning must give way
        self.tune_queue = TuneQueue(self._background_stop)
        self._goal_on_done: Callable[[TuneJob], None] | None = None
        self.scene_listeners: list[Callable[[int], None]] = []
        self._process = solver_process
        self._solver = solver_process or BatchSolver(world, prior, config.solve, pose_prior=pose_prior)
        self._tuning_checker = world.exact_checker()  # the tuner's exact checks never wait for the solver's
        self.scene_models = SceneModels(world, prior, pose_prior, self._solver.set_scene_model, config.solve.refine_options(padding=world.padding),
                                        self._tuning_checker, config.scene_tuning)
        self._in_flight: list[Ticket] = []  # admitted to the solver, not yet answered (worker thread only)
        self.scheduler = DeadlineScheduler(self._step, self._expired, max_batch=config.max_batch,
                                           on_submit=solver_process.wake if solver_process is not None else None)
        self._worker = threading.Thread(target=self._run_jobs, name="mace-tuner", daemon=True)
        self._worker.start()

    def set_padding(self, padding: float) -> None:
        """A new clearance from obstacles; cached posteriors were tuned for the old one and are dropped."""
        self._tuning_checker.padding = self.scene.set_padding(padding)
        self._scene_tuning_follows_the_settings()
        self.posteriors.clear()

    def reconfigure(self, config: ServiceConfig) -> None:
        """New settings for the requests and jobs that start from now on (one attribute swap)."""
        config.validate()
        self.config = config
        self._solver.options = config.solve
        self.scheduler.max_batch = config.max_batch
        self.scene_models.config = config.scene_tuning
        self._scene_tuning_follows_the_settings()
        self.posteriors.resize(config.cache_size, config.target_resolution)

    def _scene_tuning_follows_the_settings(self) -> None:
        """The scene tuner refines its samples as the solver does: to the tolerances and padding in force."""
        self.scene_models.tuner.refine_options = self.config.solve.refine_options(padding=self.world.padding)

    # ---- scene -------------------------------------------------------------------------------
    @property
    def scene_version(self) -> int:
        return self.scene.version

    def apply(self, edits: Sequence[Edit]) -> int:
        """Atomic scene change; an empty change is no change (the version stays)."""
        if not edits:
            return self.scene.version
        version, small = self.scene.apply(edits)
        self._scene_changed(version, small)
        return version

    def clear(self) -> int:
        version = self.scene.clear()
        self._scene_changed(version, small=False)
        return version

    def _scene_changed(self, version: int, small: bool) -> None:
        self.scene_models.scene_changed(small)
        self._background_stop.set()
        self.posteriors.keep_version(version)
        for listener in self.scene_listeners:
            listener(version)
        goal = self.tune_queue.goal_to_retune()
        if goal is not None:
            # What the last goal's posterior depended on changed: tune it again for the new scene.
            self.submit_goal(goal.target, on_done=self._goal_on_done, rotation=goal.rotation)

    def posterior_for(self, target: torch.Tensor, version: int | None = None, rotation: torch.Tensor | None = None) -> Posterior | None:
        return self.posteriors.get(target, self.scene.version if version is None else version, rotation)

    # ---- IK ----------------------------------------------------------------------------------
    def query(self, target: torch.Tensor, n_solutions: int = 1, timeout_s: float = 0.0, received: float | None = None,
              reply_reserve_s: float | None = None, **fields) -> IKQuery:
        """A typed request under this server's settings (a zero timeout: `default_timeout_s`; no
        `reply_reserve_s`: the configured one); InvalidQueryError says what is wrong with one that cannot
        be served. `fields`: see `IKQuery`."""
        config = self.config
        reserve = config.reply_reserve_s if reply_reserve_s is None else reply_reserve_s
        return make_query(self.robot, target, n_solutions, timeout_s or config.default_timeout_s, max_solutions=config.max_solutions,
                          received=received, reply_reserve_s=reserve, **fields)

    def submit_query(self, query: IKQuery) -> Ticket:
        """Queue a request; its ticket's outcome is an `Answer`, there by the query's deadline."""
        return self.scheduler.submit(query, query.budget.deadline)

    def submit_queries(self, queries: Sequence[IKQuery]) -> list[Ticket]:
        """Queue many requests at once (a batch's goals): their tickets, in order."""
        return self.scheduler.submit_many([(query, query.budget.deadline) for query in queries], weight=BATCH_GOAL_WEIGHT)

    def submit_solve(self, target: torch.Tensor, n_solutions: int = 1, timeout_s: float = 0.0, **fields) -> Ticket:
        """`query` and `submit_query` in one, for callers without a ROS edge (tests, benchmarks, job hooks)."""
        return self.submit_query(self.query(target, n_solutions, timeout_s, **fields))

    def solve(self, target: torch.Tensor, n_solutions: int = 1, timeout_s: float = 0.0, **fields) -> Answer:
        """`submit_solve` and wait for the answer (for callers that may block: tests, benchmarks, job hooks)."""
        ticket = self.submit_solve(target, n_solutions, timeout_s, **fields)
        return ticket.wait(timeout_s + 60.0)

    def _expired(self, ticket: Ticket, cause: str) -> Answer:
        return Answer(None, "", self.scene.version, timed_out=cause)

    def _step(self, arrived: Sequence[Ticket]) -> int:
        """The solver worker's step: admit the requests that arrived (each with its deadline and the best
        model for its target), run one round over every open request, and answer each the moment it is
        done. Returns how many are still being solved."""
        admitted: list[tuple[SolveRequest, Callable[[SolveResult], None]]] = []
        for ticket in arrived:
            q: IKQuery = ticket.payload
            post = self.posterior_for(q.target, rotation=q.rotation) if q.use_tuned and q.avoid_collisions else None
            source = f"tuned posterior (scene {post.scene_version})" if post is not None else ""
            if q.avoid_collisions:
                self.scene_models.record(q.target, q.rotation)
            request = SolveRequest(q.target, q.budget.deadline, q.n_solutions, q.seed_q, post.model if post is not None else None,
                                   q.avoid_collisions, q.raw_check, q.rotation, q.position_tolerance, q.orientation_tolerance, q.rows,
                                   scene_model=q.use_tuned)
            admitted.append((request, lambda result, t=ticket, src=source: t.finish(Answer(result, src or result.served_by,
                                                                                        result.scene_version))))
        if admitted:
            try:
                self._solver.admit_many(admitted)  # one message to each solver process for all that arrived
            except Exception as error:  # a bug must cost these answers, not the worker
                log.exception("admitting requests failed")
                for ticket in arrived:
                    ticket.finish(Answer(None, "", self.scene.version, error=f"{type(error).__name__}: {error}"))
        try:
            self._solver.step()
        except Exception as error:
            log.exception("solve failed")
            self._solver.abandon()  # every request it held, those admitted just now too, is answered here
            for ticket in [*self._in_flight, *arrived]:
                ticket.finish(Answer(None, "", self.scene.version, error=f"{type(error).__name__}: {error}"))
            self._in_flight.clear()
        self._in_flight = [t for t in self._in_flight if not t.done()] + [t for t in arrived if not t.done()]
        return self._solver.active

    # ---- tuning ------------------------------------------------------------------------------
    def tuner_config(self, time_budget_s: float = 0.0, max_iterations: int = 0, target_success_rate: float = -1.0) -> TunerConfig:
        if not math.isfinite(time_budget_s) or time_budget_s < 0:
            raise InvalidInputError(f"time budget must be a non-negative number of seconds, got {time_budget_s}")
        if max_iterations < 0:
            raise InvalidInputError(f"max_iterations must be non-negative, got {max_iterations}")
        rate = self.config.default_target_success_rate if target_success_rate < 0 else target_success_rate
        if not 0 <= rate <= 1:
            raise InvalidInputError(f"target success rate must be in [0, 1], got {target_success_rate}")
        config = replace(
            self.config.tuner,
            time_budget_s=time_budget_s or self.config.default_time_budget_s,
            max_iterations=max_iterations,
            target_success_rate=rate,
        )
        config.validate()
        return config

    def check_reachable(self, target: torch.Tensor) -> torch.Tensor:
        """The target as a point, or UnreachableTargetError when it lies beyond the arm's reach."""
        target = self.robot.as_point(target)
        why = self.robot.beyond_reach(target)
        if why:
            raise UnreachableTargetError(f"unreachable: {why}")
        return target

    def submit(self, job: TuneJob) -> TuneJob:
        """Queue a job; TuneQueueFullError when it would wait and `tune_queue_size` action jobs already do."""
        if job.scene is None:
            job.target = self.check_reachable(job.target)
        return self.tune_queue.submit(job, self.config.tune_queue_size)

    def submit_goal(self, target: torch.Tensor, on_done: Callable[[TuneJob], None] | None = None,
                    rotation: torch.Tensor | None = None) -> TuneJob:
        """A ~/goal job: default budget and rate; supersedes (cancels) the previous goal job."""
        job = TuneJob(self.check_reachable(target), self.tuner_config(), "goal", on_done=on_done, rotation=rotation)
        self._goal_on_done = on_done
        return self.tune_queue.submit_goal(job)

    def cancel(self, job: TuneJob) -> None:
        """Stop a job: a queued one is finished at once, a running one stops after its current step."""
        self.tune_queue.cancel(job)

    def _run_jobs(self) -> None:
        # Tuning is background work: at a lower OS priority, a chunk of it that is computing when a
        # request or a scene edit arrives takes a tenth of the core from them, not half.
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), TUNING_NICE)
        except OSError:  # not allowed here: tuning still pauses for requests between its steps
            log.warning("could not lower the tuning thread's priority")
        while True:
            job = self.tune_queue.take(self.scene_models.background_wait)
            if self.tune_queue.closed:
                if job is not None:
                    self.tune_queue.done(job)
                return
            if job is None:
                self._background_tuning()
                continue
            job.scene_version = self.scene.version
            on_start, job.on_start = job.on_start, None
            try:
                if on_start is not None:
                    on_start(job)
                self._tune_scene(job) if job.scene is not None else self._tune(job)
            except Exception as error:  # a failed job must never take the worker down
                log.exception("tune job failed")
                job.error = f"{type(error).__name__}: {error}"
            self.tune_queue.done(job)

    def _pause_for_requests(self, stop: threading.Event, ends: float) -> Callable[[], None]:
        """Tuning yields to requests (between iterations, Adam steps and the scores' chunks), but not past
        its end (a load that never pauses would hold its result back for ever)."""

        def pause() -> None:
            self.scheduler.wait_idle(stop, timeout=None if math.isinf(ends) else max(0.0, ends - time.monotonic()))

        return pause

    def _background_tuning(self) -> None:
        """One slice of the scene model's tuning; it gives way to a queued job, a scene edit or shutdown."""
        stop = self._background_stop
        try:
            self.scene_models.background(self._pause_for_requests(stop, time.monotonic() + self.config.scene_tuning.slice_s),
                                         stop.is_set)
        except Exception:  # background work must never take the worker down; the next slice tries again
            log.exception("background scene tuning failed")
            time.sleep(self.config.scene_tuning.slice_s)

    def _tune_scene(self, job: TuneJob) -> None:
        """A ~/tune_scene job: the scene model of its kind, tuned for its budget in five parts (feedback
        and a publish after each)."""
        goal, stop = job.scene, job.cancel_event
        pause = self._pause_for_requests(stop, time.monotonic() + goal.time_budget_s)
        job.result = self.scene_models.tune(goal.full_pose, goal.time_budget_s, goal.region, pause, stop.is_set,
                                            job.on_progress, slices=5)

    def _tune(self, job: TuneJob) -> None:
        pose = job.rotation is not None
        tuner = MaceTuner(replace(job.config, lr=self.config.pose_learning_rate) if pose else job.config)
        job.run_with(tuner)
        model = TargetConditioned(self.pose_prior if pose and self.pose_prior is not None else self.prior, job.target, job.rotation)
        budget = job.config.time_budget_s
        pause = self._pause_for_requests(job.cancel_event, time.monotonic() + budget if budget > 0 else math.inf)

        # Small chunks: between two pauses the tuner holds the interpreter for one chunk's refinement.
        # The refined score refines as the solver does (`refine.advance`), to the server's tolerances.
        refine_options = self.config.solve.refine_options(padding=self.world.padding)
        extra = {"pause": pause, "checker": self._tuning_checker, "chunk": 8, "refine_options": refine_options} \
            if self.config.tuning_score == "refined" else {}
        score = tuning_score(self.config.tuning_score, self.robot, self.world, job.target, job.rotation, **extra)
        result = tuner.tune(model, score, job.on_progress, pause=pause)
        cached = not result.cancelled and job.scene_version == self.scene.version
        if cached:
            result.model.requires_grad_(False)  # served from now on: frozen, it samples faster
            self.posteriors.store(job.target, job.rotation, Posterior(result.model, job.scene_version, result.success_rate, result.mean_score))
        job.result = TuneSummary(result.iterations, result.elapsed_s, result.success_rate, result.mean_score,
                                 result.reached_target, result.cancelled, cached)

    def shutdown(self) -> None:
        self._background_stop.set()
        self.tune_queue.close()
        self.scheduler.close()
        self._worker.join(timeout=5)
        if self._process is not None:
            self._process.close()
