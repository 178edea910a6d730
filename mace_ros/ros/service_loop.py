"""IK requests taken and answered by one thread of their own, not by an rclpy executor.

Why: an executor rebuilds its wait set in Python on every wake, runs each callback as a task handed
to a thread pool, and holds one of its threads for as long as a request waits for its answer. A
compute_ik request paid ~1.1 ms from the middleware to its callback that way, and the node's
interpreter lock spent a sixth of its time in the executor's loop at 380 answers/s. Here one thread
waits on the services' handles (a wait set built once), takes each request with the time the
middleware received it, and gives it to its handler:

- a handler that does not block (`serve`) returns at once and answers later, from any thread, through
  the `Reply` it was given: the reply's message is built and sent by this thread, woken by a guard
  condition;
- a handler that blocks until it has its answer (`serve_blocking`: a batch of goals, samples) runs in a
  pool of `blocking_threads`; more such requests wait there, stamped.

A client's timeout runs from when it sent the request, so the budget starts at the middleware's stamp
(`rmw_service_info_t.received_timestamp`, this machine's clock), not at the handler.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from typing import Any

from rclpy.context import Context
from rclpy.guard_condition import GuardCondition
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile

log = logging.getLogger(__name__)

# Requests the middleware keeps for a service until this loop takes them: rclpy's default (10) drops the
# oldest of a burst from many clients before any thread could take them.
REQUEST_QUEUE = 100
Reply = Callable[[Callable[[], Any]], None]  # reply(build): this loop's thread sends build()'s response
Handler = Callable[[Any, float, Reply], None]  # (request, arrival, reply), returns at once
BlockingHandler = Callable[[Any, float], Any]  # (request, arrival) -> response


def arrival_time(received_ns: int) -> float:
    """`time.monotonic()` when the middleware received a request (its stamp: system clock, ns); now for a
    missing stamp or one from the future (a clock step)."""
    now = time.monotonic()
    if received_ns <= 0:
        return now
    waited_s = (time.time_ns() - received_ns) * 1e-9
    return now - waited_s if waited_s >= 0.0 else now


def unspun_node(name: str, context: Context, namespace: str | None = None) -> Node:
    """A node for a loop's services or clients, which no executor spins: without the parameter and
    type-description services it would otherwise offer, since nothing would answer them."""
    return Node(name, context=context, namespace=namespace, start_parameter_services=False,
                parameter_overrides=[Parameter("start_type_description_service", value=False)])


class WaitLoop:
    """A thread of its own waiting on services' or clients' handles (one wait set, built once), woken by
    a guard condition to stop or for work other threads hand it. `ServiceLoop` and
    `response_loop.ResponseLoop` are its two kinds: they say what it waits on and what it does when woken."""

    def __init__(self, context: Context, thread_name: str):
        self._context = context
        self._wake = GuardCondition(None, None, context=context)
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=thread_name, daemon=True)
        context.on_shutdown(self._on_shutdown)

    def start(self) -> None:
        self._thread.start()

    def _end_thread(self) -> None:
        """Stop the thread and wait for it: then the handles it held may be destroyed."""
        self._on_shutdown()
        if self._thread.is_alive():
            self._thread.join(timeout=10)

    def _on_shutdown(self) -> None:
        self._stopping = True
        try:
            self._wake.trigger()
        except _rclpy.InvalidHandle:  # stopped already
            pass

    def _waited_on(self) -> tuple[list[Any], list[Any]]:
        """The (services, clients) the thread waits on."""
        raise NotImplementedError

    def _woken(self, wait_set: Any) -> None:
        """What the thread does each time its wait returns."""
        raise NotImplementedError

    def _run(self) -> None:
        services, clients = self._waited_on()
        with ExitStack() as handles:  # held while the loop runs: the middleware objects cannot go away under it
            handles.enter_context(self._context.handle)
            for entity in (*services, *clients):
                handles.enter_context(entity.handle)
            handles.enter_context(self._wake.handle)
            wait_set = _rclpy.WaitSet(0, 1, 0, len(clients), len(services), 0, self._context.handle)
            while not self._stopping and self._context.ok():
                wait_set.clear_entities()
                for service in services:
                    wait_set.add_service(service.handle)
                for client in clients:
                    wait_set.add_client(client.handle)
                wait_set.add_guard_condition(self._wake.handle)
                wait_set.wait(-1)
                self._woken(wait_set)


class ServiceLoop(WaitLoop):
    """The services of one node, served by one thread (see the module's docstring). No executor may
    spin `node`: it would take the same requests."""

    def __init__(self, node: Node, blocking_threads: int):
        super().__init__(node.context, "mace-ik-requests")
        self._node = node
        self._services: list[tuple[Any, Callable[[Any, Any], None]]] = []  # (rclpy Service, dispatch)
        self._replies: collections.deque[tuple[Any, Any, Callable[[], Any]]] = collections.deque()  # (service, header, build)
        self._blocking = ThreadPoolExecutor(blocking_threads, thread_name_prefix="mace-ik-blocking")

    def serve(self, srv_type: Any, name: str, handler: Handler) -> None:
        """Answer `name` with `handler(request, arrival, reply)`, which must not block."""
        service = self._create(srv_type, name)
        self._services.append((service, lambda request, header: handler(request, arrival_time(header.received_timestamp),
                                                                         self._reply_to(service, header))))

    def serve_blocking(self, srv_type: Any, name: str, handler: BlockingHandler) -> None:
        """Answer `name` with `handler(request, arrival)`'s response, computed in the blocking pool."""
        def dispatch(request: Any, header: Any) -> None:
            arrival, reply = arrival_time(header.received_timestamp), self._reply_to(service, header)

            def answer() -> None:
                try:
                    response = handler(request, arrival)
                except Exception:  # the handler's bug: this request goes unanswered, the pool serves the others
                    log.exception("an IK request's handler failed")
                    return
                reply(lambda: response)
            self._blocking.submit(answer)

        service = self._create(srv_type, name)
        self._services.append((service, dispatch))

    def stop(self) -> None:
        """Stop taking requests (those in the blocking pool finish first); then the node may be destroyed."""
        self._end_thread()
        self._blocking.shutdown(wait=True, cancel_futures=True)
        self._send_replies()
        self._wake.destroy()

    def _create(self, srv_type: Any, name: str) -> Any:
        assert not self._thread.is_alive(), "services are made before the loop starts"
        # The callback is never called: no executor takes this node's requests.
        return self._node.create_service(srv_type, name, lambda request, response: response, qos_profile=QoSProfile(depth=REQUEST_QUEUE))

    def _reply_to(self, service: Any, header: Any) -> Reply:
        def reply(build: Callable[[], Any]) -> None:
            self._replies.append((service, header, build))
            self._wake.trigger()
        return reply

    # ---- the loop's thread ----------------------------------------------------------------------
    def _waited_on(self) -> tuple[list[Any], list[Any]]:
        return [service for service, _ in self._services], []

    def _woken(self, wait_set: Any) -> None:
        self._send_replies()
        ready = wait_set.get_ready_entities("service")
        for service, dispatch in self._services:
            if service.handle.pointer in ready:
                self._take(service, dispatch)

    def _take(self, service: Any, dispatch: Callable[[Any, Any], None]) -> None:
        """Every request waiting on `service`, each to its handler; the answers that came meanwhile are sent
        between them (a burst of requests does not hold back the answers of those before it)."""
        while True:
            request, header = service.handle.service_take_request(service.srv_type.Request)
            if header is None:
                return
            try:
                dispatch(request, header)
            except Exception:  # a handler's bug must not stop the loop: that request goes unanswered, the others do not
                log.exception("an IK request's handler failed")
            self._send_replies()

    def _send_replies(self) -> None:
        while self._replies:
            service, header, build = self._replies.popleft()
            try:
                service.send_response(build(), header)
            except Exception:  # the client may be gone; the loop serves the others
                log.exception("an IK reply could not be built or sent")
