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
from mace_ros.world.shapes import AttachedObject, Obstacle, Primitive, TriangleMesh, cone_mesh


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


def _geometry(shape: Primitive | TriangleMesh) -> tuple[fcl.CollisionGeometry, np.ndarray, float]:
    return _bvh(shape.vertices, shape.triangles) if isinstance(shape, TriangleMesh) else _primitive(shape)


def obstacle_parts(obstacle: Obstacle) -> list[_Part]:
    parts = []
    for shape, pose in obstacle.shapes_in_base():
        geom, centre, radius = _geometry(shape)
        part = _Part(fcl.CollisionObject(geom), np.eye(4), centre, radius)
        part.place(pose.matrix())
        parts.append(part)
    return parts


@dataclass(frozen=True)
class HeldGeometry:
    """An attached object's FCL geometry in its link's frame. The geometry is shared; every check
    makes its own FCL objects from it (`parts`), because they move with each configuration and two
    checkers in two threads may check against the same set."""

    id: str
    link: str
    allowed: frozenset[str]  # robot links it may touch
    shapes: tuple[tuple[fcl.CollisionGeometry, np.ndarray, np.ndarray, float], ...]  # geometry, link → shape, centre, radius

    @staticmethod
    def build(attached: AttachedObject) -> "HeldGeometry":
        shapes = tuple((geom, pose.matrix(), centre, radius) for shape, pose in attached.obstacle.shapes_in_base()
                       for geom, centre, radius in [_geometry(shape)])
        return HeldGeometry(attached.id, attached.link, attached.allowed, shapes)

    def parts(self) -> list[_Part]:
        return [_Part(fcl.CollisionObject(geom), origin, centre, radius) for geom, origin, centre, radius in self.shapes]


