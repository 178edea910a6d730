"""An independent judge of IK answers: Pinocchio + Coal on an arm's official description (the
franka_description Panda by default; any arm example-robot-data ships, such as the UR5).

The bench must not trust the pipeline it measures, so this module shares no code with it: the robot
comes from example-robot-data's URDF and SRDF through Pinocchio's own loaders (collision meshes as
Coal BVH triangle models, the SRDF's disabled pairs removed), kinematics are Pinocchio's, and
obstacles are rebuilt here from their raw numbers (position, quaternion, SolidPrimitive dimensions,
mesh vertices and triangles) with Pinocchio's own pose algebra. Objects the robot holds ride on their
link's frame and are checked with MoveIt's rule: against every obstacle, every link but their own and
their touch links, and objects held on other links. Zero padding: a configuration collides when any
checked pair touches or overlaps.
"""

from __future__ import annotations

import importlib.metadata
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import coal
import numpy as np
import pinocchio as pin

ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
FINGER_OPENING = 0.04  # metres per finger: the node holds the gripper open
# Radians of slack on the limits: answers computed in float32 sit on a limit rounded to float32,
# up to 1.2e-7 rad beyond the float64 value; anything further out is outside the limits.
LIMIT_SLACK = 1e-6


@dataclass(frozen=True)
class OracleRobot:
    """The arm the oracle judges: its official files, the joints answers give, and the frames."""

    urdf: Path
    srdf: Path
    package_dir: Path  # where `package://` URIs resolve
    arm_joints: tuple[str, ...]
    base_frame: str
    tip_frame: str
    held_joints: dict[str, float] = field(default_factory=dict)  # joints off the arm, at these values


def example_robot(folder: str, urdf: str, srdf: str, arm_joints: Sequence[str], base_frame: str, tip_frame: str,
                  held_joints: dict[str, float] | None = None) -> OracleRobot:
    """An arm from the files example-robot-data installs."""
    share = Path(str(importlib.metadata.distribution("example-robot-data").locate_file("cmeel.prefix/share")))
    robot = share / "example-robot-data" / "robots" / folder
    return OracleRobot(robot / "urdf" / urdf, robot / "srdf" / srdf, share, tuple(arm_joints), base_frame, tip_frame,
                       dict(held_joints or {}))


def panda(finger_opening: float = FINGER_OPENING) -> OracleRobot:
    return example_robot("panda_description", "panda.urdf", "panda.srdf", ARM_JOINTS, "panda_link0", "panda_hand",
                         {name: finger_opening for name in FINGER_JOINTS})


def ur5() -> OracleRobot:
    joints = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint")
    return example_robot("ur_description", "ur5_robot.urdf", "ur5.srdf", joints, "base_link", "tool0")


def xarm7() -> OracleRobot:
    return example_robot("xarm_description", "xarm7.urdf", "xarm7.srdf", tuple(f"joint{i}" for i in range(1, 8)), "link_base", "link_eef")


ROBOTS = {"panda": panda, "ur5": ur5, "xarm7": xarm7}  # the arms benchmark scenes may name (`robot:` in a scene file)


def arm_config(js, joints: Sequence[str] = ARM_JOINTS) -> np.ndarray:
    """A JointState's arm joints in the oracle's order (a missing joint makes the answer invalid)."""
    by_name = dict(zip(js.name, js.position))
    return np.array([by_name.get(n, np.nan) for n in joints], dtype=float)


class _PoseLike(Protocol):
    position: Sequence[float]
    orientation: Sequence[float]  # x, y, z, w


class _PrimitiveLike(Protocol):
    kind: str
    dimensions: Sequence[float]
    pose: _PoseLike


class _MeshLike(Protocol):
    vertices: np.ndarray  # (V, 3)
    triangles: np.ndarray  # (T, 3)
    pose: _PoseLike


class ObstacleLike(Protocol):
    """What the oracle reads from an obstacle: plain numbers, in MoveIt CollisionObject semantics."""

    id: str
    pose: _PoseLike
    primitives: Sequence[_PrimitiveLike]
    meshes: Sequence[_MeshLike]


class AttachedLike(Protocol):
    """An object the robot holds (MoveIt AttachedCollisionObject): `obstacle.pose` is in `link`'s frame."""

    link: str
    obstacle: ObstacleLike
    touch_links: Iterable[str]


class _Pose:
    def __init__(self, position: Sequence[float], orientation: Sequence[float]):
        self.position, self.orientation = position, orientation


def _se3(pose: _PoseLike) -> pin.SE3:
    xyzquat = np.array([*pose.position, *pose.orientation], dtype=float)
    xyzquat[3:] /= np.linalg.norm(xyzquat[3:])
    return pin.XYZQUATToSE3(xyzquat)


