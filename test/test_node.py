"""End to end: `ik_server` as a real subprocess, driven through real rclpy clients.

Every answer is judged by the independent oracle (Pinocchio + Coal on the official description,
sharing no code with the node): limits, tip error, collisions.
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from geometry_msgs.msg import Point, PointStamped
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from shape_msgs.msg import SolidPrimitive

from bench.oracle import ARM_JOINTS, Oracle
from mace_ros.mace.scene_tuner import SceneTuneConfig
from mace_ros.service.scene_models import serving_margin
from bench.scenes import load_scene
from mace_ros.paths import executable
from bench.server import ServerProcess, running_server
from mace_ros.ros.client import box_object, scene_objects
from mace_ros.world.shapes import Obstacle, Pose, Primitive
from pace import one_answer_s
from moveit_msgs.msg import CollisionObject, MoveItErrorCodes, PlanningSceneComponents

pytestmark = [pytest.mark.node, pytest.mark.timeout(300)]
PADDING = 0.01
SUCCEEDED, CANCELED, ABORTED = 4, 5, 6
FREE_TARGET = (0.5, 0.1, 0.4)


@pytest.fixture(scope="module")
def server():
    # position_only_ik: these tests are about positions and the scene (full-pose IK: test_node_pose.py).
    args = ["--ros-args", "-p", "mace.default_time_budget:=2.0", "-p", "default_timeout:=0.2", "-p", "static_frames:=['table 0.5 0.0 0.2']",
            "-p", "position_only_ik:=true"]
    with running_server(args) as (proc, client):
        yield proc, client
    proc.stop()


def check_valid(names, positions, target, obstacles=()):
    """The independent oracle's verdict on one answer: official limits, tip error, collisions."""
    assert list(names) == list(ARM_JOINTS)
    q = np.array(list(positions), dtype=float)
    assert Oracle(obstacles).valid(q, target), (q, target)
    return torch.tensor(q, dtype=torch.float32)


def test_ros2_run_layout(monkeypatch):
    """What `ros2 run mace_ros ik_server` needs: both packages in the ament index, the executable in lib/.

    A colcon install is on AMENT_PREFIX_PATH; the bare set-up's venv is the prefix to name there.
    """
    from ament_index_python.packages import get_package_prefix

    if not os.environ.get("AMENT_PREFIX_PATH"):
        monkeypatch.setenv("AMENT_PREFIX_PATH", sys.prefix)
    exe = Path(get_package_prefix("mace_ros")) / "lib" / "mace_ros" / "ik_server"
    assert exe.is_file() and os.access(exe, os.X_OK)
    assert (Path(get_package_prefix("mace_ros_interfaces")) / "share" / "mace_ros_interfaces" / "package.xml").is_file()


def test_free_space_answers_are_valid(client):
    r = client.compute_ik(FREE_TARGET, timeout=0.5)
    assert r.error_code.val == MoveItErrorCodes.SUCCESS, r.error_code.message
    check_valid(r.solution.joint_state.name, r.solution.joint_state.position, FREE_TARGET)
    s = client.sample_ik(FREE_TARGET, num_solutions=8, timeout=0.5)
    assert s.error_code.val == MoveItErrorCodes.SUCCESS and len(s.solutions) == 8
    qs = torch.stack([check_valid(js.name, js.position, FREE_TARGET) for js in s.solutions])
    assert torch.cdist(qs, qs).add(torch.eye(8) * 10).min() > 0.05
    assert len(s.position_errors) == 8 and max(s.position_errors) <= 1e-3


def test_timeout_is_honoured(client):
    """More answers than fit in the timeout: SUCCESS with the k found, 1 <= k < 256, each one valid.

    The timeout lies between what one answer and all 256 take on this machine now (their geometric
    mean; measured here, not assumed: a fixed 0.04 s held all 256 on a fast quiet machine and not one
    on a busy core, and three single answers' worth held all 256 once the solver's checks were
    batched). When it answers is a latency target (`mace-ros bench contention`), not asserted here;
    that it stopped at its deadline is: it answers with fewer than it was asked for, and says so."""
    one = one_answer_s(lambda: client.sample_ik(FREE_TARGET, num_solutions=1, timeout=1.0))
    every = one_answer_s(lambda: client.sample_ik(FREE_TARGET, num_solutions=256, timeout=5.0))
    r = client.sample_ik(FREE_TARGET, num_solutions=256, timeout=math.sqrt(one * every))
    assert r.error_code.val == MoveItErrorCodes.SUCCESS and 1 <= len(r.solutions) < 256, r.error_code.message
    assert "of 256" in r.error_code.message, r.error_code.message
    for js in r.solutions:
        check_valid(js.name, js.position, FREE_TARGET)


