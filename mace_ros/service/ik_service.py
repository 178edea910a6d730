"""The IK service without ROS: scene edits, IK requests, tuning jobs in a worker thread, posterior cache.

The ROS node is a thin adapter over this class; everything here is testable with plain Python.
Requests never block on tuning: jobs run one at a time in a worker thread on a copy of the prior,
and their posteriors are cached per (scene version, target) in a bounded LRU cache.
"""

from __future__ import annotations

import math
import queue
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from enum import Enum

import torch

from mace_ros.errors import InvalidInputError
from mace_ros.ik.score import IKScore, TargetConditioned
from mace_ros.ik.solver import SolveOptions, SolveResult, solve
from mace_ros.mace import MaceTuner, Progress, TunerConfig, TuneResult
from mace_ros.prior.model import AutoregressiveGMM
from mace_ros.world.collision import CollisionWorld, Edit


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
    response_margin_s: float = 0.01  # of each request's timeout, reserved for sending the answer


class JobState(str, Enum):
    QUEUED = "queued"
    RUNNING = "running"
    DONE = "done"


@dataclass
class TuneJob:
    """A tuning request; `wait()` blocks until the worker has run (or dropped) it."""

    target: torch.Tensor
    config: TunerConfig
    source: str  # "action" or "goal"
    on_progress: Callable[[Progress], None] | None = None
    on_done: Callable[["TuneJob"], None] | None = None
    scene_version: int = -1
    state: JobState = JobState.QUEUED
    result: TuneResult | None = None
    error: str = ""
    cancel_requested: bool = False
    _tuner: MaceTuner | None = None
    _done: threading.Event = field(default_factory=threading.Event)

    def cancel(self) -> None:
        self.cancel_requested = True
        if self._tuner is not None:
            self._tuner.cancel()

    def wait(self, timeout: float | None = None) -> bool:
        return self._done.wait(timeout)

    @property
    def cancelled(self) -> bool:
        return self.cancel_requested and (self.result is None or self.result.cancelled)


@dataclass
class Posterior:
    model: TargetConditioned
    scene_version: int
    success_rate: float
    mean_score: float


