"""Tuning jobs and the queue they wait in: one runs at a time, action jobs wait in a bounded queue,
and a newer ~/goal job supersedes the previous one.

The queue owns the jobs' lifecycle (queued → running → done) under one lock; a job owns its own
cancellation (its event and the tuner it runs). The service's tuning thread takes jobs with `take`
and hands them back with `done`.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum

import torch

from mace_ros.errors import InvalidInputError, MaceError
from mace_ros.mace import MaceTuner, Progress, TunerConfig
from mace_ros.mace.scene_tuner import Region, SceneProgress
from mace_ros.service.scene_models import SceneTuneOutcome

log = logging.getLogger(__name__)


class TuneQueueFullError(MaceError):
    """As many tuning jobs wait as the queue holds; the caller should retry later."""


class JobState(str, Enum):
    QUEUED = "queued"
    RUNNING = "running"
    DONE = "done"


@dataclass(frozen=True)
class TuneSummary:
    """A finished job's figures; the tuned model itself lives only in the posterior cache."""

    iterations: int
    elapsed_s: float
    success_rate: float  # of the last batch
    mean_score: float
    reached_target: bool
    cancelled: bool
    cached: bool  # False when cancelled or when the scene changed while tuning


@dataclass(frozen=True)
class SceneTuneGoal:
    """What a ~/tune_scene job asks: its targets' region (None: the default region), the kind, the time."""

    region: Region | None
    full_pose: bool
    time_budget_s: float


@dataclass(eq=False)
class TuneJob:
    """A tuning request: for one target (`target`, `config`) or, with `scene`, for the scene model.
    `on_progress` and `on_done` are dropped once it is done, so a finished job holds no closure that
    could hold it (or a model) in a reference cycle."""

    target: torch.Tensor | None
    config: TunerConfig | None
    source: str  # "action" or "goal"
    rotation: torch.Tensor | None = None  # (3, 3): tune for the full pose
    scene: SceneTuneGoal | None = None
    on_progress: Callable[[Progress], None] | Callable[[SceneProgress], None] | None = None
    on_done: Callable[["TuneJob"], None] | None = None
    on_start: Callable[["TuneJob"], None] | None = None  # from the tuning thread, as the job starts running
    scene_version: int = -1
    state: JobState = JobState.QUEUED
    result: TuneSummary | SceneTuneOutcome | None = None
    error: str = ""
    _tuner: MaceTuner | None = None
    _cancel: threading.Event = field(default_factory=threading.Event)
    _done: threading.Event = field(default_factory=threading.Event)
    _waiters: list[Callable[["TuneJob"], None]] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def cancel_requested(self) -> bool:
        return self._cancel.is_set()

    @property
    def cancel_event(self) -> threading.Event:
        """Set once the job is cancelled: what its tuning's pauses and stop checks watch."""
        return self._cancel

    @property
    def cancelled(self) -> bool:
        return self.cancel_requested and (self.result is None or self.result.cancelled)

    def request_cancel(self) -> None:
        """Stop the job's tuner after its current step (or before it starts)."""
        with self._lock:
            self._cancel.set()
            if self._tuner is not None:
                self._tuner.cancel()

    def run_with(self, tuner: MaceTuner) -> None:
        """The tuner this job runs from now on: a cancel reaches it, one already requested at once."""
        with self._lock:
            self._tuner = tuner
            if self._cancel.is_set():
                tuner.cancel()

    def wait(self, timeout: float | None = None) -> bool:
        return self._done.wait(timeout)

    def add_done_callback(self, callback: Callable[["TuneJob"], None]) -> None:
        """`callback(job)` from the thread that finishes the job, or at once if it is done."""
        with self._lock:
            if not self._done.is_set():
                self._waiters.append(callback)
                return
        callback(self)

    def complete(self) -> None:
        """Mark the job done and tell its listeners; called with no queue lock held (listeners may block)."""
        self.state = JobState.DONE
        self.on_progress = self.on_start = None
        on_done, self.on_done = self.on_done, None
        with self._lock:
            self._tuner = None
            self._done.set()
            waiters, self._waiters = self._waiters, []
        for listener in ([on_done] if on_done is not None else []) + waiters:
            try:
                listener(self)
            except Exception:  # a listener's failure must not take the tuning thread down; it must be seen
                log.exception("tune job listener failed")


