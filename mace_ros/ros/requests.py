"""IK request messages as typed values, and answers as MoveIt error codes.

Pure conversion (message classes, no DDS): the node's callbacks call it, tests call it directly. The
one validation of a request happens here and in `IKService.query`; a request that cannot be served
is a `RequestError` carrying the MoveIt code to answer.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from geometry_msgs.msg import Point, Quaternion
from moveit_msgs.msg import MoveItErrorCodes

from mace_ros.errors import InvalidInputError, UnknownFrameError
from mace_ros.ik.solver import Status
from mace_ros.ros.conversions import duration_to_seconds, seed_from_joint_state
from mace_ros.service.ik_service import Answer
from mace_ros.service.query import InvalidQueryError
from mace_ros.world.robot import RobotSpec
from mace_ros.world.rotation import quaternion_matrices

SOURCE = "mace_ik_server"

# What the edge answers for each part of a request that cannot be served (see `make_query`).
QUERY_ERROR_CODES = {
    "target": MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS,
    "rotation": MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS,
    "tolerance": MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS,
    "seed": MoveItErrorCodes.INVALID_ROBOT_STATE,
}


def error_code(val: int, message: str) -> MoveItErrorCodes:
    return MoveItErrorCodes(val=val, message=message, source=SOURCE)


class RequestError(Exception):
    """A request the node refuses, with the MoveIt error code to answer."""

    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code

    @staticmethod
    def from_query(error: InvalidQueryError) -> RequestError:
        return RequestError(QUERY_ERROR_CODES.get(error.part, MoveItErrorCodes.FAILURE), str(error))

    def as_code(self) -> MoveItErrorCodes:
        return error_code(self.code, str(self))


@dataclass(frozen=True)
class RequestReader:
    """Reads requests against the settings in force when it was made (the node makes a new one when
    a parameter changes, so a request sees one consistent set)."""

    robot: RobotSpec
    static_frames: dict[str, tuple[float, float, float]]  # frame -> its offset in the base frame
    group_name: str
    position_only_ik: bool

    def to_base(self, frame_id: str) -> tuple[float, float, float]:
        """A frame's offset in the base frame (UnknownFrameError for a frame it does not know)."""
        if frame_id in self.static_frames:
            return self.static_frames[frame_id]
        raise UnknownFrameError(f"unknown frame {frame_id!r}: use {self.robot.base_link!r} or one of the static_frames")

    def target(self, frame_id: str, point: Point) -> torch.Tensor:
        try:
            offset = self.to_base(frame_id)
        except UnknownFrameError as error:
            raise RequestError(MoveItErrorCodes.FRAME_TRANSFORM_FAILURE, str(error)) from None
        values = [point.x, point.y, point.z]
        if not all(math.isfinite(v) for v in values):
            raise RequestError(MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS, f"target position contains NaN or inf: {values}")
        return torch.tensor([v + o for v, o in zip(values, offset)], dtype=torch.float32)

    @staticmethod
    def rotation(orientation: Quaternion) -> torch.Tensor:
        """The target orientation in the base frame (static frames are translations)."""
        rotation = RequestReader.rotations([orientation])[0]
        if isinstance(rotation, RequestError):
            raise rotation
        return rotation

    @staticmethod
    def rotations(orientations: Sequence[Quaternion]) -> list[torch.Tensor | RequestError]:
        """Each orientation as `rotation` reads it, or its RequestError, all in one `quaternion_matrices` call
        (none for no orientations: a position-only request's, where that call cost 23 µs of the node's core)."""
        if not orientations:
            return []
        matrices, why = quaternion_matrices(np.array([[o.x, o.y, o.z, o.w] for o in orientations]).reshape(-1, 4))
        return [RequestError(MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS, f"target {reason}") if reason else matrix
                for matrix, reason in zip(matrices, why)]

    def seed(self, state) -> torch.Tensor | None:
        try:
            return seed_from_joint_state(state, self.robot.joint_names)
        except InvalidInputError as error:
            raise RequestError(MoveItErrorCodes.INVALID_ROBOT_STATE, str(error)) from None

    @staticmethod
    def timeout(duration) -> float:
        seconds = duration_to_seconds(duration)
        if seconds < 0:
            raise RequestError(MoveItErrorCodes.FAILURE, f"negative timeout {seconds} s")
        return seconds

    def position_ik(self, ik) -> dict[str, Any]:
        """A PositionIKRequest as the query's fields (target, rotation, seed_q, avoid_collisions), or a RequestError."""
        fields = self.position_iks([ik])[0]
        if isinstance(fields, RequestError):
            raise fields
        return fields

    def position_iks(self, goals: Sequence[Any]) -> list[dict[str, Any] | RequestError]:
        """Each PositionIKRequest as `position_ik` reads it, or its RequestError; the orientations are
        turned into rotations together (one SciPy call for a batch's goals)."""
        read: list[dict[str, Any] | RequestError] = []
        orientations: list[tuple[int, Quaternion]] = []
        for k, ik in enumerate(goals):
            try:
                fields, orientation = self._goal(ik)
            except RequestError as error:
                read.append(error)
                continue
            read.append(fields)
            if orientation is not None:
                orientations.append((k, orientation))
        for (k, _), rotation in zip(orientations, self.rotations([o for _, o in orientations])):
            if isinstance(rotation, RequestError):
                read[k] = rotation
            else:
                read[k]["rotation"] = rotation
        return read

    def _goal(self, ik) -> tuple[dict[str, Any], Quaternion | None]:
        """One goal's fields but its rotation, and the orientation to read (None: position only)."""
        if ik.group_name not in ("", self.group_name):
            raise RequestError(MoveItErrorCodes.INVALID_GROUP_NAME, f"unknown group {ik.group_name!r}; this server solves {self.group_name!r}")
        tip = self.robot.tip_link
        bad = [name for name in [ik.ik_link_name, *ik.ik_link_names] if name not in ("", tip)]
        if bad:
            raise RequestError(MoveItErrorCodes.INVALID_LINK_NAME, f"unknown IK link {bad[0]!r}; this server solves for {tip!r}")
        if len(ik.pose_stamped_vector) > 1 or len(ik.ik_link_names) > 1:
            raise RequestError(MoveItErrorCodes.INVALID_LINK_NAME, "only one IK link (the tip) is supported")
        pose = ik.pose_stamped_vector[0] if ik.pose_stamped_vector else ik.pose_stamped
        target = self.target(pose.header.frame_id, pose.pose.position)
        c = ik.constraints
        if c.joint_constraints or c.position_constraints or c.orientation_constraints or c.visibility_constraints:
            raise RequestError(MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS, "ik_request.constraints are not supported: this server "
                               "solves the pose within position_tolerance and orientation_tolerance (leave constraints empty)")
        if ik.robot_state.attached_collision_objects:
            raise RequestError(MoveItErrorCodes.INVALID_ROBOT_STATE, "robot_state.attached_collision_objects are not taken per "
                               "request: attach objects through planning_scene, attached_collision_object or apply_planning_scene")
        fields = {"target": target, "rotation": None, "seed_q": self.seed(ik.robot_state.joint_state),
                  "avoid_collisions": ik.avoid_collisions, "use_tuned": True}
        return fields, None if self.position_only_ik else pose.pose.orientation