@dataclass(frozen=True)
class ObstacleSet:
    """The FCL geometry of one scene version, world obstacles placed, held objects per link; never changed once built."""

    version: int
    parts: tuple[_Part, ...] = ()
    held: tuple[HeldGeometry, ...] = ()

    @staticmethod
    def build(version: int, obstacles: dict[str, Obstacle], attached: dict[str, AttachedObject] | None = None) -> "ObstacleSet":
        return ObstacleSet(version, tuple(p for o in obstacles.values() for p in obstacle_parts(o)),
                           tuple(HeldGeometry.build(a) for a in (attached or {}).values()))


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
        self._anchored = {link for link in robot.link_names if robot.has_anchor(link)}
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
        # The parts as arrays, to rule out pairs by their bounding spheres for a whole batch at once.
        names = list(self._links)
        self._part_link = np.array([names.index(name) for name, parts in self._links.items() for _ in parts])
        self._part_origin = np.stack([p.origin for p in self._all_parts])  # (P, 4, 4)
        self._part_centre = np.stack([p.local_center for p in self._all_parts])  # (P, 3)
        self._part_radius = np.array([p.radius for p in self._all_parts])
        index = {id(p): k for k, p in enumerate(self._all_parts)}
        pairs = np.array([(index[id(pa)], index[id(pb)]) for a, b in self._self_pairs for pa in self._links[a] for pb in self._links[b]],
                         dtype=int).reshape(-1, 2)
        self._pair_a, self._pair_b = pairs[:, 0], pairs[:, 1]

    def set_obstacles(self, obstacles: ObstacleSet) -> None:
        self.obstacles = obstacles

    def link_poses(self, configs: np.ndarray, extra: set[str] | frozenset[str] = frozenset()) -> dict[str, np.ndarray]:
        """(B, dof) → link name → (B, 4, 4) in the base frame, fixed joints at their configured values:
        every link with geometry, and the `extra` ones (links that hold an object but have no geometry)."""
        wanted = {*self._links, *extra}
        chain = {link: pose.cpu().numpy() for link, pose in self.robot.link_poses(torch.from_numpy(configs).to(self.robot.device)).items()}
        poses = {}
        for name in wanted & self._anchored:  # the arm's links and those riding on them: the chain's poses, offset
            link, offset = self.robot.anchor(name)
            poses[name] = chain[link] @ offset
        if wanted - self._anchored:  # links the arm does not move (above its base): the whole tree's FK
            values = dict(self.robot.spec.fixed_joints)
            th = np.zeros((len(configs), len(self._chain_joints)))
            for k, name in enumerate(self._chain_joints):
                if name in self.robot.spec.joint_names:
                    th[:, k] = configs[:, self.robot.spec.joint_names.index(name)]
                else:
                    th[:, k] = values.get(name, 0.0)
            tree = self._chain.forward_kinematics(torch.from_numpy(th))
            poses.update({name: tree[name].get_matrix().numpy() for name in wanted - self._anchored})
        return poses

    @classmethod
    def _closer(cls, a: _Part, b: _Part, threshold: float) -> bool:
        if np.linalg.norm(a.center - b.center) - a.radius - b.radius >= threshold:
            return False
        return cls._fcl_closer(a.obj, b.obj, threshold)

    @staticmethod
    def _fcl_closer(a: fcl.CollisionObject, b: fcl.CollisionObject, threshold: float) -> bool:
        if threshold <= 0:
            return fcl.collide(a, b, fcl.CollisionRequest(), fcl.CollisionResult()) > 0
        return fcl.distance(a, b, fcl.DistanceRequest(enable_signed_distance=True), fcl.DistanceResult()) < threshold

    def _any_closer(self, a: list[_Part], b: list[_Part] | tuple[_Part, ...], threshold: float) -> bool:
        return any(self._closer(pa, pb, threshold) for pa in a for pb in b)

    def _holding(self, obstacles: ObstacleSet) -> list[_Holding]:
        """This call's FCL objects for each held object, with the robot parts it must stay clear of."""
        return [_Holding(h.link, h.parts(), [p for name, parts in self._links.items() if name not in h.allowed for p in parts])
                for h in obstacles.held]

    def _place(self, poses: dict[str, np.ndarray], held: list[_Holding], i: int) -> None:
        for name, parts in self._links.items():
            for part in parts:
                part.place(poses[name][i])
        for h in held:
            for part in h.parts:
                part.place(poses[h.link][i])

    def collides(
        self, q: torch.Tensor | np.ndarray, include_world: bool = True, obstacles: ObstacleSet | None = None
    ) -> np.ndarray:
        """(B,) bool: a checked self pair in contact, or an obstacle closer than `padding`.

        Held objects count as the robot: one in contact with a link it may not touch, or with an
        object held on another link, collides; one closer than `padding` to an obstacle too (only
        with `include_world`). `obstacles` pins the scene (a snapshot); by default the latest one set.
        Bounding spheres rule pairs out for the whole batch at once; FCL sees only the rest.
        """
        configs = self.robot.as_batch(q).detach().cpu().double().numpy()
        obstacles = obstacles or self.obstacles
        scene = obstacles.parts if include_world else ()
        held = self._holding(obstacles)
        poses = self.link_poses(configs, {h.link for h in held})
        # (B, P, 4, 4) every part's pose, and which pairs' bounding spheres come within the threshold.
        link_pose = np.stack([poses[name] for name in self._links], axis=1)[:, self._part_link]
        part_pose = link_pose @ self._part_origin
        centres = np.einsum("bpij,pj->bpi", part_pose[:, :, :3, :3], self._part_centre) + part_pose[:, :, :3, 3]
        gap = np.linalg.norm(centres[:, self._pair_a] - centres[:, self._pair_b], axis=2)
        near_self = gap - self._part_radius[self._pair_a] - self._part_radius[self._pair_b] < 0
        if scene:
            scene_centre = np.stack([p.center for p in scene])
            scene_radius = np.array([p.radius for p in scene])
            gap = np.linalg.norm(centres[:, :, None] - scene_centre, axis=3)
            near_world = gap - self._part_radius[:, None] - scene_radius < self.padding  # (B, P, O)
        out = np.zeros(len(configs), dtype=bool)
        with self._lock:
            for i in range(len(configs)):
                pairs = np.flatnonzero(near_self[i])
                world_pairs = np.argwhere(near_world[i]) if scene else np.zeros((0, 2), dtype=int)
                for k in {*self._pair_a[pairs].tolist(), *self._pair_b[pairs].tolist(), *world_pairs[:, 0].tolist()}:
                    pose = part_pose[i, k]
                    self._all_parts[k].obj.setTransform(fcl.Transform(pose[:3, :3], pose[:3, 3]))
                out[i] = any(self._fcl_closer(self._all_parts[a].obj, self._all_parts[b].obj, 0.0)
                             for a, b in zip(self._pair_a[pairs].tolist(), self._pair_b[pairs].tolist())) or any(
                    self._fcl_closer(self._all_parts[p].obj, scene[o].obj, self.padding) for p, o in world_pairs.tolist())
                if held and not out[i]:
                    self._place(poses, held, i)  # held objects' checks read every part's placed sphere
                    out[i] = self._held_collides(held, scene)
        return out

    def _held_collides(self, held: list[_Holding], scene: tuple[_Part, ...]) -> bool:
        """MoveIt's rule for held objects: no link but their own and touch links, no object held on
        another link (on the same link they may touch), and the scene kept at `padding`."""
        for k, h in enumerate(held):
            if self._any_closer(h.parts, h.robot, 0.0) or (scene and self._any_closer(h.parts, scene, self.padding)):
                return True
            if any(self._any_closer(h.parts, o.parts, 0.0) for o in held[k + 1 :] if o.link != h.link):
                return True
        return False

    def clearances(self, q: torch.Tensor | np.ndarray, include_world: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(B, dof) → (self clearance, world clearance) per configuration, metres (negative = penetration);
        held objects count as the robot, as in `collides`."""
        configs = self.robot.as_batch(q).detach().cpu().double().numpy()
        scene = self.obstacles.parts if include_world else ()
        held = self._holding(self.obstacles)
        poses = self.link_poses(configs, {h.link for h in held})
        request = fcl.DistanceRequest(enable_signed_distance=True)

        def distance(a, b) -> float:
            return min((fcl.distance(pa.obj, pb.obj, request, fcl.DistanceResult()) for pa in a for pb in b), default=np.inf)

        self_d = np.full(len(configs), np.inf)
        world_d = np.full(len(configs), np.inf)
        with self._lock:
            for i in range(len(configs)):
                self._place(poses, held, i)
                self_d[i] = min(
                    [distance(self._links[a], self._links[b]) for a, b in self._self_pairs]
                    + [distance(h.parts, h.robot) for h in held]
                    + [distance(h.parts, o.parts) for k, h in enumerate(held) for o in held[k + 1 :] if o.link != h.link],
                    default=np.inf,
                )
                if scene:
                    world_d[i] = distance(self._all_parts + [p for h in held for p in h.parts], scene)
        return self_d, world_d


@dataclass
class _Holding:
    """A held object during one check: its FCL objects and the robot parts it may not touch."""

    link: str
    parts: list[_Part]
    robot: list[_Part]