def test_scene_from_topic_messages_and_answers_follow_edits(client, robot):
    # Both a volatile and a transient-local publisher reach the node.
    latched = client.node.create_publisher(CollisionObject, "/collision_object",
                                           QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    v0 = client.scene_version()
    free = client.compute_ik(FREE_TARGET, timeout=0.5)
    q_free = torch.tensor(list(free.solution.joint_state.position))
    elbow = robot.chain.forward_kinematics(q_free.unsqueeze(0), end_only=False)["panda_link4"].get_matrix()[0, :3, 3].tolist()
    client.collision_pub.publish(box_object("block", [0.12, 0.12, 0.12], elbow))
    latched.publish(box_object("plate", [0.3, 0.3, 0.02], [-0.5, -0.5, 0.05]))
    wait_for(lambda: client.scene_version() == v0 + 2)
    obstacles = [Obstacle("block", Pose(tuple(elbow)), (Primitive("box", (0.12, 0.12, 0.12)),)),
                 Obstacle("plate", Pose((-0.5, -0.5, 0.05)), (Primitive("box", (0.3, 0.3, 0.02)),))]
    assert Oracle(obstacles).collides(q_free.double().numpy()), "the block must sit on the old answer's elbow"
    around = client.sample_ik(FREE_TARGET, num_solutions=4, timeout=1.0)
    assert around.error_code.val == MoveItErrorCodes.SUCCESS, around.error_code.message
    for js in around.solutions:
        check_valid(js.name, js.position, FREE_TARGET, obstacles)
    # Move the block onto the target: no answer, and the message says why.
    client.collision_pub.publish(box_object("block", [], FREE_TARGET, operation=CollisionObject.MOVE))
    wait_for(lambda: client.scene_version() == v0 + 3)
    blocked = client.compute_ik(FREE_TARGET, timeout=0.3)
    assert blocked.error_code.val == MoveItErrorCodes.NO_IK_SOLUTION and "inside obstacle 'block'" in blocked.error_code.message
    client.collision_pub.publish(box_object("block", [], [0, 0, 0], operation=CollisionObject.REMOVE))
    wait_for(lambda: client.scene_version() == v0 + 4)
    assert client.compute_ik(FREE_TARGET, timeout=0.5).error_code.val == MoveItErrorCodes.SUCCESS
    client.node.destroy_publisher(latched)


def test_apply_service_is_atomic(client):
    v0 = client.scene_version()
    good, bad = box_object("a", [0.1, 0.1, 0.1], [0.5, 0.4, 0.3]), box_object("b", [0.1, -0.1, 0.1], [0.5, -0.4, 0.3])
    r = client.apply([good, bad])
    assert not r.success and "positive" in r.message
    assert r.scene_version == v0 and client.scene_version() == v0
    ok = client.apply([good, box_object("c", [0.1, 0.1, 0.1], [0.5, -0.4, 0.3])])
    assert ok.success and ok.scene_version == v0 + 1


def test_tune_action_feedback_cancel_and_tuned_sampling(client):
    # A slot goal where few of the prior's draws refine into valid answers: 5-6 % through the node, 0.6-0.8
    # after the tune below (the first goal's, 91 % since the spheres hug the links, left tuning no room).
    scene = load_scene("slot")
    assert client.apply(scene_objects(scene.obstacles)).success
    target = scene.targets[3].tolist()
    before = client.sample_ik(target, num_solutions=1, timeout=0.5, use_tuned=True)
    assert "from the prior" in before.error_code.message
    feedback = []
    # A number of iterations, not of seconds: what the tune achieves must not depend on the CPU's speed
    # (the budget is only a backstop; spending max_iterations ends the tune as "budget spent").
    accepted, status, result = client.tune(target, time_budget=120.0, max_iterations=12, feedback=feedback, timeout=300)
    assert accepted and status == SUCCEEDED
    assert result.error_code.val in (MoveItErrorCodes.SUCCESS, MoveItErrorCodes.TIMED_OUT), result.error_code.message
    assert result.iterations == len(feedback) >= 1 and result.elapsed_s > 0
    assert result.error_code.val == MoveItErrorCodes.SUCCESS or result.iterations == 12, result.error_code.message
    assert [f.iteration for f in feedback] == list(range(1, len(feedback) + 1))
    def valid_rate(use_tuned):
        """Share of the model's raw draws that refine into valid answers, as sample_ik reports it, over
        sixteen calls (about 256 draws). Seven iterations raised it by 0.08-0.21 over eight calls, and a
        bar of 0.1 failed a full run; twelve raise it by about 0.3."""
        checked = free = 0
        for _ in range(16):
            r = client.sample_ik(target, num_solutions=8, timeout=0.5, use_tuned=use_tuned)
            assert r.error_code.val == MoveItErrorCodes.SUCCESS
            assert ("tuned posterior" if use_tuned else "from the prior") in r.error_code.message
            f, c = map(int, re.search(r"raw answers (\d+)/(\d+)", r.error_code.message).groups())
            checked, free = checked + c, free + f
        return free / checked, r

    tuned_rate, tuned = valid_rate(True)
    prior_rate, _ = valid_rate(False)
    print(f"raw answer rate: tuned {tuned_rate:.2f}, prior {prior_rate:.2f}, {len(feedback)} iterations, rates {[round(f.success_rate, 2) for f in feedback]}")
    assert tuned_rate > prior_rate + 0.1, (tuned_rate, prior_rate)
    for js in tuned.solutions:
        check_valid(js.name, js.position, target, scene.obstacles)
    # Cancel a tune once it is known to run (its first feedback), not after a guessed delay.
    running = []
    handle = client.send_tune(target, time_budget=120.0, feedback=running)
    assert handle.accepted
    outcome = handle.get_result_async()
    wait_for(lambda: running or outcome.done(), timeout=120)
    assert not outcome.done(), "a 120 s tune ended before its first feedback"
    client.wait(handle.cancel_goal_async(), 30)
    outcome = client.wait(outcome, 60)
    assert outcome.status == CANCELED and outcome.result.error_code.val == MoveItErrorCodes.PREEMPTED


def test_services_answer_while_tuning(client):
    """The scene service and compute_ik answer while a tune runs: every reply comes while the tune is
    still running (its result has not come), not once it has ended. How fast they answer is
    `mace-ros bench load`'s to measure."""
    feedback = []
    handle = client.send_tune((0.4, -0.3, 0.3), time_budget=60.0, feedback=feedback)
    assert handle.accepted
    outcome = handle.get_result_async()
    wait_for(lambda: feedback or outcome.done(), timeout=60)  # the tune runs: its first iteration is done
    assert not outcome.done(), "a 60 s tune ended before its first feedback"
    for _ in range(5):
        client.scene_version()
        assert not outcome.done(), "the scene service answered only once the tune had ended"
    answer = client.compute_ik(FREE_TARGET, timeout=0.1)
    assert not outcome.done(), "compute_ik answered only once the tune had ended"
    assert answer.error_code.val in (MoveItErrorCodes.SUCCESS, MoveItErrorCodes.NO_IK_SOLUTION, MoveItErrorCodes.TIMED_OUT), answer.error_code
    if answer.error_code.val == MoveItErrorCodes.SUCCESS:
        check_valid(answer.solution.joint_state.name, answer.solution.joint_state.position, FREE_TARGET)
    client.wait(handle.cancel_goal_async(), 30)
    result = client.wait(outcome, 60)
    assert result.status == CANCELED and result.result.error_code.val == MoveItErrorCodes.PREEMPTED
    assert result.result.iterations >= 1


def test_goal_topic_publishes_verified_solutions(client):
    n_before = len(client.solutions)
    goal = PointStamped()
    goal.header.frame_id = "panda_link0"
    goal.point = Point(x=0.45, y=-0.2, z=0.35)
    client.goal_pub.publish(goal)
    wait_for(lambda: len(client.solutions) > n_before, timeout=30)
    msg = client.solutions[-1]
    assert (msg.target.x, msg.target.y, msg.target.z) == pytest.approx((0.45, -0.2, 0.35))
    assert len(msg.solutions) >= 1 and 0 <= msg.success_rate <= 1 and msg.scene_version == client.scene_version()
    for js in msg.solutions:
        check_valid(js.name, js.position, (0.45, -0.2, 0.35))


def _primitive(kind, dims):
    o = box_object("bad", [0.1, 0.1, 0.1], [0.5, 0.5, 0.5])
    o.primitives = [SolidPrimitive(type=kind, dimensions=dims)]
    return o


BAD_OBJECTS = {
    "wrong dimension count": lambda: _primitive(SolidPrimitive.BOX, [0.1, 0.1]),
    "negative size": lambda: _primitive(SolidPrimitive.SPHERE, [-0.1]),
    "nan size": lambda: _primitive(SolidPrimitive.CYLINDER, [float("nan"), 0.1]),
    "mismatched arrays": lambda: (lambda o: (o.primitive_poses.append(o.primitive_poses[0]), o)[1])(box_object("bad", [0.1] * 3, [0.5, 0.5, 0.5])),
    "mismatched subframes": lambda: (lambda o: (o.subframe_names.append("grip"), o)[1])(box_object("bad", [0.1] * 3, [0.5, 0.5, 0.5])),
    "remove unknown": lambda: box_object("ghost", [], [0, 0, 0], operation=CollisionObject.REMOVE),
    "move unknown": lambda: box_object("ghost", [], [0, 0, 0], operation=CollisionObject.MOVE),
    "unknown frame": lambda: box_object("bad", [0.1] * 3, [0.5, 0.5, 0.5], frame_id="map"),
    "empty id": lambda: box_object("", [0.1] * 3, [0.5, 0.5, 0.5]),
}


@pytest.mark.parametrize("name", BAD_OBJECTS)
def test_malformed_objects_change_nothing(client, server, name):
    v0 = client.scene_version()
    r = client.apply([BAD_OBJECTS[name]()])
    assert not r.success and r.message and r.scene_version == v0
    # Over the topic: the node drops it. A good object published after it on the same topic (in order,
    # reliable) shows the bad one was handled: the version then went up by exactly one, for the sentinel.
    client.collision_pub.publish(BAD_OBJECTS[name]())
    client.collision_pub.publish(box_object("sentinel", [0.05] * 3, [-0.6, 0.6, 1.0]))
    wait_for(lambda: client.scene_version() > v0)
    assert client.scene_version() == v0 + 1 and server[0].alive()
    assert [o.id for o in client.planning_scene(PlanningSceneComponents.WORLD_OBJECT_NAMES).world.collision_objects] == ["sentinel"]


BAD_IK = {
    "nan": (dict(position=(float("nan"), 0, 0.4)), MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS),
    "inf": (dict(position=(0.5, float("inf"), 0.4)), MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS),
    "unknown frame": (dict(frame_id="map"), MoveItErrorCodes.FRAME_TRANSFORM_FAILURE),
    "unknown group": (dict(group_name="left_arm"), MoveItErrorCodes.INVALID_GROUP_NAME),
    "unknown link": (dict(ik_link_name="panda_link3"), MoveItErrorCodes.INVALID_LINK_NAME),
    "negative timeout": (dict(timeout_msg=__import__("builtin_interfaces.msg").msg.Duration(sec=-1)), MoveItErrorCodes.FAILURE),
    "unreachable": (dict(position=(2.0, 0.0, 0.5)), MoveItErrorCodes.NO_IK_SOLUTION),
    "bad seed": (dict(seed=(["panda_joint1"], [0.0])), MoveItErrorCodes.INVALID_ROBOT_STATE),
}


@pytest.mark.parametrize("name", BAD_IK)
def test_bad_ik_requests_get_the_right_code(client, server, name):
    fields, code = BAD_IK[name]
    position = fields.pop("position", FREE_TARGET)
    r = client.compute_ik(position, **fields)
    assert r.error_code.val == code and r.error_code.message, r.error_code
    fields["position"] = position
    assert server[0].alive()


def test_static_frame_offset_and_sample_ik_limits(client, robot):
    # 'table' is configured at (0.5, 0, 0.2) in the base frame.
    r = client.compute_ik((0.0, 0.1, 0.2), frame_id="table", timeout=0.5)
    assert r.error_code.val == MoveItErrorCodes.SUCCESS
    check_valid(r.solution.joint_state.name, r.solution.joint_state.position, (0.5, 0.1, 0.4))
    assert client.sample_ik(FREE_TARGET, num_solutions=257).error_code.val == MoveItErrorCodes.FAILURE
    assert client.sample_ik(FREE_TARGET, num_solutions=0).error_code.val == MoveItErrorCodes.FAILURE
    inside = client.apply([box_object("b", [0.2] * 3, FREE_TARGET)])
    assert inside.success
    r = client.sample_ik(FREE_TARGET, num_solutions=2)
    assert r.error_code.val == MoveItErrorCodes.NO_IK_SOLUTION and "inside obstacle" in r.error_code.message
    # Collisions may be ignored, the limits never.
    ignored = client.sample_ik(FREE_TARGET, num_solutions=2, avoid_collisions=False, timeout=0.5)
    assert ignored.error_code.val == MoveItErrorCodes.SUCCESS
    for js in ignored.solutions:
        assert robot.within_limits(torch.tensor(list(js.position))).all()


def wait_for(predicate, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError("condition not met in time")


def test_bare_machine_client_command(client):
    exe = executable("mace-ros")
    command = [str(exe)] if exe is not None else [sys.executable, "-m", "mace_ros.cli"]
    out = subprocess.run(command + ["call", "compute_ik", *map(str, FREE_TARGET), "--timeout", "0.5"],
                         capture_output=True, text=True, timeout=120, env=dict(os.environ))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "panda_joint7" in out.stdout


def test_markers_show_the_obstacles(client):
    from visualization_msgs.msg import Marker, MarkerArray

    received = []
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    sub = client.node.create_subscription(MarkerArray, "/mace_ik_server/markers", received.append, latched)
    assert client.apply([box_object("crate", [0.2, 0.3, 0.4], [0.6, -0.3, 0.2])]).success
    wait_for(lambda: any(m.ns == "crate" for msg in received for m in msg.markers))
    crate = next(m for msg in reversed(received) for m in msg.markers if m.ns == "crate")
    assert crate.type == Marker.CUBE and (crate.scale.x, crate.scale.y, crate.scale.z) == pytest.approx((0.2, 0.3, 0.4))
    assert (crate.pose.position.x, crate.pose.position.y, crate.pose.position.z) == pytest.approx((0.6, -0.3, 0.2))
    client.node.destroy_subscription(sub)


def test_bad_goal_messages_are_rejected_and_the_node_lives(client, server):
    goal = PointStamped()
    goal.header.frame_id = "map"
    client.goal_pub.publish(goal)
    goal.header.frame_id = "panda_link0"
    goal.point = Point(x=float("nan"), y=0.0, z=0.3)
    client.goal_pub.publish(goal)
    # A good goal after them on the same topic: once its solutions come, the bad ones were handled,
    # and none of them started a job (the only new goal among the solutions is the sentinel's).
    n_before = len(client.solutions)
    sentinel = (0.45, 0.2, 0.35)
    goal.point = Point(x=sentinel[0], y=sentinel[1], z=sentinel[2])
    client.goal_pub.publish(goal)
    wait_for(lambda: any((m.target.x, m.target.y, m.target.z) == pytest.approx(sentinel) for m in client.solutions[n_before:]), timeout=60)
    for m in client.solutions[n_before:]:
        assert all(map(math.isfinite, (m.target.x, m.target.y, m.target.z))) and (m.target.x, m.target.y, m.target.z) != (0.0, 0.0, 0.0)
    assert server[0].alive()
    assert client.compute_ik(FREE_TARGET, timeout=0.5).error_code.val == MoveItErrorCodes.SUCCESS


def set_parameters(client, **values):
    """`ros2 param set` through a real rclpy client of the node's parameter service: [(successful, reason)]."""
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    service = client.node.create_client(SetParameters, "/mace_ik_server/set_parameters")
    try:
        assert service.wait_for_service(timeout_sec=10)
        request = SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()])
        return [(r.successful, r.reason) for r in client.call(service, request).results]
    finally:
        client.node.destroy_client(service)