class TuneQueue:
    """The queued jobs, the running one and the latest ~/goal job, under one condition variable.
    `background_stop` is what background work watches: set whenever a job is queued, so that it gives
    way, and cleared when the tuning thread turns to background work."""

    def __init__(self, background_stop: threading.Event):
        self._cv = threading.Condition()
        self._queue: deque[TuneJob] = deque()
        self._running: TuneJob | None = None
        self._latest_goal: TuneJob | None = None
        self._closed = False
        self._background_stop = background_stop

    @property
    def idle(self) -> bool:
        with self._cv:
            return self._running is None and not self._queue

    def submit(self, job: TuneJob, max_waiting: int) -> TuneJob:
        """Queue a job; TuneQueueFullError when it would wait and `max_waiting` action jobs already do."""
        with self._cv:
            queued = list(self._queue)
            if self._running is None and queued:
                queued = queued[1:]  # the tuning thread is about to start it: it does not wait
            waiting = sum(1 for j in queued if j.source == "action")
            would_wait = bool(self._queue) or self._running is not None
            if job.source == "action" and would_wait and waiting >= max_waiting:
                raise TuneQueueFullError(
                    f"tune queue full: {waiting} jobs wait behind the running one (tune_queue_size "
                    f"{max_waiting}); retry later or cancel one"
                )
            self._enqueue(job)
        return job

    def submit_goal(self, job: TuneJob) -> TuneJob:
        """Queue a ~/goal job; it supersedes (cancels) the previous one."""
        with self._cv:
            previous, self._latest_goal = self._latest_goal, job
            dropped = previous is not None and self._cancel_locked(previous)
            self._enqueue(job)
        if dropped:
            previous.complete()
        return job

    def goal_to_retune(self) -> TuneJob | None:
        """The latest ~/goal job if it has run or is running and was not cancelled: its posterior
        depended on the scene that just changed."""
        with self._cv:
            self._cv.notify_all()  # the tuning thread re-reads when background tuning is due
            goal = self._latest_goal
            return goal if goal is not None and goal.state is not JobState.QUEUED and not goal.cancel_requested else None

    def cancel(self, job: TuneJob) -> None:
        """Stop a job: a queued one is finished at once, a running one stops after its current step."""
        with self._cv:
            dropped = self._cancel_locked(job)
        if dropped:
            job.complete()

    def take(self, background_wait: Callable[[], float]) -> TuneJob | None:
        """Block until a job is queued (it is then running), or until background work is due
        (`background_wait()` says in how many seconds: 0 now) or the queue closes: None (`closed` says which)."""
        with self._cv:
            while not self._queue and not self._closed:
                due = background_wait()
                if due == 0:
                    break
                self._cv.wait(due)  # a scene edit may make it due: `goal_to_retune` notifies
            if self._closed:
                return None
            if not self._queue:
                self._background_stop.clear()
                return None
            job = self._queue.popleft()
            job.state = JobState.RUNNING
            self._running = job
            return job

    @property
    def closed(self) -> bool:
        return self._closed

    def done(self, job: TuneJob) -> None:
        with self._cv:
            self._running = None
        job.complete()

    def close(self) -> None:
        """Cancel every job; queued ones are finished here, the running one by the tuning thread."""
        with self._cv:
            self._closed = True
            pending = list(self._queue)
            self._queue.clear()
            for job in pending:
                job.request_cancel()
            if self._running is not None:
                self._running.request_cancel()
            self._cv.notify_all()
        for job in pending:
            job.complete()

    def _enqueue(self, job: TuneJob) -> None:
        if self._closed:
            raise InvalidInputError("the service is shutting down")
        job.state = JobState.QUEUED
        self._queue.append(job)
        self._background_stop.set()
        self._cv.notify_all()

    def _cancel_locked(self, job: TuneJob) -> bool:
        """Flag the job cancelled; True when it was still queued and has been taken out of the queue."""
        job.request_cancel()
        if job.state is JobState.QUEUED and job in self._queue:
            self._queue.remove(job)
            return True
        return False
