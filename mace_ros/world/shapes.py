"""Obstacle geometry as plain data, validated once on construction.

Semantics follow shape_msgs/SolidPrimitive and moveit_msgs/CollisionObject: box dimensions are full
sizes (x, y, z), a sphere has (radius,), cylinders and cones (height, radius) along their z axis, and
every shape's pose is relative to its object's pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from mace_ros.errors import InvalidInputError

PrimitiveKind = Literal["box", "sphere", "cylinder", "cone"]
PRIMITIVE_DIMENSIONS: dict[str, int] = {"box": 3, "sphere": 1, "cylinder": 2, "cone": 2}


def _finite(values: tuple[float, ...], what: str) -> tuple[float, ...]:
    out = tuple(float(v) for v in values)
    if not all(math.isfinite(v) for v in out):
        raise InvalidInputError(f"{what} contains NaN or inf: {out}")
    return out


@dataclass(frozen=True)
class Pose:
    """A rigid transform: position (x, y, z) and unit quaternion (x, y, z, w)."""

    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        position = _finite(tuple(self.position), "pose position")
        orientation = _finite(tuple(self.orientation), "pose orientation")
        if len(position) != 3 or len(orientation) != 4:
            raise InvalidInputError("a pose needs 3 position and 4 quaternion values")
        norm = math.sqrt(sum(v * v for v in orientation))
        if norm < 1e-6:
            raise InvalidInputError("pose orientation is a zero quaternion")
        object.__setattr__(self, "position", position)
        object.__setattr__(self, "orientation", tuple(v / norm for v in orientation))

    def matrix(self) -> np.ndarray:
        """The 4x4 transform (a fresh copy; the pose computes it once)."""
        m = self.__dict__.get("_matrix")
        if m is None:
            m = np.eye(4)
            m[:3, :3] = Rotation.from_quat(self.orientation).as_matrix()
            m[:3, 3] = self.position
            object.__setattr__(self, "_matrix", m)
        return m.copy()

    @staticmethod
    def from_matrix(m: np.ndarray) -> "Pose":
        """The pose of a rigid transform; scipy's conversion is right near 180-degree turns too."""
        return Pose(tuple(m[:3, 3]), tuple(Rotation.from_matrix(m[:3, :3]).as_quat()))

    def compose(self, child: "Pose") -> "Pose":
        return Pose.from_matrix(self.matrix() @ child.matrix())


@dataclass(frozen=True)
class Primitive:
    kind: PrimitiveKind
    dimensions: tuple[float, ...]
    pose: Pose = field(default_factory=Pose)

    def __post_init__(self) -> None:
        if self.kind not in PRIMITIVE_DIMENSIONS:
            raise InvalidInputError(f"unknown primitive type {self.kind!r}; expected one of {sorted(PRIMITIVE_DIMENSIONS)}")
        dims = _finite(tuple(self.dimensions), f"{self.kind} dimensions")
        if len(dims) != PRIMITIVE_DIMENSIONS[self.kind]:
            raise InvalidInputError(
                f"a {self.kind} needs {PRIMITIVE_DIMENSIONS[self.kind]} dimensions, got {len(dims)}"
            )
        if any(d <= 0 for d in dims):
            raise InvalidInputError(f"{self.kind} dimensions must be positive, got {dims}")
        object.__setattr__(self, "dimensions", dims)


@dataclass(frozen=True, eq=False)
class TriangleMesh:
    vertices: np.ndarray  # (V, 3) metres, in the shape frame
    triangles: np.ndarray  # (T, 3) vertex indices
    pose: Pose = field(default_factory=Pose)

    def __post_init__(self) -> None:
        vertices = np.asarray(self.vertices, dtype=np.float64)
        triangles = np.asarray(self.triangles)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < 3:
            raise InvalidInputError(f"mesh vertices must have shape (V>=3, 3), got {vertices.shape}")
        if triangles.ndim != 2 or triangles.shape[1] != 3 or len(triangles) < 1:
            raise InvalidInputError(f"mesh triangles must have shape (T>=1, 3), got {triangles.shape}")
        if not np.isfinite(vertices).all():
            raise InvalidInputError("mesh vertices contain NaN or inf")
        if not np.issubdtype(triangles.dtype, np.integer) or triangles.min() < 0 or triangles.max() >= len(vertices):
            raise InvalidInputError("mesh triangle indices must be integers indexing the vertices")
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "triangles", triangles.astype(np.int64))


