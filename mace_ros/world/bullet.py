"""The PyBullet screen: a fast, conservative collision test (each link mesh as its convex hull) for
the paper's tuning score and for training-data generation. The solver never uses it, so a world
connects PyBullet only when something asks it for this screen.

One PyBullet DIRECT client per screen; PyBullet is not thread-safe, so its owner calls it under a lock.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pybullet as pb

from mace_ros.world.robot import RobotModel, urdf_with_absolute_meshes
from mace_ros.world.shapes import Obstacle, Primitive, TriangleMesh, cone_mesh

PARKING = (0.0, 0.0, -1000.0)  # where bodies out of use wait: no query reaches this far


class BulletScreen:
    """The robot and a copy of the world's obstacles in PyBullet, brought up to date by `sync`."""

    def __init__(self, robot: RobotModel):
        self._client = pb.connect(pb.DIRECT)
        c = self._client
        self._robot_id = pb.loadURDF(str(urdf_with_absolute_meshes(robot.spec.urdf_path)), useFixedBase=False,
                                     flags=pb.URDF_USE_SELF_COLLISION, physicsClientId=c)
        link_index = {pb.getBodyInfo(self._robot_id, physicsClientId=c)[0].decode(): -1}
        joint_index: dict[str, int] = {}
        for j in range(pb.getNumJoints(self._robot_id, physicsClientId=c)):
            info = pb.getJointInfo(self._robot_id, j, physicsClientId=c)
            joint_index[info[1].decode()] = j
            link_index[info[12].decode()] = j
        self._joint_ids = [joint_index[name] for name in robot.spec.joint_names]
        for name, value in robot.spec.fixed_joints.items():
            pb.resetJointState(self._robot_id, joint_index[name], value, physicsClientId=c)
        self._checked_self_pairs: set[tuple[int, int]] = set()
        for a, b in robot.spec.self_collision_pairs:
            ia, ib = link_index[a], link_index[b]
            self._checked_self_pairs |= {(ia, ib), (ib, ia)}
        self._obstacles: dict[str, Obstacle] = {}
        self._version = -1
        self._bodies: dict[str, list[tuple[int, int]]] = {}  # obstacle id → (body, collision shape)
        self._body_owner: dict[int, str] = {}
        self._shapes: dict[tuple, int] = {}  # geometry → PyBullet collision shape
        self._parked: dict[int, list[int]] = {}  # shape → bodies out of use, far below the scene

    def sync(self, version: int, obstacles: dict[str, Obstacle]) -> None:
        """Hold the obstacles of scene `version` (a no-op when it already does)."""
        if version == self._version:
            return
        for obstacle_id in {i for i in set(self._obstacles) | set(obstacles) if self._obstacles.get(i) is not obstacles.get(i)}:
            self._drop_bodies(obstacle_id)
            if obstacle_id in obstacles:
                self._create_bodies(obstacles[obstacle_id])
        self._obstacles, self._version = dict(obstacles), version

    def collides(self, q: np.ndarray, include_world: bool, padding: float) -> np.ndarray:
        """(B, dof) → (B,) bool: a checked self pair penetrates or, with `include_world`, an obstacle is
        closer than `padding`."""
        return np.array([self._collides_one(config, include_world, padding) for config in q], dtype=bool)

    def body_poses(self, obstacle_id: str) -> list[tuple[tuple[float, ...], tuple[float, ...]]]:
        """(position, quaternion xyzw) of each of the obstacle's bodies, as PyBullet holds them."""
        return [pb.getBasePositionAndOrientation(body, physicsClientId=self._client) for body, _ in self._bodies.get(obstacle_id, [])]

    def counts(self) -> tuple[int, int]:
        """(collision shapes, bodies) alive in the client: bounded under churn, not growing."""
        return len(self._shapes), pb.getNumBodies(physicsClientId=self._client)

    def close(self) -> None:
        client, self._client = self._client, None
        # The id of a closed client is reused by the next connect: never disconnect it twice.
        if client is not None and pb.isConnected(client):
            pb.disconnect(client)

    def _collides_one(self, config: np.ndarray, include_world: bool, padding: float) -> bool:
        """Contact points only report penetration, so a padded world query asks for closest points per
        obstacle body, and only once the cheap contact pass found nothing."""
        c, robot = self._client, self._robot_id
        pb.resetJointStatesMultiDof(robot, self._joint_ids, [[v] for v in config], physicsClientId=c)
        pb.performCollisionDetection(physicsClientId=c)
        for contact in pb.getContactPoints(bodyA=robot, physicsClientId=c):
            body_b, link_a, link_b, distance = contact[2], contact[3], contact[4], contact[8]
            if body_b == robot:
                if (link_a, link_b) in self._checked_self_pairs and distance < 0:
                    return True
            elif include_world and body_b in self._body_owner and distance < padding:
                return True
        if include_world and padding > 0:
            for body in self._body_owner:
                if pb.getClosestPoints(robot, body, padding, physicsClientId=c):
                    return True
        return False

    def _drop_bodies(self, obstacle_id: str) -> None:
        """Park the obstacle's bodies for reuse: PyBullet cannot free a shape once a body used it."""
        for body, shape in self._bodies.pop(obstacle_id, []):
            pb.resetBasePositionAndOrientation(body, PARKING, (0, 0, 0, 1), physicsClientId=self._client)
            self._parked.setdefault(shape, []).append(body)
            self._body_owner.pop(body, None)

    def _create_bodies(self, obstacle: Obstacle) -> None:
        bodies = []
        for shape, pose in obstacle.shapes_in_base():
            shape_id = self._collision_shape(shape)
            parked = self._parked.get(shape_id)
            if parked:
                body = parked.pop()
                pb.resetBasePositionAndOrientation(body, pose.position, pose.orientation, physicsClientId=self._client)
            else:
                body = pb.createMultiBody(baseMass=0, baseCollisionShapeIndex=shape_id, basePosition=pose.position,
                                          baseOrientation=pose.orientation, physicsClientId=self._client)
            bodies.append((body, shape_id))
            self._body_owner[body] = obstacle.id
        self._bodies[obstacle.id] = bodies

    def _collision_shape(self, shape: Primitive | TriangleMesh) -> int:
        """One PyBullet shape per distinct geometry, made once: scene churn reuses shapes and bodies."""
        if isinstance(shape, TriangleMesh):
            key = ("mesh", hashlib.sha1(shape.vertices.tobytes() + shape.triangles.tobytes()).hexdigest())
        else:
            key = (shape.kind, shape.dimensions)
        if key not in self._shapes:
            self._shapes[key] = self._new_shape(shape)
        return self._shapes[key]

    def _new_shape(self, shape: Primitive | TriangleMesh) -> int:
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
        return self._mesh_shape(*cone_mesh(d[0], d[1]))

    def _mesh_shape(self, vertices: np.ndarray, triangles: np.ndarray) -> int:
        return pb.createCollisionShape(pb.GEOM_MESH, vertices=vertices.tolist(), indices=triangles.reshape(-1).tolist(),
                                       flags=pb.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=self._client)
