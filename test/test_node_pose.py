"""Full-pose IK end to end: `ik_server` as a real subprocess in its default (full-pose) mode.

Goals are the tip poses of configurations the independent oracle (Pinocchio + Coal) finds
collision-free; every answer's position and orientation errors are recomputed by the oracle's own
forward kinematics, and its collisions by the oracle's own meshes.
"""

from __future__ import annotations

import ast
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from scipy.spatial.transform import Rotation

from bench.oracle import ARM_JOINTS, Oracle
from bench.scenes import load_scene
from mace_ros.paths import executable
from bench.server import running_server
from mace_ros.ros.client import scene_objects
from moveit_msgs.msg import MoveItErrorCodes
from test_node import set_parameters, wait_for

pytestmark = [pytest.mark.node, pytest.mark.timeout(300)]
SUCCEEDED = 4
POSITION_TOLERANCE, ORIENTATION_TOLERANCE = 1e-3, 0.01


def certified_poses(oracle: Oracle, n: int, seed: int) -> list[tuple[list[float], list[float]]]:
    """n (position, quaternion x y z w) goals: tip poses of uniform configurations the oracle finds valid."""
    rng = np.random.default_rng(seed)
    goals = []
    while len(goals) < n:
        q = rng.uniform(oracle.lower, oracle.upper)
        if oracle.collides(q):
            continue
        pose = oracle.tip_pose(q)
        if pose[2, 3] < 0.05:  # below the base plate's top: not a goal a planner sends
            continue
        goals.append((pose[:3, 3].tolist(), Rotation.from_matrix(pose[:3, :3]).as_quat().tolist()))
    return goals


def valid_pose(oracle: Oracle, js, position, orientation) -> bool:
    assert list(js.name) == list(ARM_JOINTS)
    return oracle.valid_pose_one(np.array(js.position), position, orientation, POSITION_TOLERANCE, ORIENTATION_TOLERANCE)


@pytest.fixture(scope="module")
def server():
    with running_server(["--ros-args", "-p", "mace.default_time_budget:=1.0"]) as (proc, client):
        yield proc, client
    proc.stop()


@pytest.fixture(scope="module")
def free_goals():
    return certified_poses(Oracle(), 6, seed=11)


def test_compute_ik_honours_the_orientation(client, free_goals):
    oracle = Oracle()
    solved = 0
    for position, orientation in free_goals:
        r = client.compute_ik(position, timeout=0.5, orientation=orientation)
        if r.error_code.val != MoveItErrorCodes.SUCCESS:
            continue
        solved += 1
        assert valid_pose(oracle, r.solution.joint_state, position, orientation), r.error_code.message
        assert "orientation error" in r.error_code.message
    assert solved >= len(free_goals) - 1


def test_a_non_unit_quaternion_is_normalised(client, free_goals):
    position, orientation = free_goals[0]
    r = client.compute_ik(position, timeout=0.5, orientation=[3.0 * v for v in orientation])
    assert r.error_code.val == MoveItErrorCodes.SUCCESS, r.error_code.message
    assert valid_pose(Oracle(), r.solution.joint_state, position, orientation)


@pytest.mark.parametrize("orientation", [(0.0, 0.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 1.0), (0.0, math.inf, 0.0, 1.0)])
def test_quaternions_that_cannot_be_normalised_are_invalid_goals(client, free_goals, orientation):
    position = free_goals[0][0]
    r = client.compute_ik(position, timeout=0.2, orientation=orientation)
    assert r.error_code.val == MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS and "orientation" in r.error_code.message
    s = client.sample_ik(position, num_solutions=2, timeout=0.2, orientation=orientation)
    assert s.error_code.val == MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS and not s.solutions


def test_position_only_ik_parameter_restores_position_only_answers(client, free_goals):
    position, orientation = free_goals[1]
    flipped = (Rotation.from_quat(orientation) * Rotation.from_euler("x", 170, degrees=True)).as_quat().tolist()
    oracle = Oracle()
    assert set_parameters(client, position_only_ik=True) == [(True, "")]
    try:
        r = client.compute_ik(position, timeout=0.5, orientation=flipped)
        assert r.error_code.val == MoveItErrorCodes.SUCCESS, r.error_code.message
        assert oracle.valid(np.array(r.solution.joint_state.position), position)  # the position, whatever the hand's turn
        assert "orientation error" not in r.error_code.message
    finally:
        assert set_parameters(client, position_only_ik=False) == [(True, "")]
    r = client.compute_ik(position, timeout=0.5, orientation=orientation)
    assert r.error_code.val == MoveItErrorCodes.SUCCESS and valid_pose(oracle, r.solution.joint_state, position, orientation)


