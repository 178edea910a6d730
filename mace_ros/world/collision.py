"""The collision world: the robot and its obstacles, seen by three checkers that load the same geometry.

- PyBullet: the fast screen, `collides` (each link mesh as its convex hull, so it is conservative),
  for the paper's tuning score and data generation; connected on first use (`bullet.py`), so a world
  that only serves requests, such as the solver process's, never loads it.
- The sphere model and obstacle signed distances in torch: the clearance refinement descends.
- FCL on the real triangle meshes: `verify`, the exact check that decides every answer.

Objects the robot holds (`AttachObject`, `AttachWorldObject`, `DetachObject`: MoveIt's attached
collision objects) ride on a link; the exact check and the sphere model see them (the PyBullet screen
does not). Every edit is validated in full before anything changes, so a refused edit leaves the world and its
version as they were. Each accepted edit publishes an immutable `Scene`; a solve that holds one checks
against it to the end, while later edits build the next. One lock guards the world and its PyBullet
screen: PyBullet is not thread-safe.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from mace_ros.errors import InvalidInputError, UnknownObjectError
from mace_ros.world.bullet import BulletScreen
from mace_ros.world.exact import ExactChecker, ObstacleSet
from mace_ros.world.robot import RobotModel
from mace_ros.world.shapes import AttachedObject, Obstacle, Pose, Primitive, TriangleMesh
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


def _joint_values(q: object) -> tuple[float, ...]:
    """A configuration as plain floats (edits are immutable values); its length and finiteness are
    checked when the edit is planned."""
    try:
        return tuple(float(v) for v in np.asarray(q, dtype=np.float64).reshape(-1))
    except (TypeError, ValueError) as error:
        raise InvalidInputError(f"a joint configuration must be numbers, got {q!r}") from error


@dataclass(frozen=True)
class AttachObject:
    """Hold `obstacle` on robot link `link` (MoveIt's AttachedCollisionObject ADD), `obstacle.pose` in
    the link's frame; it replaces an object held under the same id. It may touch `link` and `touch_links`."""

    link: str
    obstacle: Obstacle
    touch_links: tuple[str, ...] = ()


@dataclass(frozen=True)
class AttachWorldObject:
    """Take world object `id` into the robot's hold where it is (MoveIt's attach by name, no shapes):
    at configuration `q`, its pose in `link`'s frame becomes FK(q)⁻¹ · its world pose."""

    id: str
    link: str
    q: tuple[float, ...]
    touch_links: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "q", _joint_values(self.q))


@dataclass(frozen=True)
class DetachObject:
    """Put held object `id` back in the world where it is at configuration `q`: FK(q) · its link-frame pose."""

    id: str
    q: tuple[float, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "q", _joint_values(self.q))


Edit = AddObject | AppendObject | RemoveObject | MoveObject | AttachObject | AttachWorldObject | DetachObject
class Scene:
    """One version of the obstacles in every form the solver needs; never changed once published.

    `attached`: the objects the robot holds (ids disjoint from `obstacles`'); `exact` checks them and
    `spheres` (the robot's sphere model with spheres on the held objects) lets refinement push them
    out of the obstacles in `field`. Those three are built when first read: a process that only
    keeps the scene (the node, beside its solver process) never pays for them on an edit.
    """

    def __init__(self, version: int, obstacles: dict[str, Obstacle], attached: dict[str, AttachedObject],
                 robot_spheres: RobotSpheres | None, device: torch.device, dtype: torch.dtype, exact: bool):
        self.version, self.obstacles, self.attached = version, obstacles, attached
        self._robot_spheres, self._device, self._dtype, self._exact = robot_spheres, device, dtype, exact

    @functools.cached_property
    def exact(self) -> ObstacleSet:
        return ObstacleSet.build(self.version, self.obstacles, self.attached) if self._exact else ObstacleSet(self.version)

    @functools.cached_property
    def field(self) -> ObstacleField:
        return ObstacleField.build(self.obstacles, self._device, self._dtype)

    @functools.cached_property
    def spheres(self) -> RobotSpheres | None:
        spheres = self._robot_spheres
        return spheres.holding(self.attached.values()) if spheres is not None and self.attached else spheres

    def prepare(self) -> None:
        """Build every form now (a solver does, between an edit and the next request)."""
        for form in ("exact", "field", "spheres"):
            getattr(self, form)  # a cached property: reading it builds it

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


