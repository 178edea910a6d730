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
from typing import Any

from rclpy.client import Client
from rclpy.context import Context
from rclpy.qos import QoSProfile

from mace_ros.ros.service_loop import WaitLoop, unspun_node

log = logging.getLogger(__name__)

RESPONSE_QUEUE = 100  # responses kept for a client until this loop takes them (rclpy's default: 10)


class ResponseLoop(WaitLoop):
    """Clients made by `create_client` (all before `start`) on a node of their own that no executor spins."""

    def __init__(self, context: Context, node_name: str):
        super().__init__(context, f"{node_name}-responses")
        self.node = unspun_node(node_name, context)
        self._clients: list[Client] = []

    def create_client(self, srv_type: Any, name: str) -> Client:
        assert not self._thread.is_alive(), "clients are made before the loop starts"
        client = self.node.create_client(srv_type, name, qos_profile=QoSProfile(depth=RESPONSE_QUEUE))
        self._clients.append(client)
        return client

    def stop(self) -> None:
        """Stop taking responses and destroy the node (its clients with it)."""
        self._end_thread()
        self._wake.destroy()
        self.node.destroy_node()

    # ---- the loop's thread ----------------------------------------------------------------------
    def _waited_on(self) -> tuple[list[Any], list[Any]]:
        return [], self._clients

    def _woken(self, wait_set: Any) -> None:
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
