"""One solver thread fed by an earliest-deadline-first queue.

Why one thread: on two cores, solves running in many executor threads fight over the interpreter
lock; each gets a sliver of compute for its wall-clock budget, none converges, and all overrun their
deadlines. Here requests wait in a heap ordered by deadline and a single worker steps a batching
solver: before each step it hands over the waiting requests, earliest first, while fewer than
`max_batch` are being solved; the step answers those that are done. Whether a request can still be
served is the solver's to judge (it knows what its stages cost); a request still waiting here when
its deadline comes is answered by a second, mostly sleeping thread, never late.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

log = logging.getLogger(__name__)


class Ticket:
    """One request in the queue: its payload, absolute deadline (`time.monotonic()`) and, once done, its outcome."""

    def __init__(self, payload: Any, deadline: float, weight: float = 1.0):
        self.payload = payload
        self.deadline = deadline
        self.weight = weight  # of a place in the solver (see `DeadlineScheduler.submit_many`)
        self.submitted = time.monotonic()
        self.outcome: Any = None
        self._done = threading.Event()
        self._lock = threading.Lock()
        self._callbacks: list[Callable[[Any], None]] = []

    def finish(self, outcome: Any) -> bool:
        """Record the outcome and run the done callbacks in this thread; later calls are ignored."""
        with self._lock:
            if self._done.is_set():
                return False
            self.outcome = outcome
            self._done.set()
            callbacks, self._callbacks = self._callbacks, []
        for callback in callbacks:
            _call(callback, outcome)
        return True

    def add_done_callback(self, callback: Callable[[Any], None]) -> None:
        """`callback(outcome)` from the thread that finishes the ticket, or at once if it is done."""
        with self._lock:
            if not self._done.is_set():
                self._callbacks.append(callback)
                return
        _call(callback, self.outcome)

    def done(self) -> bool:
        return self._done.is_set()

    def wait(self, timeout: float | None = None) -> Any:
        """The outcome; raises TimeoutError if it is not there within `timeout` seconds."""
        if not self._done.wait(timeout):
            raise TimeoutError("the request was not answered in time")
        return self.outcome


def _call(callback: Callable[[Any], None], outcome: Any) -> None:
    try:
        callback(outcome)
    except Exception:  # one failing listener must not stop the others or the worker
        log.exception("a request's done callback failed")


class DeadlineScheduler:
    """Earliest deadline first, one worker.

    `step(arrived)` takes the newly started tickets, runs one solver step over every ticket in progress,
    finishes those that are done and returns how many are still in progress; `expire(ticket, cause)`
    is the outcome of a ticket whose deadline came while it waited to start.
    """

    def __init__(
        self,
        step: Callable[[Sequence[Ticket]], int],
        expire: Callable[[Ticket, str], Any],
        max_batch: int = 1,
        name: str = "mace-solver",
        on_submit: Callable[[], None] | None = None,
    ):
        """`on_submit()` is called after each submission: a `step` that waits (for a solver process's
        answers) returns at once and the request starts without waiting out that wait."""
        if max_batch < 1:
            raise ValueError("max_batch must be >= 1")
        self._step, self._expire, self._on_submit = step, expire, on_submit
        self.max_batch = max_batch
        self._heap: list[tuple[float, int, Ticket]] = []
        self._order = itertools.count()
        self._cv = threading.Condition()
        self._running = 0
        self._closed = False
        self._threads = [
            threading.Thread(target=self._work, name=name, daemon=True),
            threading.Thread(target=self._reap, name=f"{name}-deadlines", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    def submit(self, payload: Any, deadline: float) -> Ticket:
        return self.submit_many([(payload, deadline)])[0]

    def submit_many(self, entries: Sequence[tuple[Any, float]], weight: float = 1.0) -> list[Ticket]:
        """Queue (payload, deadline) pairs together: the worker wakes once and takes them in one
        step, not once per entry (a 1,000-goal batch queued one by one woke it a thousand times).
        Each takes `weight` of one of the `max_batch` places: less for small entries (a batch's goals,
        whose candidates the solver draws many at a time while they wait for rows)."""
        if not weight > 0:
            raise ValueError("weight must be positive")
        tickets = [Ticket(payload, deadline, weight) for payload, deadline in entries]
        with self._cv:
            closed = self._closed
            if not closed:
                for ticket in tickets:
                    heapq.heappush(self._heap, (ticket.deadline, next(self._order), ticket))
                self._cv.notify_all()
        if closed:
            for ticket in tickets:
                ticket.finish(self._expire(ticket, "the server is shutting down"))
        elif self._on_submit is not None:
            self._on_submit()
        return tickets

    @property
    def busy(self) -> bool:
        """Requests are waiting or being solved."""
        with self._cv:
            return bool(self._heap) or self._running > 0

    def wait_idle(self, stop: threading.Event | None = None, timeout: float | None = None) -> bool:
        """Block while requests wait or run (background work yields to them); False if `stop` or `timeout` ended it."""
        end = None if timeout is None else time.monotonic() + timeout
        with self._cv:
            while self._heap or self._running:
                if (stop is not None and stop.is_set()) or self._closed:
                    return False
                left = 0.05 if end is None else min(0.05, end - time.monotonic())
                if left <= 0:
                    return False
                self._cv.wait(left)  # woken when a batch ends; the timeout re-checks `stop`
        return True

    @staticmethod
    def _cause(ticket: Ticket, now: float) -> str:
        return f"overloaded: waited {(now - ticket.submitted) * 1000:.0f} ms for a place in the solver, until its deadline"

    def _work(self) -> None:
        in_progress = 0
        started: list[Ticket] = []  # handed to the step, not yet finished: the places they hold
        while True:
            with self._cv:
                while not self._heap and not in_progress and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                now = time.monotonic()
                arrived, late = [], []
                started = [t for t in started if not t.done()]
                load = sum(t.weight for t in started)
                while self._heap and load < self.max_batch:
                    ticket = heapq.heappop(self._heap)[2]
                    if now >= ticket.deadline:
                        late.append(ticket)
                    else:
                        arrived.append(ticket)
                        load += ticket.weight
                started += arrived
                causes = [self._cause(t, now) for t in late]
                self._running = in_progress + len(arrived)
            for ticket, cause in zip(late, causes):
                ticket.finish(self._expire(ticket, cause))
            try:
                in_progress = self._step(arrived)
            except Exception as error:  # a bug in one step must not take the worker down
                log.exception("solve failed")
                for ticket in arrived:
                    ticket.finish(self._expire(ticket, f"internal error: {type(error).__name__}: {error}"))
                in_progress = 0
            finally:
                with self._cv:
                    self._running = in_progress
                    if not in_progress and not self._heap:
                        self._cv.notify_all()  # idle: background work waiting in `wait_idle` may go on

    def _reap(self) -> None:
        """Answer queued tickets whose deadline came; sleep until the next one's."""
        while True:
            with self._cv:
                if self._closed:
                    return
                now = time.monotonic()
                expired = []
                while self._heap and now >= self._heap[0][2].deadline:
                    expired.append(heapq.heappop(self._heap)[2])
                causes = [self._cause(t, now) for t in expired]
                if not expired:
                    wake = self._heap[0][2].deadline - now if self._heap else None
                    self._cv.wait(wake)
                    continue
            for ticket, cause in zip(expired, causes):
                ticket.finish(self._expire(ticket, cause))

    def close(self) -> None:
        """Answer what is queued (the server is going away) and stop both threads."""
        with self._cv:
            self._closed = True
            pending = [entry[2] for entry in self._heap]
            self._heap.clear()
            self._cv.notify_all()
        for ticket in pending:
            ticket.finish(self._expire(ticket, "the server is shutting down"))
        for thread in self._threads:
            thread.join(timeout=5)