def _held(robot: RobotModel, link: str, obstacle: Obstacle, touch_links: Iterable[str]) -> AttachedObject:
    robot.anchor(link)  # refuses a link that is not the robot's
    unknown = sorted(set(touch_links) - set(robot.link_names))
    if unknown:
        raise InvalidInputError(f"cannot attach {obstacle.id!r}: unknown touch links {unknown}")
    return AttachedObject(link, obstacle, frozenset(touch_links))


def plan_edits(
    current: dict[str, Obstacle], edits: Iterable[Edit], attached: dict[str, AttachedObject] | None = None,
    robot: RobotModel | None = None,
) -> tuple[dict[str, Obstacle], dict[str, AttachedObject]]:
    """(world obstacles, held objects) after `edits`, or an error naming the first bad edit; the inputs
    are untouched. An id names a world object or a held one, never both; attaching and detaching need
    `robot` (link names, forward kinematics)."""
    after, held = dict(current), dict(attached or {})

    def world_object(edit_id: str, what: str) -> Obstacle:
        if edit_id in after:
            return after[edit_id]
        where = f": it is held by {held[edit_id].link}, detach it first" if edit_id in held else ""
        raise UnknownObjectError(f"cannot {what} unknown object {edit_id!r}{where}")

    def kinematics() -> RobotModel:
        if robot is None:
            raise InvalidInputError("attaching or detaching an object needs the robot's kinematics")
        return robot

    for edit in edits:
        if isinstance(edit, (AddObject, AppendObject)) and edit.obstacle.id in held:
            raise InvalidInputError(f"object {edit.obstacle.id!r} is held by {held[edit.obstacle.id].link}: detach it first")
        if isinstance(edit, AddObject):
            after[edit.obstacle.id] = edit.obstacle
        elif isinstance(edit, AppendObject):
            old = after.get(edit.obstacle.id)
            after[edit.obstacle.id] = old.appended(edit.obstacle) if old else edit.obstacle
        elif isinstance(edit, RemoveObject):
            world_object(edit.id, "remove")
            del after[edit.id]
        elif isinstance(edit, MoveObject):
            after[edit.id] = world_object(edit.id, "move").moved(edit.pose)
        elif isinstance(edit, AttachObject):
            if edit.obstacle.id in after:
                raise InvalidInputError(f"cannot attach {edit.obstacle.id!r}: a world object has that id")
            held[edit.obstacle.id] = _held(kinematics(), edit.link, edit.obstacle, edit.touch_links)
        elif isinstance(edit, AttachWorldObject):
            obstacle, link_pose = world_object(edit.id, "attach"), kinematics().frame_pose(edit.link, edit.q)
            in_link = Pose.from_matrix(np.linalg.inv(link_pose) @ obstacle.pose.matrix())
            held[edit.id] = _held(kinematics(), edit.link, obstacle.moved(in_link), edit.touch_links)
            del after[edit.id]
        elif isinstance(edit, DetachObject):
            if edit.id not in held:
                raise UnknownObjectError(f"cannot detach {edit.id!r}: the robot holds no such object")
            after[edit.id] = held[edit.id].in_world(kinematics().frame_pose(held[edit.id].link, edit.q))
            del held[edit.id]
        else:
            raise InvalidInputError(f"not a scene edit: {edit!r}")
    return after, held