def answer_code(answer: Answer) -> MoveItErrorCodes:
    """The MoveIt code and message of an answer: SUCCESS with the best errors, TIMED_OUT (the time
    ran out, or the request was shed), NO_IK_SOLUTION with its cause, FAILURE on an internal error."""
    if answer.error:
        return error_code(MoveItErrorCodes.FAILURE, f"internal error: {answer.error}")
    if answer.result is None:
        return error_code(MoveItErrorCodes.TIMED_OUT, f"timed out: {answer.timed_out} (scene {answer.scene_version})")
    result = answer.result
    if result.status is Status.OVERLOADED:
        return error_code(MoveItErrorCodes.TIMED_OUT, f"timed out: {result.message} (scene {answer.scene_version})")
    if result.status is Status.TIMED_OUT:
        return error_code(MoveItErrorCodes.TIMED_OUT, f"timed out: {result.message}")
    if result.ok:
        errors = f"position error {float(result.errors[0]) * 1000:.2f} mm"
        if result.orientation_errors is not None:
            errors += f", orientation error {float(result.orientation_errors[0]):.4f} rad"
        return error_code(MoveItErrorCodes.SUCCESS, f"{result.message} from the {answer.source}, verified in scene "
                                                    f"{answer.scene_version}; best: {errors}")
    return error_code(MoveItErrorCodes.NO_IK_SOLUTION, f"no IK solution ({result.status.value}): {result.message}")
