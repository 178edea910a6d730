"""ServiceLoop: services answered by one thread without an executor. A handler that returns at once
answers later from any thread; a blocking one waits in a pool, and a request that waited there is
budgeted from when it reached the process, not from when a thread got to it. ResponseLoop: the
clients' side."""

from __future__ import annotations

import os
import threading
import time

import pytest
import rclpy
from rclpy.context import Context
from rclpy.node import Node
from rclpy.qos import QoSProfile
from std_srvs.srv import SetBool, Trigger

from mace_ros.ros.response_loop import ResponseLoop
from mace_ros.ros.service_loop import ServiceLoop, arrival_time

pytestmark = pytest.mark.node

HOLD_S = 0.3


@pytest.fixture()
def context():
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(os.getpid() % 97 + 3))
    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


@pytest.fixture()
def caller(context):
    node = Node("loop_client", context=context)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(node)
    threading.Thread(target=executor.spin, daemon=True).start()
    yield node
    executor.shutdown()
    node.destroy_node()


@pytest.fixture()
def loop(context):
    """A server node's loop (one blocking thread), stopped and the node destroyed after the test."""
    server = Node("loop_server", context=context)
    serving = ServiceLoop(server, blocking_threads=1)
    yield serving
    serving.stop()
    server.destroy_node()


def _call(client, request, timeout_s: float = 10.0):
    done = threading.Event()
    future = client.call_async(request)
    future.add_done_callback(lambda _: done.set())
    assert done.wait(timeout_s), "no answer"
    return future.result()


def test_a_handler_that_returns_at_once_answers_later_from_another_thread(loop, caller):
    """Many requests in flight at once, none holding a thread: each is answered, by its own reply, in
    the order the answering threads finish, not the order of arrival."""

    def later(request, arrival, reply):
        delay = 0.2 if request.data else 0.0  # the first asked answers last
        threading.Timer(delay, lambda: reply(lambda: SetBool.Response(success=request.data, message=f"{arrival:.6f}"))).start()

    loop.serve(SetBool, "loop_later", later)
    loop.start()
    client = caller.create_client(SetBool, "loop_later", qos_profile=QoSProfile(depth=100))  # 19 answers come at once
    assert client.wait_for_service(timeout_sec=10)
    sent = time.monotonic()
    futures = [client.call_async(SetBool.Request(data=k == 0)) for k in range(20)]
    finished: list[int] = []
    for k, future in enumerate(futures):
        future.add_done_callback(lambda _, k=k: finished.append(k))
    deadline = time.monotonic() + 10
    while len(finished) < 20 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert sorted(finished) == list(range(20)) and finished[-1] == 0, finished
    assert [f.result().success for f in futures] == [True] + [False] * 19
    assert all(sent - 0.05 <= float(f.result().message) <= time.monotonic() for f in futures)


def test_a_request_that_waited_for_a_blocking_thread_is_stamped_when_it_arrived(loop, caller):
    seen: list[tuple[float, float]] = []  # (arrival, handler start)
    first_running = threading.Event()

    def serve(request, arrival):
        seen.append((arrival, time.monotonic()))
        if len(seen) == 1:  # the only blocking thread is held, so the second request waits for it
            first_running.set()
            time.sleep(HOLD_S)
        return Trigger.Response(success=True)

    loop.serve_blocking(Trigger, "loop_probe", serve)
    loop.start()
    probe = caller.create_client(Trigger, "loop_probe")
    assert probe.wait_for_service(timeout_sec=10)
    first = threading.Thread(target=lambda: _call(probe, Trigger.Request()))
    first.start()
    assert first_running.wait(10)
    sent = time.monotonic()
    assert _call(probe, Trigger.Request()).success
    first.join(10)
    arrival, started = seen[1]
    assert sent - 0.05 <= arrival <= started - 0.5 * HOLD_S  # stamped on arrival, served after the hold


def test_a_failing_handler_leaves_the_loop_serving(loop, caller):
    """A handler's bug costs its own request only (that caller times out); the next is answered."""

    def fragile(request, arrival, reply):
        if request.data:
            raise RuntimeError("a bug")
        reply(lambda: SetBool.Response(success=True))

    loop.serve(SetBool, "loop_fragile", fragile)
    loop.start()
    client = caller.create_client(SetBool, "loop_fragile")
    assert client.wait_for_service(timeout_sec=10)
    unanswered = client.call_async(SetBool.Request(data=True))
    assert _call(client, SetBool.Request(data=False)).success
    assert not unanswered.done()


def test_a_middleware_stamp_becomes_the_monotonic_instant_it_stands_for():
    now_ns, now = time.time_ns(), time.monotonic()
    assert abs(arrival_time(now_ns - 50_000_000) - (now - 0.05)) < 0.01
    before = time.monotonic()
    assert before <= arrival_time(0) <= time.monotonic()  # no stamp: now
    assert before <= arrival_time(time.time_ns() + 10**9) <= time.monotonic()  # from the future: now


def test_a_response_loop_completes_each_callers_future_and_skips_one_given_up(context, loop):
    """The client's side: responses taken by the loop's thread reach their callers' futures; a caller
    that gave up (its pending request removed) costs nothing, and the next call is answered."""
    loop.serve(SetBool, "loop_echo", lambda request, arrival, reply: reply(lambda: SetBool.Response(success=request.data)))
    loop.start()
    responses = ResponseLoop(context, "loop_responses")
    client = responses.create_client(SetBool, "loop_echo")
    responses.start()
    try:
        assert client.wait_for_service(timeout_sec=10)
        abandoned = client.call_async(SetBool.Request(data=True))
        client.remove_pending_request(abandoned)
        futures = [client.call_async(SetBool.Request(data=k % 2 == 0)) for k in range(30)]
        deadline = time.monotonic() + 10
        while not all(f.done() for f in futures) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert [f.result().success for f in futures] == [k % 2 == 0 for k in range(30)]
        assert not abandoned.done()
    finally:
        responses.stop()
