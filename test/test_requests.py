"""Request messages into typed values and answers into MoveIt codes, without DDS: every way a
request can be refused gets its own code and says why, and the parameters' validation names the bad one."""

from __future__ import annotations

import math

import pytest
import torch
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import Point, PoseStamped, Quaternion
from moveit_msgs.msg import MoveItErrorCodes, PositionIKRequest, PositionConstraint
from sensor_msgs.msg import JointState

from mace_ros.errors import InvalidInputError, UnknownFrameError
from mace_ros.ik.solver import SolveResult, Status
from mace_ros.ros.parameters import PARAMETERS, launch_settings, parse_frames, settings_from
from mace_ros.ros.requests import RequestError, RequestReader, answer_code
from mace_ros.service.ik_service import Answer
from mace_ros.world.robot import RobotSpec

pytestmark = pytest.mark.unit
SPEC = RobotSpec.from_yaml()
READER = RequestReader(SPEC, parse_frames(["table 0.5 0 0.2"], SPEC.base_link), SPEC.group_name, position_only_ik=False)


def ik_request(**changes) -> PositionIKRequest:
    ik = PositionIKRequest(group_name=SPEC.group_name, avoid_collisions=True)
    ik.pose_stamped = PoseStamped()
    ik.pose_stamped.header.frame_id = SPEC.base_link
    ik.pose_stamped.pose.position = Point(x=0.5, y=0.0, z=0.4)
    ik.pose_stamped.pose.orientation = Quaternion(x=1.0, y=0.0, z=0.0, w=0.0)
    for name, value in changes.items():
        setattr(ik, name, value)
    return ik


def refusal(call) -> RequestError:
    with pytest.raises(RequestError) as caught:
        call()
    return caught.value


def test_a_good_request_becomes_typed_fields_in_the_base_frame():
    fields = READER.position_ik(ik_request())
    assert torch.allclose(fields["target"], torch.tensor([0.5, 0.0, 0.4]))
    assert fields["rotation"].shape == (3, 3) and fields["seed_q"] is None and fields["avoid_collisions"]
    ik = ik_request()
    ik.pose_stamped.header.frame_id = "table"
    assert torch.allclose(READER.position_ik(ik)["target"], torch.tensor([1.0, 0.0, 0.6]))
    assert READER.position_ik(ik_request(group_name=""))["target"] is not None, "an empty group is the server's"


def test_position_only_ik_ignores_the_orientation():
    reader = RequestReader(SPEC, READER.static_frames, SPEC.group_name, position_only_ik=True)
    ik = ik_request()
    ik.pose_stamped.pose.orientation = Quaternion(x=0.0, y=0.0, z=0.0, w=0.0)  # invalid, but not read
    assert reader.position_ik(ik)["rotation"] is None


@pytest.mark.parametrize("bad, code, says", [
    (dict(group_name="left_arm"), MoveItErrorCodes.INVALID_GROUP_NAME, "unknown group"),
    (dict(ik_link_name="panda_link3"), MoveItErrorCodes.INVALID_LINK_NAME, "unknown IK link"),
    (dict(ik_link_names=["panda_hand", "panda_hand"]), MoveItErrorCodes.INVALID_LINK_NAME, "only one IK link"),
    ("frame", MoveItErrorCodes.FRAME_TRANSFORM_FAILURE, "unknown frame"),
    ("nan", MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS, "NaN or inf"),
    ("quaternion", MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS, "target"),
    ("constraints", MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS, "constraints are not supported"),
    ("seed", MoveItErrorCodes.INVALID_ROBOT_STATE, ""),
])
def test_each_bad_part_of_a_request_gets_its_own_code(bad, code, says):
    ik = ik_request(**bad) if isinstance(bad, dict) else ik_request()
    if bad == "frame":
        ik.pose_stamped.header.frame_id = "camera"
    elif bad == "nan":
        ik.pose_stamped.pose.position.x = math.nan
    elif bad == "quaternion":
        ik.pose_stamped.pose.orientation = Quaternion(x=0.0, y=0.0, z=0.0, w=0.0)
    elif bad == "constraints":
        ik.constraints.position_constraints = [PositionConstraint()]
    elif bad == "seed":
        ik.robot_state.joint_state = JointState(name=list(SPEC.joint_names), position=[math.nan] * SPEC.dof)
    error = refusal(lambda: READER.position_ik(ik))
    assert error.code == code and says in str(error)
    assert error.as_code().val == code and error.as_code().source


def test_a_negative_timeout_is_refused_and_an_unknown_frame_is_an_unknown_frame_error():
    assert READER.timeout(Duration(sec=0, nanosec=50_000_000)) == pytest.approx(0.05)
    assert refusal(lambda: READER.timeout(Duration(sec=-1))).code == MoveItErrorCodes.FAILURE
    with pytest.raises(UnknownFrameError):  # what the planning scene's edits expect
        READER.to_base("camera")


def result(status: Status, found: int) -> SolveResult:
    solutions = torch.zeros(found, SPEC.dof)
    return SolveResult(status, f"{found} of 1 solutions", solutions, torch.full((found,), 1e-4), scene_version=3)


@pytest.mark.parametrize("answer, code", [
    (Answer(None, "", 3, error="boom"), MoveItErrorCodes.FAILURE),
    (Answer(None, "", 3, timed_out="waited 90 ms"), MoveItErrorCodes.TIMED_OUT),
    (Answer(result(Status.OVERLOADED, 0), "prior", 3), MoveItErrorCodes.TIMED_OUT),
    (Answer(result(Status.TIMED_OUT, 0), "prior", 3), MoveItErrorCodes.TIMED_OUT),
    (Answer(result(Status.NO_COLLISION_FREE, 0), "prior", 3), MoveItErrorCodes.NO_IK_SOLUTION),
    (Answer(result(Status.SUCCESS, 1), "prior", 3), MoveItErrorCodes.SUCCESS),
])
def test_every_answer_maps_to_one_moveit_code(answer, code):
    assert answer_code(answer).val == code


def defaults() -> dict:
    return {name: default for name, (default, _) in PARAMETERS.items()}


@pytest.mark.parametrize("name, value, says", [
    ("collision_padding", -0.01, "collision_padding"),
    ("collision_padding", math.nan, "collision_padding"),
    ("torch_threads", 0, "torch_threads"),
    ("scene_model.default_budget", 0.0, "scene_model.default_budget"),
    ("static_frames", ["table 0.5 0"], "static_frames"),
    ("static_frames", ["table 0.5 0 nan"], "finite"),
])
def test_a_bad_live_parameter_is_named(name, value, says):
    with pytest.raises(InvalidInputError, match=says):
        settings_from({**defaults(), name: value}, SPEC.base_link)


@pytest.mark.parametrize("name, value", [("executor_threads", 2), ("device", "tpu"), ("prior_precision", "int8")])
def test_a_bad_launch_parameter_is_named(name, value):
    with pytest.raises(InvalidInputError, match=name):
        launch_settings({**defaults(), name: value})
