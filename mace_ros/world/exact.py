"""The exact collision check that decides every answer: python-fcl on the robot's real triangle meshes.

Link meshes are loaded as FCL BVH models (every triangle, no convex hull), primitives as FCL
primitives, and each pair is tested with FCL's own narrow phase. Link poses come from
pytorch-kinematics' full chain (fingers included), computed for the whole batch at once; bounding
spheres rule out most pairs before FCL is asked.

Obstacles live in an immutable `ObstacleSet`: a solve that holds one keeps checking against the same
scene while an edit builds the next set.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path

import fcl
import numpy as np
import pytorch_kinematics as pk
import torch
import trimesh
import yourdfpy

from mace_ros.world.robot import RobotModel, resolve_mesh_uri
from mace_ros.world.shapes import Obstacle, Primitive, TriangleMesh, cone_mesh


@dataclass
class _Part:
    """One collision geometry with a bounding sphere: pairs whose spheres are far apart skip FCL."""

    obj: fcl.CollisionObject
    origin: np.ndarray  # parent frame → geometry frame
    local_center: np.ndarray
    radius: float
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def place(self, parent: np.ndarray) -> None:
        pose = parent @ self.origin
        self.obj.setTransform(fcl.Transform(pose[:3, :3], pose[:3, 3]))
        self.center = pose[:3, :3] @ self.local_center + pose[:3, 3]


def _sphere_of(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    centre = (vertices.min(axis=0) + vertices.max(axis=0)) / 2
    return centre, float(np.linalg.norm(vertices - centre, axis=1).max())


def _bvh(vertices: np.ndarray, triangles: np.ndarray) -> tuple[fcl.BVHModel, np.ndarray, float]:
    model = fcl.BVHModel()
    model.beginModel(len(vertices), len(triangles))
    model.addSubModel(np.asarray(vertices, dtype=np.float64), np.asarray(triangles, dtype=np.int32))
    model.endModel()
    return (model, *_sphere_of(np.asarray(vertices)))


def _primitive(shape: Primitive) -> tuple[fcl.CollisionGeometry, np.ndarray, float]:
    d, centre = shape.dimensions, np.zeros(3)
    if shape.kind == "box":
        return fcl.Box(*d), centre, float(np.linalg.norm(d) / 2)
    if shape.kind == "sphere":
        return fcl.Sphere(d[0]), centre, d[0]
    if shape.kind == "cylinder":
        return fcl.Cylinder(d[1], d[0]), centre, float(np.hypot(d[1], d[0] / 2))
    return _bvh(*cone_mesh(d[0], d[1]))


def obstacle_parts(obstacle: Obstacle) -> list[_Part]:
    parts = []
    for shape, pose in obstacle.shapes_in_base():
        geom, centre, radius = _bvh(shape.vertices, shape.triangles) if isinstance(shape, TriangleMesh) else _primitive(shape)
        part = _Part(fcl.CollisionObject(geom), np.eye(4), centre, radius)
        part.place(pose.matrix())
        parts.append(part)
    return parts


@dataclass(frozen=True)
class ObstacleSet:
    """The placed FCL geometry of one scene version; never changed once built."""

    version: int
    parts: tuple[_Part, ...] = ()

    @staticmethod
    def build(version: int, obstacles: dict[str, Obstacle]) -> "ObstacleSet":
        return ObstacleSet(version, tuple(p for o in obstacles.values() for p in obstacle_parts(o)))


def link_geometry(geometry: yourdfpy.Geometry, urdf_dir: Path) -> list[tuple[fcl.CollisionGeometry, np.ndarray, float]]:
    """A URDF collision element as FCL geometry: meshes as BVH of their triangles."""
    if geometry.mesh is not None:
        mesh = trimesh.load(str(resolve_mesh_uri(geometry.mesh.filename, urdf_dir)), force="mesh")
        scale = geometry.mesh.scale if geometry.mesh.scale is not None else 1.0
        mesh.apply_scale(scale)
        return [_bvh(mesh.vertices, mesh.faces)]
    if geometry.box is not None:
        return [_primitive(Primitive("box", tuple(geometry.box.size)))]
    if geometry.cylinder is not None:
        return [_primitive(Primitive("cylinder", (geometry.cylinder.length, geometry.cylinder.radius)))]
    if geometry.sphere is not None:
        return [_primitive(Primitive("sphere", (geometry.sphere.radius,)))]
    return []


class ExactChecker:
    """Self- and world-collision of configurations by FCL on the URDF's collision geometry."""

    def __init__(self, robot: RobotModel, padding: float = 0.0):
        self.robot = robot
        self.padding = float(padding)
        self._lock = threading.Lock()  # the link objects are moved for every configuration
        urdf_path = robot.spec.urdf_path
        self._chain = pk.build_chain_from_urdf(urdf_path.read_bytes()).to(dtype=torch.float64)
        self._chain_joints = self._chain.get_joint_parameter_names()
        self._links: dict[str, list[_Part]] = {}
        for link in robot.urdf.robot.links:
            parts = []
            for collision in link.collisions:
                origin = collision.origin if collision.origin is not None else np.eye(4)
                for geom, centre, radius in link_geometry(collision.geometry, urdf_path.parent):
                    parts.append(_Part(fcl.CollisionObject(geom), origin, centre, radius))
            if parts:
                self._links[link.name] = parts
        self._all_parts = [p for parts in self._links.values() for p in parts]
        self._self_pairs = [(a, b) for a, b in robot.spec.self_collision_pairs if a in self._links and b in self._links]
        self.obstacles = ObstacleSet(0)

    def set_obstacles(self, obstacles: ObstacleSet) -> None:
        self.obstacles = obstacles

    def link_poses(self, configs: np.ndarray) -> dict[str, np.ndarray]:
        """(B, dof) → link name → (B, 4, 4) in the base frame, fixed joints at their configured values."""
        values = dict(self.robot.spec.fixed_joints)
        th = np.zeros((len(configs), len(self._chain_joints)))
        for k, name in enumerate(self._chain_joints):
            if name in self.robot.spec.joint_names:
                th[:, k] = configs[:, self.robot.spec.joint_names.index(name)]
            else:
                th[:, k] = values.get(name, 0.0)
        poses = self._chain.forward_kinematics(torch.from_numpy(th))
        return {name: poses[name].get_matrix().numpy() for name in self._links}

    @staticmethod
    def _closer(a: _Part, b: _Part, threshold: float) -> bool:
        if np.linalg.norm(a.center - b.center) - a.radius - b.radius >= threshold:
            return False
        if threshold <= 0:
            return fcl.collide(a.obj, b.obj, fcl.CollisionRequest(), fcl.CollisionResult()) > 0
        return fcl.distance(a.obj, b.obj, fcl.DistanceRequest(enable_signed_distance=True), fcl.DistanceResult()) < threshold

    def _any_closer(self, a: list[_Part], b: list[_Part] | tuple[_Part, ...], threshold: float) -> bool:
        return any(self._closer(pa, pb, threshold) for pa in a for pb in b)

    def collides(
        self, q: torch.Tensor | np.ndarray, include_world: bool = True, obstacles: ObstacleSet | None = None
    ) -> np.ndarray:
        """(B,) bool: a checked self pair in contact, or an obstacle closer than `padding`.

        `obstacles` pins the scene (a snapshot); by default the latest one set.
        """
        configs = self.robot.as_batch(q).detach().cpu().double().numpy()
        scene = (obstacles or self.obstacles).parts if include_world else ()
        poses = self.link_poses(configs)
        out = np.zeros(len(configs), dtype=bool)
        with self._lock:
            for i in range(len(configs)):
                for name, parts in self._links.items():
                    for part in parts:
                        part.place(poses[name][i])
                out[i] = any(self._any_closer(self._links[a], self._links[b], 0.0) for a, b in self._self_pairs) or (
                    bool(scene) and self._any_closer(self._all_parts, scene, self.padding)
                )
        return out

    def clearances(self, q: torch.Tensor | np.ndarray, include_world: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(B, dof) → (self clearance, world clearance) per configuration, metres (negative = penetration)."""
        configs = self.robot.as_batch(q).detach().cpu().double().numpy()
        poses = self.link_poses(configs)
        scene = self.obstacles.parts if include_world else ()
        request = fcl.DistanceRequest(enable_signed_distance=True)

        def distance(a, b) -> float:
            return min((fcl.distance(pa.obj, pb.obj, request, fcl.DistanceResult()) for pa in a for pb in b), default=np.inf)

        self_d = np.full(len(configs), np.inf)
        world_d = np.full(len(configs), np.inf)
        with self._lock:
            for i in range(len(configs)):
                for name, parts in self._links.items():
                    for part in parts:
                        part.place(poses[name][i])
                self_d[i] = min((distance(self._links[a], self._links[b]) for a, b in self._self_pairs), default=np.inf)
                if scene:
                    world_d[i] = distance(self._all_parts, scene)
        return self_d, world_d
