"""The collision world: the robot and its obstacles, seen by three checkers that load the same geometry.

- PyBullet (DIRECT client): the fast screen, `collides` (each link mesh as its convex hull, so it is
  conservative), for tuning scores and data generation.
- The sphere model and obstacle signed distances in torch: the clearance refinement descends.
- FCL on the real triangle meshes: `verify`, the exact check that decides every answer.

Every edit is validated in full before anything changes, so a refused edit leaves the world and its
version as they were. Each accepted edit publishes an immutable `Scene`; a solve that holds one checks
against it to the end, while later edits build the next. One lock guards the PyBullet client: PyBullet
is not thread-safe.
"""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import pybullet as pb
import torch

from mace_ros.errors import InvalidInputError, UnknownObjectError
from mace_ros.world.exact import ExactChecker, ObstacleSet
from mace_ros.world.robot import RobotModel, urdf_with_absolute_meshes
from mace_ros.world.shapes import Obstacle, Pose, Primitive, TriangleMesh, cone_mesh
from mace_ros.world.spheres import ObstacleField, RobotSpheres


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
PARKING = (0.0, 0.0, -1000.0)  # where bodies out of use wait: no query reaches this far


@dataclass(frozen=True, eq=False)
class Scene:
    """One version of the obstacles in every form the solver needs; never changed once published."""

    version: int
    obstacles: dict[str, Obstacle]
    exact: ObstacleSet
    field: ObstacleField

    def obstacle_containing(self, point: tuple[float, float, float]) -> str | None:
        """The id of an obstacle whose solid contains `point` (base frame), if any."""
        for obstacle in self.obstacles.values():
            for shape, pose in obstacle.shapes_in_base():
                if _contains(shape, pose, np.asarray(point, dtype=np.float64)):
                    return obstacle.id
        return None


def _contains(shape: Primitive | TriangleMesh, pose: Pose, point: np.ndarray) -> bool:
    m = pose.matrix()
    local = m[:3, :3].T @ (point - m[:3, 3])
    if isinstance(shape, TriangleMesh):
        import trimesh

        mesh = trimesh.Trimesh(shape.vertices, shape.triangles, process=False)
        return bool(mesh.is_watertight and mesh.contains(local[None])[0])
    d = shape.dimensions
    if shape.kind == "box":
        return bool(np.all(np.abs(local) <= np.asarray(d) / 2))
    if shape.kind == "sphere":
        return bool(np.linalg.norm(local) <= d[0])
    radial, height = float(np.hypot(local[0], local[1])), float(local[2])
    if abs(height) > d[0] / 2:
        return False
    if shape.kind == "cylinder":
        return radial <= d[1]
    return radial <= d[1] * (0.5 - height / d[0])  # cone: radius shrinks to the apex at +height/2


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

    def __init__(self, robot: RobotModel, padding: float = 0.0, exact: bool = True):
        """`exact`: also build the FCL checker and sphere model the solver uses (loading meshes takes ~1 s)."""
        self.robot = robot
        self.padding = self._checked_padding(padding)
        self._lock = threading.RLock()
        self._client = pb.connect(pb.DIRECT)
        self._robot_id = pb.loadURDF(
            str(urdf_with_absolute_meshes(robot.spec.urdf_path)), useFixedBase=False, flags=pb.URDF_USE_SELF_COLLISION,
            physicsClientId=self._client,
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
        self._bodies: dict[str, list[tuple[int, int]]] = {}  # obstacle id → (body, collision shape)
        self._body_owner: dict[int, str] = {}
        self._shapes: dict[tuple, int] = {}  # geometry → PyBullet collision shape
        self._parked: dict[int, list[int]] = {}  # shape → bodies out of use, far below the scene
        self._version = 0
        self._exact = ExactChecker(robot, padding=self.padding) if exact else None
        self.spheres = RobotSpheres(robot) if exact else None
        self._scene = self._publish({})

    @staticmethod
    def _checked_padding(padding: float) -> float:
        if not np.isfinite(padding) or not padding >= 0:
            raise InvalidInputError(f"padding must be a finite non-negative distance, got {padding}")
        return float(padding)

    def set_padding(self, padding: float) -> None:
        """Change the clearance every check keeps from obstacles (the exact check and the PyBullet screen)."""
        padding = self._checked_padding(padding)
        with self._lock:
            self.padding = padding
            if self._exact is not None:
                self._exact.padding = padding

    def _publish(self, obstacles: dict[str, Obstacle]) -> Scene:
        field = ObstacleField.build(obstacles, self.robot.device, self.robot.dtype)
        exact = ObstacleSet.build(self._version, obstacles) if self._exact is not None else ObstacleSet(self._version)
        return Scene(self._version, dict(obstacles), exact, field)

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
        scene = self._scene
        return scene.version, dict(scene.obstacles)

    @property
    def scene(self) -> Scene:
        """The latest published scene (an atomic read: edits replace it, never change it)."""
        return self._scene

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
            self._version += 1
            self._scene = self._publish(after)
            if self._exact is not None:
                self._exact.set_obstacles(self._scene.exact)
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
                body = pb.createMultiBody(
                    baseMass=0, baseCollisionShapeIndex=shape_id, basePosition=pose.position,
                    baseOrientation=pose.orientation, physicsClientId=self._client,
                )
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

    def verify(self, q: torch.Tensor | np.ndarray, include_world: bool = True, scene: Scene | None = None,
               checker: ExactChecker | None = None) -> np.ndarray:
        """(B,) bool: True where FCL on the real meshes finds q collision-free (in `scene`, default the latest).

        `checker`: one made by `exact_checker()` for another thread, so that its checks never wait
        for this world's (the robot's FCL objects are moved for every configuration, under a lock).
        """
        if self._exact is None:
            raise RuntimeError("this world was built with exact=False: it cannot verify")
        return ~(checker or self._exact).collides(q, include_world=include_world, obstacles=(scene or self._scene).exact)

    def exact_checker(self) -> ExactChecker:
        """A second exact checker on the same meshes and padding, for a thread of its own (tuning)."""
        return ExactChecker(self.robot, padding=self.padding)

    def obstacle_at(self, point: tuple[float, float, float]) -> str | None:
        """The id of an obstacle containing `point` (base frame), if any: such a target has no IK answer."""
        return self._scene.obstacle_containing(point)

    def pybullet_counts(self) -> tuple[int, int]:
        """(collision shapes, bodies) alive in the PyBullet client: bounded under churn, not growing."""
        with self._lock:
            return len(self._shapes), pb.getNumBodies(physicsClientId=self._client)

    def close(self) -> None:
        with self._lock:
            client, self._client = self._client, None
            # The id of a closed client is reused by the next connect: never disconnect it twice.
            if client is not None and pb.isConnected(client):
                pb.disconnect(client)

    def __del__(self) -> None:  # a world dropped without close() must not leak its client
        try:
            self.close()
        except Exception:
            pass
