"""Service clients whose responses one thread of their own takes, not an rclpy executor: the client's
side of `ServiceLoop`.

Why: an executor's path from a response to the caller (its wait set rebuilt in Python from every
entity of its node, a task handed to its thread pool, then the future) costs a compute_ik round trip
about as much as the server's own executor did. Here one thread waits on the clients' handles, takes
each response and completes the future that `Client.call_async` returned; a caller waiting on it
wakes at once.
"""

from __future__ import annotations

import logging
import threading
from contextlib import ExitStack
from typing import Any

from rclpy.client import Client
from rclpy.context import Context
from rclpy.guard_condition import GuardCondition
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile

log = logging.getLogger(__name__)

RESPONSE_QUEUE = 100  # responses kept for a client until this loop takes them (rclpy's default: 10)


class ResponseLoop:
    """Clients made by `create_client` (all before `start`) on a node of their own that no executor spins."""

    def __init__(self, context: Context, node_name: str):
        self.node = Node(node_name, context=context, start_parameter_services=False,
                         parameter_overrides=[Parameter("start_type_description_service", value=False)])
        self._clients: list[Client] = []
        self._wake = GuardCondition(None, None, context=context)
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=f"{node_name}-responses", daemon=True)
        context.on_shutdown(self._on_shutdown)

    def create_client(self, srv_type: Any, name: str) -> Client:
        assert not self._thread.is_alive(), "clients are made before the loop starts"
        client = self.node.create_client(srv_type, name, qos_profile=QoSProfile(depth=RESPONSE_QUEUE))
        self._clients.append(client)
        return client

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        """Stop taking responses and destroy the node (its clients with it)."""
        self._on_shutdown()
        if self._thread.is_alive():
            self._thread.join(timeout=10)
        self._wake.destroy()
        self.node.destroy_node()

    def _on_shutdown(self) -> None:
        self._stopping = True
        try:
            self._wake.trigger()
        except _rclpy.InvalidHandle:  # stopped already
            pass

    def _run(self) -> None:
        context = self.node.context
        with ExitStack() as handles:  # held while the loop runs: the middleware objects cannot go away under it
            handles.enter_context(context.handle)
            for client in self._clients:
                handles.enter_context(client.handle)
            handles.enter_context(self._wake.handle)
            wait_set = _rclpy.WaitSet(0, 1, 0, len(self._clients), 0, 0, context.handle)
            while not self._stopping and context.ok():
                wait_set.clear_entities()
                for client in self._clients:
                    wait_set.add_client(client.handle)
                wait_set.add_guard_condition(self._wake.handle)
                wait_set.wait(-1)
                ready = wait_set.get_ready_entities("client")
                for client in self._clients:
                    if client.handle.pointer in ready:
                        self._take(client)

    @staticmethod
    def _take(client: Client) -> None:
        """Every response waiting for `client`, each to its caller's future (none: the caller gave up)."""
        while True:
            header, response = client.handle.take_response(client.srv_type.Response)
            if header is None:
                return
            try:
                future = client.get_pending_request(header.request_id.sequence_number)
            except KeyError:  # the caller timed out and removed it
                continue
            try:
                future.set_result(response)
            except Exception:  # a done callback's bug must not stop the loop
                log.exception("a response's done callback failed")
