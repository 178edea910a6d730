"""SpinningNode (IKClient's base): its background executor outlives rclpy's InvalidHandle race (an
entity destroyed from another thread while the executor built its wait set, ros2/rclpy#1142), which
once killed the test client's spin thread in CI and left every later call unanswered."""

from __future__ import annotations

import os

import pytest
from std_msgs.msg import String
from std_srvs.srv import Trigger

from mace_ros.ros.client import SpinningNode
from rclpy.exceptions import InvalidHandle

pytestmark = pytest.mark.node


def test_calls_are_answered_after_the_executor_met_a_destroyed_entity(monkeypatch):
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(os.getpid() % 97 + 3))
    node = SpinningNode("spinning_node_test")
    try:
        node.node.create_service(Trigger, "~/ping", lambda request, response: Trigger.Response(success=True))
        client = node.node.create_client(Trigger, "/spinning_node_test/ping")
        assert client.wait_for_service(timeout_sec=10)
        spin_once, raised = node.executor.spin_once, []

        def racing(timeout_sec=None):
            if len(raised) < 3:  # as rclpy raises it from wait_for_ready_callbacks
                raised.append(True)
                raise InvalidHandle("cannot use Destroyable because destruction was requested")
            spin_once(timeout_sec)

        monkeypatch.setattr(node.executor, "spin_once", racing)
        assert node.call(client, Trigger.Request(), timeout=10).success
        assert len(raised) == 3 and node._spin.is_alive()
        publisher = node.node.create_publisher(String, "~/gone", 1)  # a real destroy while spinning
        node.node.destroy_publisher(publisher)
        assert node.call(client, Trigger.Request(), timeout=10).success
    finally:
        node.close()
    assert not node._spin.is_alive()