def _solid(kind: str, d: Sequence[float]) -> coal.ShapeBase:
    """shape_msgs/SolidPrimitive → Coal: box full sizes, sphere (r), cylinder and cone (height, radius) about z."""
    if kind == "box":
        return coal.Box(float(d[0]), float(d[1]), float(d[2]))
    if kind == "sphere":
        return coal.Sphere(float(d[0]))
    if kind == "cylinder":
        return coal.Cylinder(float(d[1]), float(d[0]))
    if kind == "cone":  # Coal's cone, like SolidPrimitive's, is centred at mid-height with the tip at +z
        return coal.Cone(float(d[1]), float(d[0]))
    raise ValueError(f"the oracle knows no primitive {kind!r}")


def _mesh(vertices: np.ndarray, triangles: np.ndarray) -> coal.BVHModelOBBRSS:
    model = coal.BVHModelOBBRSS()
    model.beginModel(len(triangles), len(vertices))
    model.addVertices(np.asarray(vertices, dtype=float))
    model.addTriangles(np.asarray(triangles, dtype=int))
    model.endModel()
    return model


def _geometries(obstacle: ObstacleLike) -> list[tuple[pin.SE3, coal.CollisionGeometry]]:
    """Each shape of an obstacle with its placement relative to the obstacle's pose."""
    shapes = [(_se3(p.pose), _solid(p.kind, p.dimensions)) for p in obstacle.primitives]
    return shapes + [(_se3(m.pose), _mesh(m.vertices, m.triangles)) for m in getattr(obstacle, "meshes", ())]


