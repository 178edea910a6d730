"""An independent collision check with python-fcl, used to verify final answers.

It shares nothing with the PyBullet world but the URDF and the obstacle data: link poses come from
pytorch-kinematics, meshes are read with yourdfpy + trimesh (each OBJ part as its convex hull, as
PyBullet treats them), and every pair is tested with FCL's own narrow phase.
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

from mace_ros.world.robot import RobotModel
from mace_ros.world.shapes import Obstacle, Primitive, TriangleMesh, cone_mesh


@dataclass
class _Part:
    """One convex piece with a bounding sphere: pairs whose spheres are far apart skip FCL."""

    obj: fcl.CollisionObject
    origin: np.ndarray  # parent frame → geometry frame
    local_center: np.ndarray
    radius: float
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def place(self, parent: np.ndarray) -> None:
        pose = parent @ self.origin
        self.obj.setTransform(_transform(pose))
        self.center = pose[:3, :3] @ self.local_center + pose[:3, 3]


def _sphere_of(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    centre = (vertices.min(axis=0) + vertices.max(axis=0)) / 2
    return centre, float(np.linalg.norm(vertices - centre, axis=1).max())


def _convex(mesh: trimesh.Trimesh) -> tuple[fcl.Convex, np.ndarray, float]:
    hull = mesh.convex_hull
    faces = np.hstack([np.full((len(hull.faces), 1), 3), hull.faces]).reshape(-1)
    vertices = np.asarray(hull.vertices, dtype=np.float64)
    return (fcl.Convex(vertices, len(hull.faces), faces), *_sphere_of(vertices))


def _bvh(vertices: np.ndarray, triangles: np.ndarray) -> fcl.BVHModel:
    model = fcl.BVHModel()
    model.beginModel(len(vertices), len(triangles))
    model.addSubModel(vertices, triangles)
    model.endModel()
    return model


def _transform(m: np.ndarray) -> fcl.Transform:
    return fcl.Transform(m[:3, :3], m[:3, 3])


def _resolve_mesh(filename: str, urdf_dir: Path) -> Path:
    """`package://meshes/x.obj` (pybullet's Panda) and relative paths both resolve beside the URDF."""
    if filename.startswith("package://"):
        rest = filename[len("package://") :]
        candidate = urdf_dir / rest
        return candidate if candidate.exists() else urdf_dir / rest.split("/", 1)[1]
    return urdf_dir / filename


def obstacle_geometry(obstacle: Obstacle) -> list[_Part]:
    parts = []
    for shape, pose in obstacle.shapes_in_base():
        if isinstance(shape, TriangleMesh):
            geom, centre, radius = _bvh(shape.vertices, shape.triangles), *_sphere_of(shape.vertices)
        else:
            geom, centre, radius = _primitive(shape)
        part = _Part(fcl.CollisionObject(geom), np.eye(4), centre, radius)
        part.place(pose.matrix())
        parts.append(part)
    return parts


def _primitive(shape: Primitive) -> tuple[fcl.CollisionGeometry, np.ndarray, float]:
    d, centre = shape.dimensions, np.zeros(3)
    if shape.kind == "box":
        return fcl.Box(*d), centre, float(np.linalg.norm(d) / 2)
    if shape.kind == "sphere":
        return fcl.Sphere(d[0]), centre, d[0]
    if shape.kind == "cylinder":
        return fcl.Cylinder(d[1], d[0]), centre, float(np.hypot(d[1], d[0] / 2))
    vertices, _ = cone_mesh(d[0], d[1])
    return _convex(trimesh.Trimesh(vertices))


class ExactChecker:
    """Self- and world-collision of configurations, by FCL on the URDF's collision meshes."""

    def __init__(self, robot: RobotModel, padding: float = 0.0):
        self.robot = robot
        self.padding = float(padding)
        self._lock = threading.Lock()
        urdf_path = robot.spec.urdf_path
        self._chain = pk.build_chain_from_urdf(urdf_path.read_bytes()).to(dtype=torch.float64)
        self._chain_joints = self._chain.get_joint_parameter_names()
        self._links: dict[str, list[_Part]] = {}
        for link in robot.urdf.robot.links:
            parts = []
            for collision in link.collisions:
                origin = collision.origin if collision.origin is not None else np.eye(4)
                for geom, centre, radius in self._link_geometry(collision.geometry, urdf_path.parent):
                    parts.append(_Part(fcl.CollisionObject(geom), origin, centre, radius))
            if parts:
                self._links[link.name] = parts
        self._all_parts = [p for parts in self._links.values() for p in parts]
        self._self_pairs = [(a, b) for a, b in robot.spec.self_collision_pairs if a in self._links and b in self._links]
        self._obstacles: list[_Part] = []

    @staticmethod
    def _link_geometry(geometry: yourdfpy.Geometry, urdf_dir: Path) -> list[tuple[fcl.CollisionGeometry, np.ndarray, float]]:
        if geometry.mesh is not None:
            loaded = trimesh.load(str(_resolve_mesh(geometry.mesh.filename, urdf_dir)))
            meshes = list(loaded.geometry.values()) if isinstance(loaded, trimesh.Scene) else [loaded]
            scale = geometry.mesh.scale if geometry.mesh.scale is not None else 1.0
            return [_convex(m.copy().apply_scale(scale)) for m in meshes if len(m.vertices) >= 4]
        if geometry.box is not None:
            return [_primitive(Primitive("box", tuple(geometry.box.size)))]
        if geometry.cylinder is not None:
            return [_primitive(Primitive("cylinder", (geometry.cylinder.length, geometry.cylinder.radius)))]
        if geometry.sphere is not None:
            return [_primitive(Primitive("sphere", (geometry.sphere.radius,)))]
        return []

    def set_obstacles(self, obstacles: dict[str, Obstacle] | list[Obstacle]) -> None:
        items = obstacles.values() if isinstance(obstacles, dict) else obstacles
        with self._lock:
            self._obstacles = [o for obstacle in items for o in obstacle_geometry(obstacle)]

    def _place(self, config: np.ndarray) -> None:
        values = dict(self.robot.spec.fixed_joints)
        values.update(zip(self.robot.spec.joint_names, config))
        th = torch.tensor([[values.get(name, 0.0) for name in self._chain_joints]], dtype=torch.float64)
        poses = self._chain.forward_kinematics(th)
        for name, parts in self._links.items():
            link_pose = poses[name].get_matrix()[0].numpy()
            for part in parts:
                part.place(link_pose)

    @staticmethod
    def _distance(a: _Part, b: _Part) -> float:
        return fcl.distance(a.obj, b.obj, fcl.DistanceRequest(enable_signed_distance=True), fcl.DistanceResult())

    def _pair_distance(self, a: list[_Part], b: list[_Part]) -> float:
        return min((self._distance(pa, pb) for pa in a for pb in b), default=np.inf)

    def _any_closer(self, a: list[_Part], b: list[_Part], threshold: float) -> bool:
        """Whether some pair is closer than `threshold`; bounding spheres rule most pairs out first."""
        for pa in a:
            for pb in b:
                if np.linalg.norm(pa.center - pb.center) - pa.radius - pb.radius >= threshold:
                    continue
                if self._distance(pa, pb) < threshold:
                    return True
        return False

    def clearances(self, q: torch.Tensor | np.ndarray, include_world: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(B, dof) → (self clearance, world clearance) per configuration, metres (negative = penetration)."""
        configs = self.robot.as_batch(q).detach().cpu().double().numpy()
        self_d = np.full(len(configs), np.inf)
        world_d = np.full(len(configs), np.inf)
        with self._lock:
            for i, config in enumerate(configs):
                self._place(config)
                for a, b in self._self_pairs:
                    self_d[i] = min(self_d[i], self._pair_distance(self._links[a], self._links[b]))
                if include_world and self._obstacles:
                    world_d[i] = self._pair_distance(self._all_parts, self._obstacles)
        return self_d, world_d

    def collides(self, q: torch.Tensor | np.ndarray, include_world: bool = True, self_margin: float = 0.0) -> np.ndarray:
        """(B,) bool: a checked self pair closer than `self_margin`, or an obstacle closer than `padding`."""
        configs = self.robot.as_batch(q).detach().cpu().double().numpy()
        out = np.zeros(len(configs), dtype=bool)
        with self._lock:
            for i, config in enumerate(configs):
                self._place(config)
                out[i] = any(self._any_closer(self._links[a], self._links[b], self_margin) for a, b in self._self_pairs) or (
                    include_world and self._any_closer(self._all_parts, self._obstacles, self.padding)
                )
        return out
