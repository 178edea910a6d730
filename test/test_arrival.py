"""ArrivalExecutor: a service callback learns when its request reached the process, so a request that
waited behind a busy executor is budgeted from its arrival, not from when a thread got to it."""

from __future__ import annotations

import os
import threading
import time

import pytest
import rclpy
from rclpy.context import Context
from rclpy.node import Node
from std_srvs.srv import Trigger

from mace_ros.ros.arrival import ArrivalExecutor, request_arrival

pytestmark = pytest.mark.node

HOLD_S = 0.3


@pytest.fixture()
def context():
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(os.getpid() % 97 + 3))
    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def test_a_request_that_waited_for_a_thread_is_stamped_when_it_arrived(context):
    server, client = Node("arrival_server", context=context), Node("arrival_client", context=context)
    seen: list[tuple[float, float]] = []  # (arrival, callback start)
    first_running = threading.Event()

    def serve(request, response):
        seen.append((request_arrival(), time.monotonic()))
        if len(seen) == 1:  # the only executor thread is held, so the second request waits in the queue
            first_running.set()
            time.sleep(HOLD_S)
        response.success = True
        return response

    server.create_service(Trigger, "arrival_probe", serve)
    executor = ArrivalExecutor(num_threads=1, context=context)
    executor.add_node(server)
    spinning = threading.Thread(target=executor.spin, daemon=True)
    spinning.start()
    caller = rclpy.executors.SingleThreadedExecutor(context=context)
    caller.add_node(client)
    threading.Thread(target=caller.spin, daemon=True).start()
    try:
        probe = client.create_client(Trigger, "arrival_probe")
        assert probe.wait_for_service(timeout_sec=10)
        futures = [probe.call_async(Trigger.Request())]
        assert first_running.wait(10)
        sent = time.monotonic()
        futures.append(probe.call_async(Trigger.Request()))
        done = threading.Event()
        futures[1].add_done_callback(lambda _: done.set())
        assert done.wait(10) and all(f.result().success for f in futures)
        arrival, started = seen[1]
        assert sent - 0.05 <= arrival <= started - 0.5 * HOLD_S  # stamped on arrival, served after the hold
    finally:
        executor.shutdown()
        caller.shutdown()
        server.destroy_node()
        client.destroy_node()


def test_outside_a_served_request_the_arrival_is_now():
    before = time.monotonic()
    assert before <= request_arrival() <= time.monotonic()