def changed_obstacles(before: dict[str, Obstacle], after: dict[str, Obstacle]) -> set[str]:
    """The ids an edit added, removed or replaced (obstacles are never changed in place: an edit makes a new one)."""
    return {i for i in set(before) | set(after) if before.get(i) is not after.get(i)}


class CollisionWorld:
    """Robot + obstacles; `collides(q)` answers self- and world-collision for a batch of configurations."""

    def __init__(self, robot: RobotModel, padding: float = 0.0, exact: bool = True):
        """`exact`: also build the FCL checker and sphere model the solver uses (loading meshes takes ~1 s)."""
        self.robot = robot
        self.padding = self._checked_padding(padding)
        self._lock = threading.RLock()
        self._obstacles: dict[str, Obstacle] = {}
        self._attached: dict[str, AttachedObject] = {}
        self._version = 0
        self._screen: BulletScreen | None = None  # made on the first `collides`
        self._exact = ExactChecker(robot, padding=self.padding) if exact else None
        self._robot_spheres = RobotSpheres(robot) if exact else None
        self._scene = self._publish({}, {})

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

    def _publish(self, obstacles: dict[str, Obstacle], attached: dict[str, AttachedObject]) -> Scene:
        return Scene(self._version, dict(obstacles), dict(attached), self._robot_spheres, self.robot.device, self.robot.dtype,
                     self._exact is not None)

    # ---- scene -------------------------------------------------------------------------------
    @property
    def version(self) -> int:
        return self._version

    def obstacles(self) -> dict[str, Obstacle]:
        """The world obstacles (not the objects the robot holds)."""
        with self._lock:
            return dict(self._obstacles)

    def attached(self) -> dict[str, AttachedObject]:
        """The objects the robot holds, by id."""
        with self._lock:
            return dict(self._attached)

    @property
    def spheres(self) -> RobotSpheres | None:
        """The latest scene's sphere model (the robot's, with spheres on what it holds); a solve that
        holds a scene should use that scene's `spheres`."""
        return self._scene.spheres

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
            after, attached = plan_edits(self._obstacles, edits, self._attached, self.robot)
            self._obstacles, self._attached = after, attached
            self._version += 1
            self._scene = self._publish(after, attached)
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
        """Remove every world obstacle; held objects stay held (detach them to drop them)."""
        with self._lock:
            return self.apply([RemoveObject(i) for i in self._obstacles])

    # ---- queries -----------------------------------------------------------------------------
    def collides(self, q: torch.Tensor | np.ndarray, include_world: bool = True) -> torch.Tensor:
        """(B, dof) → (B,) bool: True where the robot hits itself (checked pairs) or, optionally, an obstacle
        closer than `padding`. The PyBullet screen of the bare robot: held objects are left to `verify`."""
        q_np = self.robot.as_batch(q).detach().cpu().double().numpy()
        with self._lock:
            out = self._synced_screen().collides(q_np, include_world, self.padding)
        return torch.from_numpy(out).to(self.robot.device)

    def _synced_screen(self) -> BulletScreen:
        """The PyBullet screen holding the current obstacles (caller holds `_lock`)."""
        if self._screen is None:
            self._screen = BulletScreen(self.robot)
        self._screen.sync(self._version, self._obstacles)
        return self._screen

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
        """(collision shapes, bodies) alive in the PyBullet screen: bounded under churn, not growing."""
        with self._lock:
            return self._synced_screen().counts()

    def pybullet_poses(self, obstacle_id: str) -> list[tuple[tuple[float, ...], tuple[float, ...]]]:
        """Where the PyBullet screen holds the obstacle's bodies: (position, quaternion xyzw) each."""
        with self._lock:
            return self._synced_screen().body_poses(obstacle_id)

    def close(self) -> None:
        with self._lock:
            screen, self._screen = self._screen, None
            if screen is not None:
                screen.close()

    def __del__(self) -> None:  # a world dropped without close() must not leak its PyBullet client
        try:
            self.close()
        except Exception:
            pass