class Oracle:
    """FK, limits and zero-padding collision checks of an official arm (default: the Panda) among obstacles."""

    def __init__(self, obstacles: Iterable[ObstacleLike] = (), finger_opening: float = FINGER_OPENING,
                 attached: Iterable[AttachedLike] = (), robot: OracleRobot | None = None):
        robot = robot or panda(finger_opening)
        self.robot = robot
        self.model, self.geom = pin.buildModelsFromUrdf(str(robot.urdf), package_dirs=[str(robot.package_dir)],
                                                        geometry_types=pin.GeometryType.COLLISION)
        self.geom.addAllCollisionPairs()
        pin.removeCollisionPairs(self.model, self.geom, str(robot.srdf))
        robot_geoms = range(self.geom.ngeoms)
        robot_link = [self.model.frames[g.parentFrame].name for g in self.geom.geometryObjects]
        self.obstacle_names: list[str] = []
        obstacle_geoms = []
        for obstacle in obstacles:
            placement = _se3(obstacle.pose)
            for k, (pose, shape) in enumerate(_geometries(obstacle)):
                name = f"obstacle:{obstacle.id}:{k}"
                gid = self.geom.addGeometryObject(pin.GeometryObject(name, 0, 0, placement * pose, shape))
                self.obstacle_names.append(name)
                obstacle_geoms.append(gid)
                for rid in robot_geoms:
                    self.geom.addCollisionPair(pin.CollisionPair(rid, gid))
        held_geoms: list[tuple[str, int]] = []  # (link, geometry id)
        for held in attached:
            if not self.model.existFrame(held.link):
                raise ValueError(f"the oracle's robot has no link {held.link!r}")
            frame_id = self.model.getFrameId(held.link)
            frame = self.model.frames[frame_id]
            allowed = {held.link, *held.touch_links}
            placement = frame.placement * _se3(held.obstacle.pose)  # in the frame's joint
            for k, (pose, shape) in enumerate(_geometries(held.obstacle)):
                gid = self.geom.addGeometryObject(pin.GeometryObject(
                    f"attached:{held.obstacle.id}:{k}", frame.parentJoint, frame_id, placement * pose, shape))
                pairs = [rid for rid in robot_geoms if robot_link[rid] not in allowed] + obstacle_geoms
                pairs += [other for link, other in held_geoms if link != held.link]
                for other in pairs:
                    self.geom.addCollisionPair(pin.CollisionPair(other, gid))
                held_geoms.append((held.link, gid))
        self.data = self.model.createData()
        self.geom_data = pin.GeometryData(self.geom)
        self.tip = self.model.getFrameId(robot.tip_frame)
        self.base = self.model.getFrameId(robot.base_frame)
        self._arm_idx = np.array([self.model.idx_qs[self.model.getJointId(n)] for n in robot.arm_joints])
        self._q0 = pin.neutral(self.model)
        for name, value in robot.held_joints.items():
            self._q0[self.model.idx_qs[self.model.getJointId(name)]] = value
        self.lower = self.model.lowerPositionLimit[self._arm_idx].copy()
        self.upper = self.model.upperPositionLimit[self._arm_idx].copy()

    @property
    def n_collision_pairs(self) -> int:
        return len(self.geom.collisionPairs)

    def _full(self, q: Sequence[float]) -> np.ndarray:
        full = self._q0.copy()
        full[self._arm_idx] = np.asarray(q, dtype=float)
        return full

    def _tip(self, full: np.ndarray) -> np.ndarray:
        """The tip frame's origin in the base frame (which need not be the world frame)."""
        pin.framesForwardKinematics(self.model, self.data, full)
        return (self.data.oMf[self.base].inverse() * self.data.oMf[self.tip]).translation.copy()

    def fk(self, q: Sequence[float] | np.ndarray) -> np.ndarray:
        """(dof,) → (3,), or (B, dof) → (B, 3): tip position in the base frame."""
        q = np.asarray(q, dtype=float)
        if q.ndim == 1:
            return self._tip(self._full(q))
        return np.stack([self._tip(self._full(c)) for c in q]) if len(q) else np.empty((0, 3))

    def tip_pose(self, q: Sequence[float]) -> np.ndarray:
        """(dof,) → (4, 4): the tip's pose in the base frame, for judging full-pose answers."""
        pin.framesForwardKinematics(self.model, self.data, self._full(q))
        return (self.data.oMf[self.base].inverse() * self.data.oMf[self.tip]).homogeneous.copy()

    def position_jacobian(self, q: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """(tip position (3,), d tip / d arm joints (3, dof)) in the base frame, for the certifier's DLS."""
        full = self._full(q)
        tip = self._tip(full)
        jac = pin.computeFrameJacobian(self.model, self.data, full, self.tip, pin.LOCAL_WORLD_ALIGNED)[:3, self._arm_idx]
        return tip, self.data.oMf[self.base].rotation.T @ jac

    def pose_jacobian(self, q: Sequence[float]) -> tuple[pin.SE3, np.ndarray]:
        """(the tip's pose in the base frame, d tip twist / d arm joints (6, dof) in the tip's own frame)."""
        full = self._full(q)
        pin.framesForwardKinematics(self.model, self.data, full)
        tip = self.data.oMf[self.base].inverse() * self.data.oMf[self.tip]
        jac = pin.computeFrameJacobian(self.model, self.data, full, self.tip, pin.LOCAL)[:, self._arm_idx]
        return tip, jac

    def within_limits(self, q: Sequence[float]) -> bool:
        q = np.asarray(q, dtype=float)
        return bool(np.all(q >= self.lower - LIMIT_SLACK) and np.all(q <= self.upper + LIMIT_SLACK))

    def _collides_one(self, q: Sequence[float]) -> bool:
        return bool(pin.computeCollisions(self.model, self.data, self.geom, self.geom_data, self._full(q), True))

    def collides(self, q: Sequence[float] | np.ndarray) -> bool | np.ndarray:
        """Any checked self pair (SRDF) or robot–obstacle pair in contact; batched over rows."""
        q = np.asarray(q, dtype=float)
        if q.ndim == 1:
            return self._collides_one(q)
        return np.array([self._collides_one(c) for c in q], dtype=bool)

    def colliding_pairs(self, q: Sequence[float]) -> list[tuple[str, str]]:
        """Names of the pairs in contact at q (for diagnosing a disagreement)."""
        pin.computeCollisions(self.model, self.data, self.geom, self.geom_data, self._full(q), False)
        names = [g.name for g in self.geom.geometryObjects]
        return [(names[p.first], names[p.second]) for p, r in zip(self.geom.collisionPairs, self.geom_data.collisionResults)
                if r.isCollision()]

    def valid_one(self, q: Sequence[float], target: Sequence[float], tol: float = 1e-3) -> bool:
        """Official limits, tip within `tol` of `target`, collision-free: what every answer must be."""
        q = np.asarray(q, dtype=float)
        if q.shape != (len(self.robot.arm_joints),) or not np.all(np.isfinite(q)) or not self.within_limits(q):
            return False
        if np.linalg.norm(self._tip(self._full(q)) - np.asarray(target, dtype=float)) > tol:
            return False
        return not self._collides_one(q)

    def pose_errors(self, q: Sequence[float], position: Sequence[float], orientation: Sequence[float]) -> tuple[float, float]:
        """(metres, radians) between the tip at q and the pose (position, unit quaternion x, y, z, w)
        in the base frame; the angle is |log3(R_goalᵀ R)|, Pinocchio's own log map."""
        tip = pin.SE3(self.tip_pose(q))
        goal = _se3(_Pose(position, orientation))
        return float(np.linalg.norm(tip.translation - goal.translation)), float(np.linalg.norm(pin.log3(goal.rotation.T @ tip.rotation)))

    def valid_pose_one(self, q: Sequence[float], position: Sequence[float], orientation: Sequence[float],
                       tol: float = 1e-3, angle_tol: float = 0.01) -> bool:
        """Official limits, tip within `tol` m and `angle_tol` rad of the pose, collision-free: a full-pose answer."""
        q = np.asarray(q, dtype=float)
        if q.shape != (len(self.robot.arm_joints),) or not np.all(np.isfinite(q)) or not self.within_limits(q):
            return False
        distance, angle = self.pose_errors(q, position, orientation)
        if not (distance <= tol and angle <= angle_tol):
            return False
        return not self._collides_one(q)

    def valid(self, q: Sequence[float] | np.ndarray, target: Sequence[float], tol: float = 1e-3) -> bool | np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.ndim == 1:
            return self.valid_one(q, target, tol)
        return np.array([self.valid_one(c, target, tol) for c in q], dtype=bool)