def test_runtime_parameter_changes_are_validated_and_applied(client):
    assert set_parameters(client, max_solutions=8) == [(True, "")]
    try:
        r = client.sample_ik(FREE_TARGET, num_solutions=9, timeout=0.3)
        assert r.error_code.val == MoveItErrorCodes.FAILURE and "[1, 8]" in r.error_code.message
        assert client.sample_ik(FREE_TARGET, num_solutions=8, timeout=0.5).error_code.val == MoveItErrorCodes.SUCCESS
    finally:
        assert set_parameters(client, max_solutions=256) == [(True, "")]
    (ok, reason), = set_parameters(client, position_tolerance=-1.0)
    assert not ok and "position_tolerance must be > 0" in reason
    (ok, reason), = set_parameters(client, **{"mace.quantile": 0.001})
    assert not ok and "quantile" in reason
    (ok, reason), = set_parameters(client, **{"mace.score": "closest"})
    assert not ok and "mace.score must be one of ['paper', 'refined']" in reason
    assert set_parameters(client, **{"mace.score": "paper"}) == [(True, "")]
    assert set_parameters(client, **{"mace.score": "refined"}) == [(True, "")]
    (ok, reason), = set_parameters(client, device="cuda")
    assert not ok and "launch only" in reason
    (ok, reason), = set_parameters(client, robot_config="/elsewhere.yaml")
    assert not ok and "launch only" in reason
    (ok, reason), = set_parameters(client, solver_cpus="none")
    assert not ok and "launch only" in reason
    (ok, reason), = set_parameters(client, default_timeout=1)  # an integer for a double
    assert not ok and reason
    # A new frame is usable at once, and a bad one leaves the old list in place.
    assert set_parameters(client, static_frames=["table 0.5 0.0 0.2", "shelf 0.0 0.5 0.0"]) == [(True, "")]
    assert client.compute_ik((0.5, -0.4, 0.4), frame_id="shelf", timeout=0.5).error_code.val == MoveItErrorCodes.SUCCESS
    (ok, reason), = set_parameters(client, static_frames=["broken 1 2"])
    assert not ok and "name x y z" in reason
    assert client.compute_ik((0.0, 0.1, 0.2), frame_id="table", timeout=0.5).error_code.val == MoveItErrorCodes.SUCCESS