class IKService:
    def __init__(self, world: CollisionWorld, prior: AutoregressiveGMM, config: ServiceConfig = ServiceConfig()):
        self.world = world
        self.robot = world.robot
        self.prior = prior
        self.config = config
        self._cache: OrderedDict[tuple, Posterior] = OrderedDict()
        self._cache_lock = threading.Lock()
        self._jobs: queue.Queue[TuneJob | None] = queue.Queue()
        self._current: TuneJob | None = None
        self._latest_goal: TuneJob | None = None
        self._worker = threading.Thread(target=self._run_jobs, name="mace-tuner", daemon=True)
        self._worker.start()
        self.scene_listeners: list[Callable[[int], None]] = []

    # ---- scene -------------------------------------------------------------------------------
    @property
    def scene_version(self) -> int:
        return self.world.version

    def apply(self, edits: Sequence[Edit]) -> int:
        """Atomic scene change; an empty change is no change (the version stays)."""
        if not edits:
            return self.world.version
        version = self.world.apply(edits)
        self._scene_changed(version)
        return version

    def clear(self) -> int:
        version = self.world.clear()
        self._scene_changed(version)
        return version

    def _scene_changed(self, version: int) -> None:
        with self._cache_lock:
            for key in [k for k, v in self._cache.items() if v.scene_version != version]:
                del self._cache[key]
        for listener in self.scene_listeners:
            listener(version)
        goal = self._latest_goal
        if goal is not None and goal.state is not JobState.QUEUED:
            # What the last goal's posterior depended on changed: tune it again for the new scene.
            self.submit_goal(goal.target, on_done=goal.on_done)

    # ---- cache -------------------------------------------------------------------------------
    def _key(self, target: torch.Tensor, version: int) -> tuple:
        r = self.config.target_resolution
        return (version, *(round(float(v) / r) for v in target))

    def posterior_for(self, target: torch.Tensor) -> Posterior | None:
        key = self._key(target, self.world.version)
        with self._cache_lock:
            post = self._cache.get(key)
            if post is not None:
                self._cache.move_to_end(key)
            return post

    def _store(self, target: torch.Tensor, post: Posterior) -> None:
        with self._cache_lock:
            self._cache[self._key(target, post.scene_version)] = post
            while len(self._cache) > self.config.cache_size:
                self._cache.popitem(last=False)

    # ---- IK ----------------------------------------------------------------------------------
    def solve(
        self,
        target: torch.Tensor,
        n_solutions: int = 1,
        timeout_s: float = 0.0,
        avoid_collisions: bool = True,
        use_tuned: bool = True,
        seed_q: torch.Tensor | None = None,
        raw_check: int = 0,
    ) -> tuple[SolveResult, str]:
        """Solve with the best model for (scene, target); returns the result and which model answered."""
        target = self.robot.as_point(target)
        if n_solutions < 1 or n_solutions > self.config.max_solutions:
            raise InvalidInputError(f"num_solutions must be in [1, {self.config.max_solutions}], got {n_solutions}")
        if not math.isfinite(timeout_s) or timeout_s < 0:
            raise InvalidInputError(f"timeout must be a non-negative number of seconds, got {timeout_s}")
        timeout = timeout_s or self.config.default_timeout_s
        # Keep a little of the timeout for the answer's trip back (serialisation, DDS).
        budget = timeout - min(self.config.response_margin_s, 0.1 * timeout)
        post = self.posterior_for(target) if use_tuned and avoid_collisions else None
        model = post.model if post is not None else self.prior
        source = f"tuned posterior (scene {post.scene_version})" if post is not None else "prior"
        options = replace(self.config.solve, avoid_collisions=avoid_collisions, raw_check=raw_check)
        fallback = self.prior if post is not None else None
        return solve(target, self.world, model, n_solutions, budget, seed_q, options, fallback=fallback), source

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

    def submit(self, job: TuneJob) -> TuneJob:
        job.target = self.robot.as_point(job.target)
        self._jobs.put(job)
        return job

    def submit_goal(self, target: torch.Tensor, on_done: Callable[[TuneJob], None] | None = None) -> TuneJob:
        """A ~/goal job: default budget and rate; supersedes (cancels) the previous goal job."""
        previous = self._latest_goal
        job = TuneJob(self.robot.as_point(target), self.tuner_config(), "goal", on_done=on_done)
        self._latest_goal = job
        if previous is not None and previous.state is not JobState.DONE:
            previous.cancel()
        return self.submit(job)

    def _run_jobs(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            if job.cancel_requested:
                job.state = JobState.DONE
                job._done.set()
                continue
            self._current = job
            job.state = JobState.RUNNING
            try:
                self._tune(job)
            except Exception as error:  # a failed job must never take the worker down
                job.error = f"{type(error).__name__}: {error}"
            finally:
                self._current = None
                job.state = JobState.DONE
                job._done.set()
                if job.on_done is not None:
                    try:
                        job.on_done(job)
                    except Exception:
                        pass

    def _tune(self, job: TuneJob) -> None:
        job.scene_version = self.world.version
        tuner = MaceTuner(job.config)
        job._tuner = tuner
        if job.cancel_requested:
            tuner.cancel()
        model = TargetConditioned(self.prior, job.target)
        score = IKScore(self.robot, self.world, job.target)
        result = tuner.tune(model, score, job.on_progress)
        job.result = result
        if not result.cancelled and job.scene_version == self.world.version:
            self._store(job.target, Posterior(result.model, job.scene_version, result.success_rate, result.mean_score))

    def shutdown(self) -> None:
        current = self._current
        if current is not None:
            current.cancel()
        self._jobs.put(None)
        self._worker.join(timeout=5)
