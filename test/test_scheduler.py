"""The deadline scheduler alone (no solver): earliest deadline first, expiry on time, batches, idleness."""

from __future__ import annotations

import threading
import time

import pytest

from mace_ros.service.scheduler import DeadlineScheduler, Ticket


class Recorder:
    """A `step` that finishes what arrives in one go, records the order of payloads and holds the
    worker while `gate` is closed."""

    def __init__(self):
        self.order: list = []
        self.batches: list[list] = []
        self.gate = threading.Event()
        self.gate.set()
        self.entered = threading.Event()  # set once a step holds the worker

    def run(self, batch):
        self.batches.append([t.payload for t in batch])
        self.entered.set()
        self.gate.wait(5)
        for ticket in batch:
            self.order.append(ticket.payload)
            ticket.finish(("done", ticket.payload, time.monotonic()))
        return 0


def expire(ticket: Ticket, cause: str):
    return ("expired", cause, time.monotonic())


@pytest.fixture()
def recorder():
    return Recorder()


def make(recorder, **kwargs) -> DeadlineScheduler:
    return DeadlineScheduler(recorder.run, expire, **kwargs)


def test_earliest_deadline_runs_first(recorder):
    s = make(recorder)
    try:
        recorder.gate.clear()
        now = time.monotonic()
        blocker = s.submit("blocker", now + 5)
        assert recorder.entered.wait(5)  # the worker holds the blocker
        tickets = [s.submit(name, now + offset) for name, offset in (("late", 3.0), ("soon", 1.0), ("middle", 2.0))]
        recorder.gate.set()
        for t in [blocker, *tickets]:
            assert t.wait(5)[0] == "done"
        assert recorder.order == ["blocker", "soon", "middle", "late"]
    finally:
        s.close()


def test_a_request_that_waits_until_its_deadline_is_answered_then_and_never_reaches_the_solver(recorder):
    s = make(recorder)
    try:
        recorder.gate.clear()
        s.submit("blocker", time.monotonic() + 10)
        assert recorder.entered.wait(5)
        starved = s.submit("starved", time.monotonic() + 0.1)
        kind, cause, at = starved.wait(5)
        assert kind == "expired" and "overloaded" in cause and "until its deadline" in cause
        assert at >= starved.deadline, "answered before its deadline came"
        assert "starved" not in recorder.order
        recorder.gate.set()
    finally:
        s.close()


def test_already_late_requests_never_reach_the_solver(recorder):
    s = make(recorder)
    try:
        t = s.submit("late", time.monotonic() - 0.01)
        assert t.wait(2)[0] == "expired"
        assert recorder.order == []
    finally:
        s.close()


def test_batches_take_the_earliest_waiting_requests(recorder):
    s = make(recorder, max_batch=2)
    try:
        recorder.gate.clear()
        now = time.monotonic()
        s.submit("blocker", now + 5)
        assert recorder.entered.wait(5)
        tickets = [s.submit(name, now + offset) for name, offset in (("c", 3.0), ("a", 1.0), ("b", 2.0))]
        recorder.gate.set()
        for t in tickets:
            t.wait(5)
        assert recorder.batches == [["blocker"], ["a", "b"], ["c"]]
    finally:
        s.close()


def test_wait_idle_blocks_while_requests_wait_or_run(recorder):
    s = make(recorder)
    try:
        assert s.wait_idle(timeout=0.1) and not s.busy
        recorder.gate.clear()
        s.submit("work", time.monotonic() + 5)
        assert recorder.entered.wait(5)
        assert s.busy
        assert not s.wait_idle(timeout=0.1)
        stop = threading.Event()
        stop.set()
        assert not s.wait_idle(stop)
        threading.Timer(0.1, recorder.gate.set).start()
        assert s.wait_idle(timeout=5)
        assert recorder.order == ["work"], "idle only once the work is done"
    finally:
        s.close()