def test_a_padding_change_applies_to_the_next_answer(client):
    """With 5 cm padding, no answer touches the slab grown by 2.8 cm per side (inside the 5 cm shell at
    its corners too: 2.8 * sqrt(3) < 5)."""
    center, size = (0.5, 0.1, 0.27), (0.3, 0.3, 0.02)  # 12 cm below the target: a hand pointing down comes close
    grown = Obstacle("slab", Pose(center), (Primitive("box", tuple(d + 2 * 0.028 for d in size)),))
    assert client.apply([box_object("slab", list(size), center)]).success
    assert set_parameters(client, collision_padding=0.05) == [(True, "")]
    try:
        r = client.sample_ik(FREE_TARGET, num_solutions=16, timeout=1.0)  # at 0 padding about 1 in 5 would touch
        assert r.error_code.val == MoveItErrorCodes.SUCCESS, r.error_code.message
        oracle = Oracle([grown])
        for js in r.solutions:
            assert not oracle.collides(np.array(list(js.position))), "an answer inside the new padding"
    finally:
        assert set_parameters(client, collision_padding=0.0) == [(True, "")]


def test_concurrent_requests_are_answered_by_their_deadline(client):
    """Six clients at once, 0.1 s each (or five single answers' worth where this machine is slower now):
    every one answered (none hangs or comes back much later, DDS and this process included); what was
    shed or found nothing in time is TIMED_OUT and says which."""
    import threading

    results, lock = [], threading.Lock()
    timeout = max(0.1, 5 * one_answer_s(lambda: client.compute_ik(FREE_TARGET, timeout=1.0)))

    def run(k: int) -> None:
        for i in range(5):
            target = (0.5, 0.1 + 0.02 * i, 0.4)
            if k % 2:
                r = client.sample_ik(target, num_solutions=4, timeout=timeout)
                answers = [(js.name, js.position) for js in r.solutions]
            else:
                r = client.compute_ik(target, timeout=timeout)
                js = r.solution.joint_state
                answers = [(js.name, js.position)] if r.error_code.val == MoveItErrorCodes.SUCCESS else []
            with lock:
                results.append((target, r.error_code, answers))

    threads = [threading.Thread(target=run, args=(k,)) for k in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    # Every request answered (a call with no answer raises in its thread and leaves a hole here). When:
    # the service test holds the solver to timeout + 20 ms; end to end is `mace-ros bench load`'s.
    assert not any(t.is_alive() for t in threads) and len(results) == 30, len(results)
    for target, code, answers in results:
        assert bool(answers) == (code.val == MoveItErrorCodes.SUCCESS), code
        for names, positions in answers:
            check_valid(names, positions, target)
    codes = [c.val for _, c, _ in results]
    assert set(codes) <= {MoveItErrorCodes.SUCCESS, MoveItErrorCodes.TIMED_OUT}, "free-space goals: no cause for NO_IK_SOLUTION"
    assert all("overloaded" in c.message or " 0 of " in c.message for _, c, _ in results if c.val == MoveItErrorCodes.TIMED_OUT)
    assert codes.count(MoveItErrorCodes.SUCCESS) >= 3, sorted({c.message for _, c, _ in results})[:5]


def test_sample_ik_names_the_scene_version(client):
    assert client.apply([box_object("crate", [0.1, 0.1, 0.1], [-0.5, 0.5, 0.1])]).success
    version = client.scene_version()
    r = client.sample_ik(FREE_TARGET, num_solutions=2, timeout=0.5)
    assert r.error_code.val == MoveItErrorCodes.SUCCESS and r.scene_version == version
    assert f"verified in scene {version}" in client.compute_ik(FREE_TARGET, timeout=0.5).error_code.message


def test_tune_queue_is_bounded_and_waiting_goals_hold_no_executor_thread(client):
    """Five long goals: one runs, tune_queue_size (2) wait, the others end at once with the reason
    (three, if a re-tune of an earlier ~/goal holds the tuner); meanwhile the services answer while
    the goals are held (no executor thread waits for a goal)."""
    handles = [client.send_tune((0.5, 0.1 + 0.01 * k, 0.4), time_budget=30.0) for k in range(5)]
    assert all(h.accepted for h in handles)
    results = [h.get_result_async() for h in handles]
    wait_for(lambda: sum(f.done() for f in results) >= 2, timeout=60)
    early = [f.result() for f in results if f.done()]
    assert len(early) in (2, 3)
    for outcome in early:
        assert outcome.status == ABORTED and outcome.result.error_code.val == MoveItErrorCodes.FAILURE
        assert "tune queue full" in outcome.result.error_code.message
    # The held goals run or wait for 30 s each (no target success rate): services answered before any
    # of them ended were not waiting for an executor thread that a goal holds. (A late third refusal
    # may end meanwhile: that is no held goal.)
    held = [f for f in results if not f.done()]
    for _ in range(5):
        client.scene_version()
    assert client.compute_ik(FREE_TARGET, timeout=2.0).error_code.val == MoveItErrorCodes.SUCCESS
    assert not any(f.done() and f.result().status != ABORTED for f in held), "the services answered only once a tune goal had ended"
    for handle, future in zip(handles, results):
        if not future.done():
            client.wait(handle.cancel_goal_async(), 30)
    outcomes = [client.wait(f, 60) for f in results]
    # A third refusal may still have been on its way when the others were cancelled: then it ends
    # CANCELED, not ABORTED. Either way at most 1 + tune_queue_size goals were held.
    refused = [o for o in outcomes if o.status == ABORTED]
    assert all("tune queue full" in o.result.error_code.message for o in refused)
    assert len(refused) in (2, 3) and [o.status for o in outcomes].count(CANCELED) == 5 - len(refused)


def test_unreachable_tune_is_refused_before_tuning(client):
    accepted, status, result = client.tune((2.0, 0.0, 0.5), time_budget=5.0)
    assert accepted and status == ABORTED
    assert result.error_code.val == MoveItErrorCodes.NO_IK_SOLUTION and "unreachable" in result.error_code.message
    assert result.iterations == 0


@pytest.mark.parametrize("args, message", [
    (["-p", "max_solutions:=abc"], "parameter max_solutions must be of type integer"),
    (["-p", "position_tolerance:=-1.0"], "position_tolerance must be > 0"),
    (["-p", "static_frames:=['table 1 2']"], "name x y z"),
    (["-p", "solver_cpus:=every"], "solver_cpus must be 'auto', 'none' or CPU numbers"),
])
def test_bad_parameters_at_launch_give_one_line(args, message):
    proc = ServerProcess(["--ros-args", *args])
    try:
        proc.process.wait(timeout=60)
    finally:
        out = proc.stop()
    assert proc.process.returncode == 2
    assert message in out and "Traceback" not in out, out


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="solver_cpus: auto pins only with two CPUs or more")
def test_the_solver_process_has_a_cpu_of_its_own(client, server):
    """solver_cpus: auto: the highest CPU runs the first solver process alone; every node thread keeps
    off it, and the second solver process (solver_processes: 2, the overflow's) runs on the node's."""
    proc, _ = server
    node = proc.process.pid
    children = [int(c) for t in os.listdir(f"/proc/{node}/task") for c in open(f"/proc/{node}/task/{t}/children").read().split()]
    solver = [c for c in children if "spawn_main" in open(f"/proc/{c}/cmdline").read()]
    assert len(solver) == 2, children
    cpus = sorted(os.sched_getaffinity(0))
    assert sorted(tuple(sorted(os.sched_getaffinity(c))) for c in solver) == sorted([(cpus[-1],), tuple(cpus[:-1])])
    for tid in os.listdir(f"/proc/{node}/task"):
        assert os.sched_getaffinity(int(tid)) == set(cpus[:-1]), f"node thread {tid}"
    assert client.compute_ik(FREE_TARGET, timeout=0.5).error_code.val == MoveItErrorCodes.SUCCESS


