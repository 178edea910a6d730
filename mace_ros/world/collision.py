"""The collision world: the robot and its obstacles in a PyBullet DIRECT client.

Every edit is validated in full before anything changes, so a refused edit leaves the world and its
version as they were. One lock guards the client: PyBullet is not thread-safe.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import pybullet as pb
import torch

from mace_ros.errors import InvalidInputError, UnknownObjectError
from mace_ros.world.exact import ExactChecker
from mace_ros.world.robot import RobotModel
from mace_ros.world.shapes import Obstacle, Pose, Primitive, TriangleMesh, cone_mesh


@dataclass(frozen=True)
class AddObject:
    """Add an object, replacing one with the same id (MoveIt's ADD)."""

    obstacle: Obstacle


@dataclass(frozen=True)
class AppendObject:
    """Add shapes to an object, creating it if absent (MoveIt's APPEND)."""

    obstacle: Obstacle


@dataclass(frozen=True)
class RemoveObject:
    id: str


@dataclass(frozen=True)
class MoveObject:
    id: str
    pose: Pose


Edit = AddObject | AppendObject | RemoveObject | MoveObject


def plan_edits(current: dict[str, Obstacle], edits: Iterable[Edit]) -> dict[str, Obstacle]:
    """The obstacle set after `edits`, or an error naming the first bad edit; `current` is untouched."""
    after = dict(current)
    for edit in edits:
        if isinstance(edit, AddObject):
            after[edit.obstacle.id] = edit.obstacle
        elif isinstance(edit, AppendObject):
            old = after.get(edit.obstacle.id)
            after[edit.obstacle.id] = old.appended(edit.obstacle) if old else edit.obstacle
        elif isinstance(edit, RemoveObject):
            if edit.id not in after:
                raise UnknownObjectError(f"cannot remove unknown object {edit.id!r}")
            del after[edit.id]
        elif isinstance(edit, MoveObject):
            if edit.id not in after:
                raise UnknownObjectError(f"cannot move unknown object {edit.id!r}")
            after[edit.id] = after[edit.id].moved(edit.pose)
        else:
            raise InvalidInputError(f"not a scene edit: {edit!r}")
    return after


class CollisionWorld:
    """Robot + obstacles; `collides(q)` answers self- and world-collision for a batch of configurations."""

    def __init__(self, robot: RobotModel, padding: float = 0.01, exact: bool = True):
        """`exact`: also build the FCL checker that `verify` uses (loading meshes takes ~0.5 s)."""
        if not padding >= 0 or not np.isfinite(padding):
            raise InvalidInputError(f"padding must be a finite non-negative distance, got {padding}")
        self.robot = robot
        self.padding = float(padding)
        self._lock = threading.RLock()
        self._client = pb.connect(pb.DIRECT)
        self._robot_id = pb.loadURDF(
            str(robot.spec.urdf_path), useFixedBase=False, flags=pb.URDF_USE_SELF_COLLISION, physicsClientId=self._client
        )
        self._link_index = {self._base_link_name(): -1}
        joint_index: dict[str, int] = {}
        for j in range(pb.getNumJoints(self._robot_id, physicsClientId=self._client)):
            info = pb.getJointInfo(self._robot_id, j, physicsClientId=self._client)
            joint_index[info[1].decode()] = j
            self._link_index[info[12].decode()] = j
        self._joint_ids = [joint_index[name] for name in robot.spec.joint_names]
        for name, value in robot.spec.fixed_joints.items():
            pb.resetJointState(self._robot_id, joint_index[name], value, physicsClientId=self._client)
        self._checked_self_pairs = set()
        for a, b in robot.spec.self_collision_pairs:
            ia, ib = self._link_index[a], self._link_index[b]
            self._checked_self_pairs |= {(ia, ib), (ib, ia)}
        self._obstacles: dict[str, Obstacle] = {}
        self._bodies: dict[str, list[int]] = {}
        self._body_owner: dict[int, str] = {}
        self._version = 0
        self._exact = ExactChecker(robot, padding=self.padding) if exact else None
        self._probe: int | None = None  # a tiny sphere for point-in-obstacle queries, made on first use

    def _base_link_name(self) -> str:
        return pb.getBodyInfo(self._robot_id, physicsClientId=self._client)[0].decode()

    # ---- scene -------------------------------------------------------------------------------
    @property
    def version(self) -> int:
        return self._version

    def obstacles(self) -> dict[str, Obstacle]:
        with self._lock:
            return dict(self._obstacles)

    def snapshot(self) -> tuple[int, dict[str, Obstacle]]:
        """Version and obstacles read together, so a caller never pairs one scene's id with another's."""
        with self._lock:
            return self._version, dict(self._obstacles)

    def apply(self, edits: Sequence[Edit]) -> int:
        """Apply all edits atomically (all or none) and return the new version (+1 per accepted call)."""
        with self._lock:
            after = plan_edits(self._obstacles, edits)
            changed = {i for i in set(after) | set(self._obstacles) if after.get(i) is not self._obstacles.get(i)}
            for obstacle_id in changed:
                self._drop_bodies(obstacle_id)
                if obstacle_id in after:
                    self._create_bodies(after[obstacle_id])
            self._obstacles = after
            if self._exact is not None:
                self._exact.set_obstacles(after)
            self._version += 1
            return self._version

    def add(self, obstacle: Obstacle) -> int:
        return self.apply([AddObject(obstacle)])

    def remove(self, obstacle_id: str) -> int:
        return self.apply([RemoveObject(obstacle_id)])

    def move(self, obstacle_id: str, pose: Pose) -> int:
        return self.apply([MoveObject(obstacle_id, pose)])

    def clear(self) -> int:
        with self._lock:
            return self.apply([RemoveObject(i) for i in self._obstacles])

    def _drop_bodies(self, obstacle_id: str) -> None:
        for body in self._bodies.pop(obstacle_id, []):
            pb.removeBody(body, physicsClientId=self._client)
            self._body_owner.pop(body, None)

    def _create_bodies(self, obstacle: Obstacle) -> None:
        bodies = []
        for shape, pose in obstacle.shapes_in_base():
            shape_id = self._collision_shape(shape)
            body = pb.createMultiBody(
                baseMass=0,
                baseCollisionShapeIndex=shape_id,
                basePosition=pose.position,
                baseOrientation=pose.orientation,
                physicsClientId=self._client,
            )
            bodies.append(body)
            self._body_owner[body] = obstacle.id
        self._bodies[obstacle.id] = bodies

    def _collision_shape(self, shape: Primitive | TriangleMesh) -> int:
        c = self._client
        if isinstance(shape, TriangleMesh):
            return self._mesh_shape(shape.vertices, shape.triangles)
        d = shape.dimensions
        if shape.kind == "box":
            return pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[v / 2 for v in d], physicsClientId=c)
        if shape.kind == "sphere":
            return pb.createCollisionShape(pb.GEOM_SPHERE, radius=d[0], physicsClientId=c)
        if shape.kind == "cylinder":
            return pb.createCollisionShape(pb.GEOM_CYLINDER, height=d[0], radius=d[1], physicsClientId=c)
        vertices, triangles = cone_mesh(d[0], d[1])
        return self._mesh_shape(vertices, triangles)

    def _mesh_shape(self, vertices: np.ndarray, triangles: np.ndarray) -> int:
        return pb.createCollisionShape(
            pb.GEOM_MESH,
            vertices=vertices.tolist(),
            indices=triangles.reshape(-1).tolist(),
            flags=pb.GEOM_FORCE_CONCAVE_TRIMESH,
            physicsClientId=self._client,
        )

    # ---- queries -----------------------------------------------------------------------------
    def collides(self, q: torch.Tensor | np.ndarray, include_world: bool = True) -> torch.Tensor:
        """(B, dof) → (B,) bool: True where the robot hits itself (checked pairs) or, optionally, an obstacle."""
        q_np = self.robot.as_batch(q).detach().cpu().double().numpy()
        out = np.zeros(len(q_np), dtype=bool)
        with self._lock:
            for i, config in enumerate(q_np):
                out[i] = self._collides_one(config, include_world)
        return torch.from_numpy(out).to(self.robot.device)

    def _collides_one(self, config: np.ndarray, include_world: bool) -> bool:
        """Self: penetration of a checked pair. World: any obstacle closer than `padding`.

        Contact points only report penetration, so a padded world query asks for closest points per
        obstacle body, and only once the cheap contact pass found nothing.
        """
        c, robot = self._client, self._robot_id
        pb.resetJointStatesMultiDof(robot, self._joint_ids, [[v] for v in config], physicsClientId=c)
        pb.performCollisionDetection(physicsClientId=c)
        for contact in pb.getContactPoints(bodyA=robot, physicsClientId=c):
            body_b, link_a, link_b, distance = contact[2], contact[3], contact[4], contact[8]
            if body_b == robot:
                if (link_a, link_b) in self._checked_self_pairs and distance < 0:
                    return True
            elif include_world and body_b in self._body_owner and distance < self.padding:
                return True
        if include_world and self.padding > 0:
            for body in self._body_owner:
                if pb.getClosestPoints(robot, body, self.padding, physicsClientId=c):
                    return True
        return False

    def verify(self, q: torch.Tensor | np.ndarray, include_world: bool = True) -> np.ndarray:
        """(B,) bool: True where python-fcl, independently of PyBullet, finds q collision-free."""
        with self._lock:
            if self._exact is None:
                raise RuntimeError("this world was built with exact=False: it cannot verify")
            return ~self._exact.collides(q, include_world=include_world)

    def obstacle_at(self, point: tuple[float, float, float]) -> str | None:
        """The id of an obstacle containing `point` (base frame), if any: such a target has no IK answer."""
        with self._lock:
            c = self._client
            if self._probe is None:
                shape = pb.createCollisionShape(pb.GEOM_SPHERE, radius=1e-4, physicsClientId=c)
                self._probe = pb.createMultiBody(0, shape, basePosition=point, physicsClientId=c)
            pb.resetBasePositionAndOrientation(self._probe, point, (0, 0, 0, 1), physicsClientId=c)
            for body, owner in self._body_owner.items():
                if pb.getClosestPoints(self._probe, body, 0.0, physicsClientId=c):
                    return owner
            return None

    def close(self) -> None:
        with self._lock:
            if self._client is not None and pb.isConnected(self._client):
                pb.disconnect(self._client)

    def __del__(self) -> None:  # a world dropped without close() must not leak its client
        try:
            self.close()
        except Exception:
            pass
