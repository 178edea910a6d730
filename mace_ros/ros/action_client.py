"""rclpy's ActionClient with the upstream fix for a dropped goal response (ros2/rclpy#1519), which
the rclpy of the Jazzy wheels does not have yet."""

from __future__ import annotations

import threading

from rclpy.action import ActionClient


class LockedActionClient(ActionClient):
    """rclpy 7.1's ActionClient drops a response that its executor takes between the request being
    sent and registered (ros2/rclpy#1123, fixed upstream in #1519 by a lock across both): a tune's
    result then never comes (seen once every few `bench load` runs). The same lock here: a response
    is looked up only once no request is half-sent."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._sending = threading.Lock()

    def send_goal_async(self, *args, **kwargs):
        with self._sending:
            return super().send_goal_async(*args, **kwargs)

    def _cancel_goal_async(self, *args, **kwargs):
        with self._sending:
            return super()._cancel_goal_async(*args, **kwargs)

    def _get_result_async(self, *args, **kwargs):
        with self._sending:
            return super()._get_result_async(*args, **kwargs)

    async def execute(self, taken_data):
        with self._sending:
            pass  # a request being sent is registered by now
        await super().execute(taken_data)