def test_sample_ik_full_pose_reports_both_errors_and_every_answer_is_valid(client, free_goals):
    oracle = Oracle()
    position, orientation = free_goals[2]
    s = client.sample_ik(position, num_solutions=16, timeout=1.0, orientation=orientation)
    assert s.error_code.val == MoveItErrorCodes.SUCCESS, s.error_code.message
    assert len(s.solutions) >= 4 and len(s.orientation_errors) == len(s.solutions) == len(s.position_errors)
    for js, reported_distance, reported_angle in zip(s.solutions, s.position_errors, s.orientation_errors):
        assert valid_pose(oracle, js, position, orientation)
        distance, angle = oracle.pose_errors(np.array(js.position), position, orientation)
        assert reported_distance == pytest.approx(distance, abs=2e-5) and reported_angle == pytest.approx(angle, abs=2e-4)
    plain = client.sample_ik(position, num_solutions=4, timeout=1.0)  # position-only: unchanged, no orientation errors
    assert plain.error_code.val == MoveItErrorCodes.SUCCESS and not plain.orientation_errors
    assert all(oracle.valid(np.array(js.position), position) for js in plain.solutions)


def test_full_pose_among_obstacles(client):
    table = load_scene("table")
    oracle = Oracle(table.obstacles)
    assert client.apply(scene_objects(table.obstacles)).success
    solved = 0
    goals = certified_poses(oracle, 4, seed=5)
    for position, orientation in goals:
        r = client.compute_ik(position, timeout=0.5, orientation=orientation)
        if r.error_code.val == MoveItErrorCodes.SUCCESS:
            solved += 1
            assert valid_pose(oracle, r.solution.joint_state, position, orientation), r.error_code.message
        else:
            assert r.error_code.val in (MoveItErrorCodes.NO_IK_SOLUTION, MoveItErrorCodes.TIMED_OUT), r.error_code.message
    assert solved >= len(goals) - 1


def test_tune_for_a_pose_then_answers_come_from_the_posterior(client, free_goals):
    oracle = Oracle()
    position, orientation = free_goals[3]
    accepted, status, result = client.tune(position, time_budget=1.0, orientation=orientation)
    assert accepted and status == SUCCEEDED, result.error_code.message
    assert result.error_code.val in (MoveItErrorCodes.SUCCESS, MoveItErrorCodes.TIMED_OUT) and result.iterations >= 1
    assert "posterior cached" in result.error_code.message
    s = client.sample_ik(position, num_solutions=8, timeout=1.0, orientation=orientation)
    assert s.error_code.val == MoveItErrorCodes.SUCCESS and "tuned posterior" in s.error_code.message, s.error_code.message
    assert all(valid_pose(oracle, js, position, orientation) for js in s.solutions)
    # The posterior is the pose's: a position-only request for the same point does not use it.
    assert "from the prior" in client.sample_ik(position, num_solutions=2, timeout=1.0).error_code.message


def test_pose_goal_topic_publishes_full_pose_solutions(client, free_goals):
    oracle = Oracle()
    position, orientation = free_goals[4]
    publisher = client.node.create_publisher(PoseStamped, "/mace_ik_server/pose_goal", 10)
    try:
        n_before = len(client.solutions)
        goal = PoseStamped()
        goal.header.frame_id = "panda_link0"
        goal.pose.position.x, goal.pose.position.y, goal.pose.position.z = position
        goal.pose.orientation.x, goal.pose.orientation.y, goal.pose.orientation.z, goal.pose.orientation.w = orientation
        wait_for(lambda: publisher.get_subscription_count() >= 1)  # discovery: the node's subscription matched
        publisher.publish(goal)
        wait_for(lambda: any(m.full_pose for m in client.solutions[n_before:]), timeout=30)
    finally:
        client.node.destroy_publisher(publisher)
    msg = next(m for m in client.solutions[n_before:] if m.full_pose)
    got = Rotation.from_quat([msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w])
    assert (got.inv() * Rotation.from_quat(orientation)).magnitude() < 1e-4
    assert len(msg.solutions) >= 1 and len(msg.orientation_errors) == len(msg.solutions)
    assert all(valid_pose(oracle, js, position, orientation) for js in msg.solutions)


def test_bare_machine_client_command_takes_an_orientation(client, free_goals):
    position, orientation = free_goals[5]
    exe = executable("mace-ros")
    command = [str(exe)] if exe is not None else [sys.executable, "-m", "mace_ros.cli"]
    out = subprocess.run(command + ["call", "compute_ik", *map(str, position), "--orientation", *map(str, orientation), "--timeout", "0.5"],
                         capture_output=True, text=True, timeout=120, env=dict(os.environ))
    assert out.returncode == 0, out.stdout + out.stderr
    answer = ast.literal_eval(out.stdout.strip().splitlines()[-1])
    assert Oracle().valid_pose_one(np.array([answer[name] for name in ARM_JOINTS]), position, orientation), out.stdout
