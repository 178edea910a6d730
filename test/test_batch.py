"""`~/compute_ik_batch` end to end: MoveIt's requests, many in one call through ROS, each answered as
compute_ik answers it and every solution judged by the independent oracle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench.oracle import ARM_JOINTS, Oracle, arm_config
from bench.scenes import load_scene
from bench.server import running_server
from mace_ros.ros.client import scene_objects
from moveit_msgs.msg import MoveItErrorCodes
from pace import one_answer_s

pytestmark = [pytest.mark.node, pytest.mark.timeout(300)]


@pytest.fixture(scope="module")
def server():
    with running_server(["--ros-args", "-p", "position_only_ik:=true"]) as (proc, client):
        yield proc, client
    proc.stop()


def test_a_batch_of_goals_is_answered_goal_by_goal_and_every_answer_is_valid(server):
    _, client = server
    scene = load_scene("shelf")
    client.clear()
    assert client.apply(scene_objects(scene.obstacles)).success
    goals = [t.tolist() for t in scene.targets[:16]]
    bad = [(math.nan, 0.1, 0.4), (3.0, 0.0, 0.4)]  # not a number; out of reach
    response = client.compute_ik_batch(goals + bad, timeout=3.0)
    codes = [c.val for c in response.error_codes]
    assert len(codes) == len(response.solutions) == len(response.position_errors) == len(goals) + 2
    oracle = Oracle(scene.obstacles)
    for k, goal in enumerate(goals):
        assert codes[k] == MoveItErrorCodes.SUCCESS, response.error_codes[k].message
        js = response.solutions[k].joint_state
        assert list(js.name) == list(ARM_JOINTS) and oracle.valid(arm_config(js), goal)
        assert 0 <= response.position_errors[k] <= 1e-3
    assert codes[len(goals)] == MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS
    assert codes[len(goals) + 1] == MoveItErrorCodes.NO_IK_SOLUTION and "reach" in response.error_codes[-1].message
    assert all(not response.solutions[k].joint_state.name and math.isnan(response.position_errors[k]) for k in (len(goals), len(goals) + 1))
    assert response.scene_version >= 1


def test_each_goal_is_checked_at_the_edge_and_one_bad_goal_spoils_nothing(server):
    _, client = server
    client.clear()
    good = (0.5, 0.1, 0.4)
    response = client.compute_ik_batch([good, good], timeout=1.0, frame_id="map")
    assert [c.val for c in response.error_codes] == [MoveItErrorCodes.FRAME_TRANSFORM_FAILURE] * 2
    response = client.compute_ik_batch([good], timeout=-1.0)
    assert [c.val for c in response.error_codes] == [MoveItErrorCodes.FAILURE] and "negative" in response.error_codes[0].message
    empty = client.compute_ik_batch([], timeout=0.5)
    assert list(empty.error_codes) == [] and list(empty.solutions) == []
    # Among 250 goals, bad ones at the start, the middle and the end: each answered at its place.
    free = load_scene("free").targets[:10].tolist()
    goals = free * 25
    for k in (0, 120, 249):
        goals[k] = (math.nan, 0.1, 0.4)
    response = client.compute_ik_batch(goals, timeout=5.0)
    codes = [c.val for c in response.error_codes]
    assert len(codes) == 250 and [k for k, c in enumerate(codes) if c != MoveItErrorCodes.SUCCESS] == [0, 120, 249]
    oracle = Oracle([])
    assert all(oracle.valid(arm_config(response.solutions[k].joint_state), goals[k]) for k in (1, 99, 100, 121, 248))
    after = client.compute_ik(good, timeout=0.5)  # the node still serves
    assert after.error_code.val == MoveItErrorCodes.SUCCESS
    assert Oracle([]).valid(np.array(after.solution.joint_state.position), good)


def test_a_short_budget_answers_what_it_could_and_times_out_the_rest(server):
    """Sixty goals in 0.15 s (or twice what sixteen goals take where this machine is slower now) cannot
    all be solved: each is SUCCESS (valid) or TIMED_OUT, none false."""
    _, client = server
    scene = load_scene("free")
    client.clear()
    goals = [t.tolist() for t in scene.targets[:30]] * 2
    sixteen = one_answer_s(lambda: client.compute_ik_batch(goals[:16], timeout=5.0))  # the solver's rows hold 16 goals at once
    response = client.compute_ik_batch(goals, timeout=max(0.15, 2 * sixteen))
    codes = [c.val for c in response.error_codes]
    assert set(codes) <= {MoveItErrorCodes.SUCCESS, MoveItErrorCodes.TIMED_OUT}
    assert codes.count(MoveItErrorCodes.SUCCESS) >= 1
    oracle = Oracle([])
    for k, goal in enumerate(goals):
        if codes[k] == MoveItErrorCodes.SUCCESS:
            assert oracle.valid(arm_config(response.solutions[k].joint_state), goal)


def test_the_bare_machine_command_calls_the_batch(server):
    import ast
    import os
    import subprocess
    import sys

    from mace_ros.paths import executable

    exe = executable("mace-ros")
    command = [str(exe)] if exe is not None else [sys.executable, "-m", "mace_ros.cli"]
    goals = [(0.5, 0.1, 0.4), (0.4, -0.2, 0.5)]
    out = subprocess.run(command + ["call", "compute_ik_batch", *(str(v) for g in goals for v in g), "--timeout", "1.0"],
                         capture_output=True, text=True, timeout=120, env=dict(os.environ))
    assert out.returncode == 0, out.stdout + out.stderr
    solutions = [ast.literal_eval(line.strip()) for line in out.stdout.splitlines() if line.startswith("   [")]
    assert len(solutions) == 2 and all(Oracle([]).valid(np.array(q), g) for q, g in zip(solutions, goals))
    odd = subprocess.run(command + ["call", "compute_ik_batch", "0.5", "0.1"], capture_output=True, text=True, timeout=120, env=dict(os.environ))
    assert odd.returncode == 2 and "X Y Z" in odd.stderr
