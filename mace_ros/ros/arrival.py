"""When a service request reached this process, not when an executor thread got to it.

A client's timeout runs from when it sent the request. Under load a request can wait tens of
milliseconds in the middleware queue before a busy executor takes it; a budget that starts at the
callback then hands the solver time the client no longer has, and the answer arrives late. The
middleware stamps each request when it receives it (`rmw_service_info_t.received_timestamp`, this
machine's clock, so a client's clock skew cannot enter); this executor passes that instant to the
callback's thread.
"""

from __future__ import annotations

import threading
import time

from rclpy.executors import MultiThreadedExecutor, await_or_execute
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

_current = threading.local()


def request_arrival() -> float:
    """`time.monotonic()` when the request this thread serves was received (now, outside a callback
    run by `ArrivalExecutor` or when the middleware gave no stamp)."""
    return getattr(_current, "arrival", None) or time.monotonic()


def _arrival(received_ns: int) -> float | None:
    """The monotonic instant of a middleware stamp (system clock, ns); None for a missing or future one."""
    if received_ns <= 0:
        return None
    waited_s = (time.time_ns() - received_ns) * 1e-9
    return time.monotonic() - waited_s if waited_s >= 0.0 else None


class ArrivalExecutor(MultiThreadedExecutor):
    """A MultiThreadedExecutor whose service callbacks can ask `request_arrival()`.

    It replaces rclpy's `_take_service` (Jazzy's, same steps) to keep the request header's stamp."""

    def _take_service(self, srv):
        try:
            with srv.handle:
                request, header = srv.handle.service_take_request(srv.srv_type.Request)
        except _rclpy.InvalidHandle:  # the service was destroyed meanwhile: nothing to serve
            return None

        async def _execute():
            if header is None:
                return
            _current.arrival = _arrival(header.received_timestamp)
            try:
                response = await await_or_execute(srv.callback, request, srv.srv_type.Response())
            finally:
                _current.arrival = None
            srv.send_response(response, header)
        return _execute