@dataclass(frozen=True)
class Obstacle:
    """One collision object: several shapes rigidly attached to a pose in the base frame."""

    id: str
    pose: Pose = field(default_factory=Pose)
    primitives: tuple[Primitive, ...] = ()
    meshes: tuple[TriangleMesh, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.id, str) or not self.id:
            raise InvalidInputError("an obstacle needs a non-empty string id")
        object.__setattr__(self, "primitives", tuple(self.primitives))
        object.__setattr__(self, "meshes", tuple(self.meshes))
        if not self.primitives and not self.meshes:
            raise InvalidInputError(f"obstacle {self.id!r} has no shapes")

    def shapes_in_base(self) -> tuple[tuple[Primitive | TriangleMesh, Pose], ...]:
        """Every shape with its pose composed into the base frame; composed once (an obstacle never
        changes, and each scene version builds several views of it: FCL, spheres, PyBullet, markers)."""
        composed = self.__dict__.get("_in_base")
        if composed is None:
            composed = tuple((s, self.pose.compose(s.pose)) for s in (*self.primitives, *self.meshes))
            object.__setattr__(self, "_in_base", composed)
        return composed

    def moved(self, pose: Pose) -> "Obstacle":
        return Obstacle(self.id, pose, self.primitives, self.meshes)

    def appended(self, other: "Obstacle") -> "Obstacle":
        """MoveIt's APPEND: add `other`'s shapes (given relative to its pose) to this object."""
        rel = Pose.from_matrix(np.linalg.inv(self.pose.matrix()) @ other.pose.matrix())
        prims = tuple(Primitive(p.kind, p.dimensions, rel.compose(p.pose)) for p in other.primitives)
        meshes = tuple(TriangleMesh(m.vertices, m.triangles, rel.compose(m.pose)) for m in other.meshes)
        return Obstacle(self.id, self.pose, self.primitives + prims, self.meshes + meshes)


@dataclass(frozen=True)
class AttachedObject:
    """An object the robot holds (MoveIt's AttachedCollisionObject): `obstacle.pose` is its pose in
    `link`'s frame, so it moves with that link; it may touch `link` and `touch_links` (MoveIt's
    allowed contacts for a held object) but no other link, nor any world obstacle."""

    link: str
    obstacle: Obstacle
    touch_links: frozenset[str] = frozenset()

    def __post_init__(self) -> None:
        if not isinstance(self.link, str) or not self.link:
            raise InvalidInputError(f"attached object {self.obstacle.id!r} needs a link name")
        object.__setattr__(self, "touch_links", frozenset(self.touch_links))

    @property
    def id(self) -> str:
        return self.obstacle.id

    @property
    def allowed(self) -> frozenset[str]:
        """The robot links it may touch: its own link and its touch links."""
        return self.touch_links | {self.link}

    def in_world(self, link_pose: np.ndarray) -> Obstacle:
        """The object as a world obstacle, its link at `link_pose` (4, 4) in the base frame."""
        return self.obstacle.moved(Pose.from_matrix(link_pose @ self.obstacle.pose.matrix()))


def box(id: str, size: tuple[float, float, float], position: tuple[float, float, float], orientation=(0, 0, 0, 1)) -> Obstacle:
    """Shorthand for the common case: one box at a pose."""
    return Obstacle(id, Pose(position, orientation), (Primitive("box", size),))


def cone_mesh(height: float, radius: float, segments: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """A closed cone along z centred on its mid-height, as SolidPrimitive defines it."""
    angles = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([radius * np.cos(angles), radius * np.sin(angles), np.full(segments, -height / 2)], axis=1)
    vertices = np.vstack([ring, [[0, 0, height / 2]], [[0, 0, -height / 2]]])
    apex, centre = segments, segments + 1
    idx = np.arange(segments)
    side = np.stack([idx, (idx + 1) % segments, np.full(segments, apex)], axis=1)
    base = np.stack([(idx + 1) % segments, idx, np.full(segments, centre)], axis=1)
    return vertices, np.vstack([side, base])
