"""The node takes its robot from the system, as MoveIt nodes do: the URDF that robot_state_publisher
publishes on /robot_description (latched) and the SRDF as the robot_description_semantic parameter.
Answers are judged by the independent oracle on the official description."""

from __future__ import annotations

import os
import subprocess

import numpy as np
import pytest
import yaml
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

from bench.oracle import Oracle, arm_config, xarm7
from bench.server import ServerProcess
from mace_ros.paths import executable
from mace_ros.ros.client import IKClient, SpinningNode
from mace_ros.world.robot import example_robot_data_share
from moveit_msgs.msg import MoveItErrorCodes

pytestmark = [pytest.mark.node, pytest.mark.timeout(300)]

ROBOTS = example_robot_data_share() / "example-robot-data" / "robots"


class DescriptionPublisher(SpinningNode):
    """What robot_state_publisher does with the URDF: a latched std_msgs/String on /robot_description."""

    def __init__(self, urdf: str):
        super().__init__("robot_state_publisher")
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.node.create_publisher(String, "/robot_description", latched).publish(String(data=urdf))


def test_the_node_serves_the_robot_the_system_publishes(tmp_path):
    domain = os.getpid() % 50 + 51  # a domain of its own: no other test's /robot_description
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(domain))
    publisher = DescriptionPublisher((ROBOTS / "panda_description/urdf/panda.urdf").read_text())
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"/**": {"ros__parameters": {
        "robot_description_semantic": (ROBOTS / "panda_description/srdf/panda.srdf").read_text(),
        "tip_link": "panda_hand", "position_only_ik": True}}}))
    proc = ServerProcess(["--ros-args", "--params-file", str(params)], domain_id=domain)
    try:
        client = IKClient(timeout=90)
        try:
            oracle = Oracle(finger_opening=0.0)  # off-chain joints (the fingers) are held at 0 when the robot comes from a description
            rng = np.random.default_rng(3)
            answered = 0
            for _ in range(5):
                q = rng.uniform(oracle.lower, oracle.upper)
                if oracle.collides(q):
                    continue
                goal = oracle.fk(q)
                response = client.compute_ik(goal.tolist(), timeout=1.0, group_name="arm")
                assert response.error_code.val == MoveItErrorCodes.SUCCESS, response.error_code.message
                assert oracle.valid(arm_config(response.solution.joint_state), goal)
                answered += 1
            assert answered >= 1
            wrong = client.compute_ik(goal.tolist(), timeout=1.0, group_name="panda_arm")  # the SRDF's group is "arm"
            assert wrong.error_code.val == MoveItErrorCodes.INVALID_GROUP_NAME
        finally:
            client.close()
    finally:
        log = proc.stop()
        publisher.close()
    assert "robot from /robot_description" in log, log


def test_a_third_arm_goes_the_whole_way_from_its_description(tmp_path):
    """The xArm7 (example-robot-data), which the project ships nothing for: data and a prior from its
    URDF and SRDF with the CLI (a short run on a small set), the node started for it from the
    description parameters, every answer judged by the oracle on its official meshes."""
    robot = xarm7()
    chain = ["--urdf", str(robot.urdf), "--srdf", str(robot.srdf), "--base-link", "link_base", "--tip-link", "link_eef"]
    mace_ros = str(executable("mace-ros"))
    data, prior = tmp_path / "xarm7.npz", tmp_path / "xarm7_prior.pt"
    subprocess.run([mace_ros, "gen-data", "--n", "20000", "--workers", "1", *chain, "--out", str(data)], check=True, timeout=300)
    subprocess.run([mace_ros, "train-prior", "--data", str(data), *chain, "--out", str(prior), "--epochs", "3",
                    "--batch-size", "512", "--threads", "1"], check=True, timeout=300)
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"/**": {"ros__parameters": {
        "robot_description": robot.urdf.read_text(), "robot_description_semantic": robot.srdf.read_text(),
        "base_link": "link_base", "tip_link": "link_eef", "prior_checkpoint": str(prior), "position_only_ik": True}}}))
    proc = ServerProcess(["--ros-args", "--params-file", str(params)])
    try:
        client = IKClient(timeout=120)
        try:
            oracle = Oracle(robot=robot)
            rng = np.random.default_rng(5)
            answered = 0
            while answered < 4:
                q = rng.uniform(oracle.lower, oracle.upper)
                goal = oracle.fk(q)
                if oracle.collides(q) or goal[2] < 0.1:
                    continue
                response = client.compute_ik(goal.tolist(), timeout=2.0)
                assert response.error_code.val == MoveItErrorCodes.SUCCESS, response.error_code.message
                assert list(response.solution.joint_state.name) == list(robot.arm_joints)
                assert oracle.valid(arm_config(response.solution.joint_state, robot.arm_joints), goal)
                answered += 1
        finally:
            client.close()
    finally:
        log = proc.stop()
    assert "UF_ROBOT link_base->link_eef" in log, log  # the name its URDF gives
