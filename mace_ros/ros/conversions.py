"""ROS messages <-> core types. Every malformed field raises InvalidInputError with the reason."""

from __future__ import annotations

import math

import numpy as np
import torch
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import Pose as PoseMsg
from geometry_msgs.msg import Quaternion
from sensor_msgs.msg import JointState
from shape_msgs.msg import Mesh, SolidPrimitive

from mace_ros.errors import InvalidInputError
from mace_ros.world.collision import AddObject, AppendObject, Edit, MoveObject, RemoveObject
from mace_ros.world.rotation import as_quaternion
from mace_ros.world.shapes import Obstacle, Pose, Primitive, TriangleMesh
from moveit_msgs.msg import CollisionObject

PRIMITIVE_KINDS = {SolidPrimitive.BOX: "box", SolidPrimitive.SPHERE: "sphere", SolidPrimitive.CYLINDER: "cylinder", SolidPrimitive.CONE: "cone"}


def duration_to_seconds(d: Duration) -> float:
    """Exact to the nanosecond; negative durations stay negative (the caller rejects them)."""
    return d.sec + d.nanosec * 1e-9


def pose_from_msg(msg: PoseMsg) -> Pose:
    p, o = msg.position, msg.orientation
    return Pose((p.x, p.y, p.z), (o.x, o.y, o.z, o.w))


def rotation_to_msg(rotation: torch.Tensor) -> Quaternion:
    x, y, z, w = as_quaternion(rotation).tolist()
    return Quaternion(x=x, y=y, z=z, w=w)


def pose_to_msg(pose: Pose) -> PoseMsg:
    msg = PoseMsg()
    msg.position.x, msg.position.y, msg.position.z = pose.position
    msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = pose.orientation
    return msg


def _operation(msg: CollisionObject) -> int:
    op = msg.operation
    return op[0] if isinstance(op, (bytes, bytearray)) else int(op)


def _primitive(msg: SolidPrimitive, pose: PoseMsg) -> Primitive:
    if msg.type not in PRIMITIVE_KINDS:
        raise InvalidInputError(f"unsupported SolidPrimitive type {msg.type} (supported: box=1, sphere=2, cylinder=3, cone=4)")
    return Primitive(PRIMITIVE_KINDS[msg.type], tuple(msg.dimensions), pose_from_msg(pose))


def _mesh(msg: Mesh, pose: PoseMsg) -> TriangleMesh:
    vertices = np.array([[v.x, v.y, v.z] for v in msg.vertices], dtype=np.float64).reshape(-1, 3)
    triangles = np.array([list(t.vertex_indices) for t in msg.triangles], dtype=np.int64).reshape(-1, 3)
    return TriangleMesh(vertices, triangles, pose_from_msg(pose))


def edit_from_msg(msg: CollisionObject, frame_to_base) -> Edit:
    """One CollisionObject → one scene edit (MoveIt's semantics: shape poses relative to `pose`)."""
    if not msg.id:
        raise InvalidInputError("collision object has an empty id")
    op = _operation(msg)
    if op == CollisionObject.REMOVE[0]:
        return RemoveObject(msg.id)
    offset = frame_to_base(msg.header.frame_id)
    pose = pose_from_msg(msg.pose)
    pose = Pose(tuple(float(a + b) for a, b in zip(pose.position, offset)), pose.orientation)
    if op == CollisionObject.MOVE[0]:
        return MoveObject(msg.id, pose)
    if op not in (CollisionObject.ADD[0], CollisionObject.APPEND[0]):
        raise InvalidInputError(f"collision object {msg.id!r}: unknown operation {op}")
    if len(msg.primitives) != len(msg.primitive_poses):
        raise InvalidInputError(f"collision object {msg.id!r}: {len(msg.primitives)} primitives but {len(msg.primitive_poses)} primitive_poses")
    if len(msg.meshes) != len(msg.mesh_poses):
        raise InvalidInputError(f"collision object {msg.id!r}: {len(msg.meshes)} meshes but {len(msg.mesh_poses)} mesh_poses")
    if len(msg.subframe_names) != len(msg.subframe_poses):
        raise InvalidInputError(
            f"collision object {msg.id!r}: {len(msg.subframe_names)} subframe_names but {len(msg.subframe_poses)} subframe_poses"
        )
    if msg.planes:
        raise InvalidInputError(f"collision object {msg.id!r}: planes are not supported (use a large thin box)")
    try:
        obstacle = Obstacle(
            msg.id,
            pose,
            tuple(_primitive(p, q) for p, q in zip(msg.primitives, msg.primitive_poses)),
            tuple(_mesh(m, q) for m, q in zip(msg.meshes, msg.mesh_poses)),
        )
    except InvalidInputError as error:
        raise InvalidInputError(f"collision object {msg.id!r}: {error}") from None
    return AddObject(obstacle) if op == CollisionObject.ADD[0] else AppendObject(obstacle)


def joint_state(names: tuple[str, ...], q: torch.Tensor, stamp=None) -> JointState:
    msg = JointState()
    if stamp is not None:
        msg.header.stamp = stamp
    msg.name = list(names)
    msg.position = [float(v) for v in q.tolist()]
    return msg


def seed_from_joint_state(msg: JointState, names: tuple[str, ...]) -> torch.Tensor | None:
    """The arm's joints from a (possibly larger) JointState; None when it is empty."""
    if not msg.name and not msg.position:
        return None
    if len(msg.name) != len(msg.position):
        raise InvalidInputError(f"robot_state has {len(msg.name)} joint names but {len(msg.position)} positions")
    values = dict(zip(msg.name, msg.position))
    missing = [n for n in names if n not in values]
    if missing:
        raise InvalidInputError(f"robot_state lacks joints {missing}")
    q = [values[n] for n in names]
    if not all(math.isfinite(v) for v in q):
        raise InvalidInputError("robot_state contains NaN or inf")
    return torch.tensor(q, dtype=torch.float32)
