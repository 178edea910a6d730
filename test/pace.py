"""How fast this machine is right now, measured beside the test, so that timeouts and margins in
tests scale with it: the same test then asks the same of a quiet fast core and of a slow, busy one.

A test states what it checks in those units (a timeout of a few answers' worth; a lateness bound of
the reply margin plus what the machine itself stalled), never as a wall-clock threshold."""

from __future__ import annotations

import statistics
import threading
import time
from collections.abc import Callable


def one_answer_s(call: Callable[[], object], times: int = 3) -> float:
    """The median wall time of `call` (one request that asks for a single answer), over `times` calls."""
    durations = []
    for _ in range(times):
        started = time.monotonic()
        call()
        durations.append(time.monotonic() - started)
    return statistics.median(durations)


class StallProbe:
    """The longest a thread of this process overslept a 1 ms sleep while the probe ran: how late the
    machine itself (other work preempting this process) made any thread here. A reply-time bound in a
    test allows this much beyond the bound clients are promised: on a quiet machine it is about a
    millisecond, so the bound stays as strict as the promise."""

    def __init__(self, period_s: float = 0.001):
        self.period_s, self.worst_s = period_s, 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            started = time.monotonic()
            time.sleep(self.period_s)
            self.worst_s = max(self.worst_s, time.monotonic() - started - self.period_s)

    def __enter__(self) -> StallProbe:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
