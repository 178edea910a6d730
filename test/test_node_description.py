"""The node takes its robot from the system, as MoveIt nodes do: the URDF that robot_state_publisher
publishes on /robot_description (latched) and the SRDF as the robot_description_semantic parameter.
Answers are judged by the independent oracle on the official description."""

from __future__ import annotations

import contextlib
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from scipy.spatial.transform import Rotation
from std_msgs.msg import String

from bench.oracle import Oracle, arm_config, ur5, xarm7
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


@contextlib.contextmanager
def node_for(parameters: dict, folder: Path, published_urdf: str = "") -> Iterator[tuple[IKClient, list[str]]]:
    """ik_server started with `parameters` (a params file, as launch files pass descriptions) in a
    domain of its own, with `published_urdf` on /robot_description if given; yields the client and,
    once the node has stopped, its log in the list."""
    domain = os.getpid() % 50 + 51  # not the suite's: no other module's nodes see this /robot_description
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(domain))
    publisher = DescriptionPublisher(published_urdf) if published_urdf else None
    params = folder / "params.yaml"
    params.write_text(yaml.safe_dump({"/**": {"ros__parameters": parameters}}))
    proc = ServerProcess(["--ros-args", "--params-file", str(params)], domain_id=domain)
    log: list[str] = []
    try:
        client = IKClient(timeout=120)
        try:
            yield client, log
        finally:
            client.close()
    finally:
        log.append(proc.stop())
        if publisher is not None:
            publisher.close()


def free_configurations(oracle: Oracle, n: int, seed: int, min_height: float) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """n (configuration, tip pose) pairs the oracle finds collision-free, with the tip above `min_height`."""
    rng = np.random.default_rng(seed)
    found = 0
    while found < n:
        q = rng.uniform(oracle.lower, oracle.upper)
        pose = oracle.tip_pose(q)
        if pose[2, 3] >= min_height and not oracle.collides(q):
            found += 1
            yield q, pose


def test_the_node_serves_the_robot_the_system_publishes(tmp_path):
    parameters = {"robot_description_semantic": (ROBOTS / "panda_description/srdf/panda.srdf").read_text(),
                  "tip_link": "panda_hand", "position_only_ik": True}
    with node_for(parameters, tmp_path, (ROBOTS / "panda_description/urdf/panda.urdf").read_text()) as (client, log):
        oracle = Oracle(finger_opening=0.0)  # off-chain joints (the fingers) are held at 0 when the robot comes from a description
        for _, pose in free_configurations(oracle, 4, seed=3, min_height=0.05):
            goal = pose[:3, 3]
            response = client.compute_ik(goal.tolist(), timeout=1.0, group_name="arm")  # the SRDF's group
            assert response.error_code.val == MoveItErrorCodes.SUCCESS, response.error_code.message
            assert oracle.valid(arm_config(response.solution.joint_state), goal)
        wrong = client.compute_ik(goal.tolist(), timeout=1.0, group_name="panda_arm")  # config/panda.yaml's name, not the SRDF's
        assert wrong.error_code.val == MoveItErrorCodes.INVALID_GROUP_NAME
    assert "robot from /robot_description" in log[0], log[0]


def test_an_srdf_without_a_published_urdf_waits_then_says_so(tmp_path):
    """An SRDF says the robot is the system's: the node waits for /robot_description (as move_group
    does) instead of serving the shipped robot after a guess of how long discovery takes, and after
    robot_description_timeout exits with one line naming the topic."""
    domain = os.getpid() % 50 + 51
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"/**": {"ros__parameters": {
        "robot_description_semantic": (ROBOTS / "panda_description/srdf/panda.srdf").read_text(),
        "robot_description_timeout": 6.0}}}))
    proc = ServerProcess(["--ros-args", "--params-file", str(params)], domain_id=domain)
    try:
        proc.process.wait(timeout=120)
    finally:
        out = proc.stop()
    assert proc.process.returncode == 2, out
    assert "waiting for /robot_description" in out, out
    assert "nothing published /robot_description in 6 s" in out and "Traceback" not in out, out


def test_the_second_arm_is_served_from_its_description_alone(tmp_path):
    """The UR5 as a MoveIt system describes it: the URDF on /robot_description, the SRDF (with its
    planning group, as ur_moveit_config's has) as robot_description_semantic; nothing else. The node
    picks the shipped UR5 priors by the robot's name and answers full-pose compute_ik requests that
    the oracle verifies on the UR5's official meshes."""
    robot = ur5()
    srdf = robot.srdf.read_text().replace(
        '<robot name="ur5">', '<robot name="ur5">\n  <group name="manipulator"><chain base_link="base_link" tip_link="tool0"/></group>')
    with node_for({"robot_description_semantic": srdf}, tmp_path, robot.urdf.read_text()) as (client, log):
        oracle = Oracle(robot=robot)
        for _, pose in free_configurations(oracle, 5, seed=11, min_height=0.05):
            position, orientation = pose[:3, 3], Rotation.from_matrix(pose[:3, :3]).as_quat()
            response = client.compute_ik(position.tolist(), timeout=1.0, orientation=orientation.tolist(), group_name="manipulator")
            assert response.error_code.val == MoveItErrorCodes.SUCCESS, response.error_code.message
            assert oracle.valid_pose_one(arm_config(response.solution.joint_state, robot.arm_joints), position, orientation)
    assert "ur5 base_link->tool0, prior mace_ros/models/ur5_prior.pt, pose prior mace_ros/models/ur5_pose_prior.pt" in log[0], log[0]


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
    parameters = {"robot_description": robot.urdf.read_text(), "robot_description_semantic": robot.srdf.read_text(),
                  "base_link": "link_base", "tip_link": "link_eef", "prior_checkpoint": str(prior), "position_only_ik": True}
    with node_for(parameters, tmp_path) as (client, log):
        oracle = Oracle(robot=robot)
        for _, pose in free_configurations(oracle, 4, seed=5, min_height=0.1):
            goal = pose[:3, 3]
            response = client.compute_ik(goal.tolist(), timeout=2.0)
            assert response.error_code.val == MoveItErrorCodes.SUCCESS, response.error_code.message
            assert list(response.solution.joint_state.name) == list(robot.arm_joints)
            assert oracle.valid(arm_config(response.solution.joint_state, robot.arm_joints), goal)
    assert "UF_ROBOT link_base->link_eef" in log[0], log[0]  # the name its URDF gives