def test_a_failing_run_answers_its_batch_and_the_worker_lives():
    calls = []

    def run(batch):
        calls.append(len(batch))
        if len(calls) == 1:
            raise RuntimeError("boom")
        for t in batch:
            t.finish("ok")
        return 0

    s = DeadlineScheduler(run, lambda t, cause: cause)
    try:
        first = s.submit("x", time.monotonic() + 5)
        assert "internal error: RuntimeError: boom" in first.wait(5)
        assert s.submit("y", time.monotonic() + 5).wait(5) == "ok"
    finally:
        s.close()


def test_done_callbacks_run_once_even_when_added_late(recorder):
    s = make(recorder)
    try:
        t = s.submit("x", time.monotonic() + 5)
        seen = []
        t.add_done_callback(seen.append)
        t.wait(5)
        t.add_done_callback(seen.append)
        assert len(seen) == 2 and seen[0] is seen[1]
        assert not t.finish("again") and t.outcome is seen[0]
    finally:
        s.close()


def test_close_answers_what_waits():
    entered = threading.Event()
    s = DeadlineScheduler(lambda batch: entered.set() or time.sleep(0.2) or 0, lambda t, cause: cause)
    s.submit("running", time.monotonic() + 5)
    assert entered.wait(5)
    queued = s.submit("queued", time.monotonic() + 5)
    s.close()
    assert queued.wait(1) == "the server is shutting down"


def test_requests_join_a_solve_in_progress_between_steps():
    """Continuous batching: a request arriving while another is being solved starts at the next step,
    not after the first is answered, and each is answered as soon as its own work is done."""
    work: dict[Ticket, int] = {}
    steps: list[list] = []
    first_step = threading.Event()

    def step(arrived):
        first_step.set()
        for ticket in arrived:
            work[ticket] = 3 if ticket.payload == "long" else 1  # steps each needs
        steps.append(sorted(t.payload for t in work))
        time.sleep(0.02)
        for ticket in list(work):
            work[ticket] -= 1
            if work[ticket] == 0:
                ticket.finish(("done", time.monotonic()))
                del work[ticket]
        return len(work)

    s = DeadlineScheduler(step, expire, max_batch=4)
    try:
        long = s.submit("long", time.monotonic() + 5)
        assert first_step.wait(5)  # inside the long request's first step
        short = s.submit("short", time.monotonic() + 5)
        short_done, long_done = short.wait(5)[1], long.wait(5)[1]
        assert short_done < long_done
        assert ["long", "short"] in steps  # both in one step: the short one joined mid-solve
    finally:
        s.close()


def test_entries_queued_together_start_together_in_deadline_order(recorder):
    """A batch's goals queued in one call reach the solver in one step (up to max_batch), earliest
    deadline first, each with its own ticket; one queued after a close is answered at once."""
    s = make(recorder, max_batch=8)
    try:
        now = time.monotonic()
        tickets = s.submit_many([(k, now + 5 - 0.1 * k) for k in range(12)])
        for t in tickets:
            assert t.wait(5)[0] == "done"
        assert recorder.batches == [list(range(11, 3, -1)), [3, 2, 1, 0]]
        assert [t.outcome[1] for t in tickets] == list(range(12))
    finally:
        s.close()
    late = s.submit_many([("after", time.monotonic() + 5)])
    assert late[0].done() and late[0].outcome[0] == "expired"


def test_light_entries_take_a_share_of_a_place(recorder):
    """Entries queued with a weight of a quarter (a batch's goals) fill `max_batch` places four to a
    place; a weight that is not positive is refused."""
    s = make(recorder, max_batch=8)
    try:
        now = time.monotonic()
        tickets = s.submit_many([(k, now + 5 - 0.01 * k) for k in range(40)], weight=0.25)
        for t in tickets:
            assert t.wait(5)[0] == "done"
        assert [len(batch) for batch in recorder.batches] == [32, 8]
        with pytest.raises(ValueError):
            s.submit_many([("none", now + 5)], weight=0.0)
    finally:
        s.close()