def test_tune_scene_action_serves_the_scene_model(client):
    """~/tune_scene: a bad region is refused, an empty scene has nothing to tune; over the slot's goal
    region it reports feedback and the validation success before and after, and then serves that
    scene's requests from the scene model (when it validated measurably better than the prior), every answer
    valid by the oracle; a running scene tune can be cancelled."""
    accepted, status, result = client.tune_scene((0.5, 0.0, 0.5), (0.4, 0.0, 0.6), time_budget=1.0)
    assert accepted and status == ABORTED and result.error_code.val == MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS
    accepted, status, result = client.tune_scene(time_budget=1.0)
    assert accepted and status == ABORTED and "no obstacles" in result.error_code.message

    scene = load_scene("slot")
    assert client.apply(scene_objects(scene.obstacles)).success
    low, high = scene.regions[0]
    feedback = []
    accepted, status, result = client.tune_scene(low, high, time_budget=6.0, feedback=feedback)
    assert accepted and status == SUCCEEDED and result.error_code.val == MoveItErrorCodes.SUCCESS, result.error_code.message
    assert result.iterations >= 1 and result.elapsed_s > 0 and 1 <= len(feedback) <= 5
    assert 0 <= result.success_before <= 1 and 0 <= result.success_after <= 1
    assert feedback[-1].success_rate == pytest.approx(result.success_after)
    serves = "serves this scene's requests" in result.error_code.message
    target = scene.targets[0].tolist()
    answer = client.sample_ik(target, num_solutions=4, timeout=0.5, use_tuned=True)
    assert answer.error_code.val == MoveItErrorCodes.SUCCESS, answer.error_code.message
    assert ("from the scene model (scene" in answer.error_code.message) == serves, (answer.error_code.message, result.error_code.message)
    if not serves and "on the validation targets" in result.error_code.message:  # not better than the prior by two
        validation = SceneTuneConfig()  # standard errors of the validation's difference
        a, b, n = result.success_before, result.success_after, validation.validation_targets * validation.validation_samples
        assert b < a + serving_margin(a, b, n), (a, b)
    for js in answer.solutions:
        check_valid(js.name, js.position, target, scene.obstacles)
    plain = client.sample_ik(target, num_solutions=1, timeout=0.5, use_tuned=False)
    assert "from the prior" in plain.error_code.message
    for goal in scene.targets[:5].tolist():
        response = client.compute_ik(goal, timeout=0.1)
        if response.error_code.val == MoveItErrorCodes.SUCCESS:
            state = response.solution.joint_state
            check_valid(state.name, state.position, goal, scene.obstacles)

    accepted, status, result = client.tune_scene(low, high, time_budget=60.0, cancel_after=1.0)
    assert accepted and status == CANCELED and result.error_code.val == MoveItErrorCodes.PREEMPTED
