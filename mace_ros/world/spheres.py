"""A sphere model of the robot and signed distances to obstacles, in torch, for batched refinement.

The exact check (FCL on the meshes) decides whether an answer is valid; refinement needs something
else: a clearance that is cheap for a whole batch and differentiable in the joints, so that a
candidate can be pushed out of contact (cuRobo does the same). Each link's collision geometry is
covered by a few spheres inside it that reach at most `SPHERE_TOLERANCE` beyond its surface (see
`fit_spheres`), so that a valid configuration near an obstacle reads as clear; obstacles become
analytic signed distance functions: boxes, spheres and cylinders exactly, cones and meshes by their
bounding box.
"""

from __future__ import annotations

import copy
import threading
from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import torch
import trimesh
from scipy.spatial import QhullError, cKDTree

from mace_ros.world.robot import RobotModel, resolve_mesh_uri
from mace_ros.world.shapes import AttachedObject, Obstacle, Primitive, TriangleMesh, cone_mesh

SPHERE_SPACING = 0.035  # m: a part gets at least one sphere per 3.5 cm of its longest extent (and 8 at the least)
SURFACE_POINTS = 2000
CANDIDATES = 800  # surface points whose inscribed ball is a candidate sphere
# A held object is fitted on every scene version that holds it, so with fewer points: 100 ms a fit
# with the link's counts, a few ms with these.
HELD_SURFACE_POINTS, HELD_CANDIDATES = 600, 200
# Held objects whose fits are kept: a scene holding an object publishes a new version on every edit of
# the world, the object unchanged, and each refitted it (~10 ms an object and version).
HELD_FITS_KEPT = 32
MIN_SPHERES, MAX_SPHERES = 8, 24  # per part
# How far a sphere may reach beyond its part: the spheres are inscribed balls grown by this much (more
# only where that many spheres would not reach COVERAGE of the part). Spheres fitted around surface
# clusters reached 3.5-5.6 cm beyond the Panda's links, so that every valid answer in the tunnel, slot,
# side_box and back_cubby read as in contact (its witnesses' spheres 1-4 cm deep in the walls). With
# 1.5 cm (71 spheres on the Panda, 53 before), in process, 60 goals a scene, goals alternating between
# the two models: tunnel 47 -> 57 solved within 0.1 s and the paired median time x 0.78, slot 57 -> 60,
# back_cubby x 0.84, shelf3 x 0.88, side_box x 0.91; free space, table, shelf and the UR5's within 4 %.
SPHERE_TOLERANCE = 0.015
# Share of a part's surface points its spheres must reach: the last corners cost the most spheres, and
# the model only guides refinement; the exact check on the meshes decides.
COVERAGE = 0.9


def _collision_mesh(collision, urdf_dir) -> trimesh.Trimesh | None:
    geometry = collision.geometry
    if geometry.mesh is not None:
        mesh = trimesh.load(str(resolve_mesh_uri(geometry.mesh.filename, urdf_dir)), force="mesh")
        mesh.apply_scale(geometry.mesh.scale if geometry.mesh.scale is not None else 1.0)
    elif geometry.box is not None:
        mesh = trimesh.creation.box(extents=geometry.box.size)
    elif geometry.cylinder is not None:
        mesh = trimesh.creation.cylinder(radius=geometry.cylinder.radius, height=geometry.cylinder.length)
    elif geometry.sphere is not None:
        mesh = trimesh.creation.icosphere(radius=geometry.sphere.radius)
    else:
        return None
    origin = collision.origin if collision.origin is not None else np.eye(4)
    return mesh.apply_transform(origin)


def fit_spheres(mesh: trimesh.Trimesh, spacing: float = SPHERE_SPACING, tolerance: float = SPHERE_TOLERANCE, seed: int = 0,
                coverage: float = COVERAGE, surface_points: int = SURFACE_POINTS, candidates: int = CANDIDATES) -> tuple[np.ndarray, float]:
    """(K, 4) spheres (centre, radius) inside the part, each reaching at most `tolerance` beyond it, that
    together reach `coverage` of its surface points: balls inscribed in the part (the shrinking-ball
    construction of the medial axis) grown by the tolerance, picked greedily by how many surface points
    each newly reaches. Where `MIN_SPHERES`-`MAX_SPHERES` spheres (by `spacing`) would not reach the
    coverage (a thin plate), the tolerance doubles until they do; it is returned beside the spheres. A
    part that is not a closed surface is fitted as its convex hull."""
    solid = _solid(mesh)
    points, faces = trimesh.sample.sample_surface(solid, surface_points, seed=seed)
    points = np.vstack([points, solid.vertices])
    normals = np.vstack([solid.face_normals[faces], solid.vertex_normals])
    extent = float(np.max(points.max(axis=0) - points.min(axis=0)))
    cap = int(np.clip(round(extent / spacing), MIN_SPHERES, MAX_SPHERES))
    centres, radii = _inscribed_balls(solid, points, normals, np.random.default_rng(seed), extent, candidates)
    if not len(centres):  # no ball found inside (a sliver): one sphere around it all
        centre = points.mean(axis=0)
        radius = np.linalg.norm(points - centre, axis=1).max()
        return np.array([[*centre, radius]]), radius
    surface = points[:surface_points]  # area-uniform: the coverage counts these, not the vertices (dense on fine detail)
    square = (surface**2).sum(axis=1)[None] + (centres**2).sum(axis=1)[:, None] - 2 * centres @ surface.T
    reach = np.sqrt(np.maximum(square, 0)) - radii[:, None]  # (C, P): how far outside each ball
    while True:
        chosen, reached = _greedy_cover(reach <= tolerance, cap)
        if reached >= coverage or tolerance >= extent:
            return np.column_stack([centres[chosen], radii[chosen] + tolerance]), tolerance
        tolerance *= 2


def _solid(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The part as a closed surface: itself, its convex hull, or (a flat one) its bounding box 1 mm thick."""
    with np.errstate(invalid="ignore", divide="ignore"):  # a flat part's volume is 0 (its centre of mass 0 / 0)
        if mesh.is_watertight and mesh.volume > 0:
            return mesh
        try:
            hull = mesh.convex_hull
            if hull.is_watertight and hull.volume > 0:
                return hull
        except QhullError:  # qhull refuses points on a line
            pass
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    return trimesh.creation.box(extents=np.maximum(hi - lo, 1e-3), transform=trimesh.transformations.translation_matrix((lo + hi) / 2))


def _inscribed_balls(solid: trimesh.Trimesh, points: np.ndarray, normals: np.ndarray, rng: np.random.Generator,
                     extent: float, candidates: int, rounds: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Centres (C, 3) and radii (C,) of the largest balls inside the part touching it at `candidates` of
    its surface points: each ball starts as large as the part and shrinks to pass through the surface
    point nearest its centre, until none is nearer than its radius."""
    tree = cKDTree(points)
    pick = rng.choice(len(points), min(candidates, len(points)), replace=False)
    touch, inward = points[pick], -normals[pick]
    radius = np.full(len(pick), extent)
    moving = np.ones(len(pick), dtype=bool)
    for _ in range(rounds):
        rows = np.flatnonzero(moving)
        if not len(rows):
            break
        distance, nearest = tree.query(touch[rows] + radius[rows, None] * inward[rows])
        chord = points[nearest] - touch[rows]
        along = 2 * np.einsum("ij,ij->i", inward[rows], chord)
        shrunk = np.einsum("ij,ij->i", chord, chord) / np.maximum(along, 1e-12)
        shrinks = (distance < radius[rows] * (1 - 1e-3)) & (nearest != pick[rows]) & (along > 1e-12) & (shrunk < radius[rows])
        radius[rows[shrinks]] = shrunk[shrinks]
        moving[rows[~shrinks]] = False
    centres = touch + radius[:, None] * inward
    centres = centres[winding_numbers(solid, centres) > 0.5]
    if not len(centres):
        return centres, np.zeros(0)
    _, surface_distance, _ = trimesh.proximity.closest_point(solid, centres)
    return centres, np.minimum(tree.query(centres)[0], surface_distance)


def winding_numbers(mesh: trimesh.Trimesh, points: np.ndarray, block: int = 64) -> np.ndarray:
    """(P,) how many times the surface winds around each point (1 inside, 0 outside): the sum of its
    triangles' solid angles over 4 pi. Unlike a ray's parity (`mesh.contains`), it stays right on meshes
    with inner shells or crossing faces (the UR5's disagree with their ray tests at 2-14 % of points)."""
    triangles = mesh.triangles
    out = np.empty(len(points))
    for start in range(0, len(points), block):
        a, b, c = (triangles[None, :, k] - points[start : start + block, None] for k in range(3))  # (p, F, 3) each
        la, lb, lc = (np.linalg.norm(v, axis=2) for v in (a, b, c))
        numerator = np.einsum("pfk,pfk->pf", a, np.cross(b, c))
        denominator = la * lb * lc + np.einsum("pfk,pfk->pf", a, b) * lc + np.einsum("pfk,pfk->pf", a, c) * lb \
            + np.einsum("pfk,pfk->pf", b, c) * la
        out[start : start + block] = np.arctan2(numerator, denominator).sum(axis=1) / (2 * np.pi)
    return out


def _greedy_cover(reaches: np.ndarray, cap: int) -> tuple[list[int], float]:
    """Up to `cap` rows of `reaches` (C, P), each reaching the most points not yet reached; and the share reached."""
    unreached = np.ones(reaches.shape[1], dtype=bool)
    chosen: list[int] = []
    while unreached.any() and len(chosen) < cap:
        gain = (reaches & unreached).sum(axis=1)
        best = int(gain.argmax())
        if not gain[best]:
            break
        chosen.append(best)
        unreached &= ~reaches[best]
    return chosen, 1 - unreached.mean()


def _shape_mesh(shape: Primitive | TriangleMesh) -> trimesh.Trimesh:
    """A shape as a surface in its own frame, for fitting spheres to it."""
    if isinstance(shape, TriangleMesh):
        return trimesh.Trimesh(shape.vertices, shape.triangles, process=False)
    d = shape.dimensions
    if shape.kind == "box":
        return trimesh.creation.box(extents=d)
    if shape.kind == "sphere":
        return trimesh.creation.icosphere(radius=d[0])
    if shape.kind == "cylinder":
        return trimesh.creation.cylinder(radius=d[1], height=d[0])
    return trimesh.Trimesh(*cone_mesh(d[0], d[1]), process=False)


class RobotSpheres:
    """Spheres on the links of the robot, placed in the base frame for a batch of configurations."""

    def __init__(self, robot: RobotModel, skip_links: tuple[str, ...] | None = None, spacing: float = SPHERE_SPACING):
        self.robot = robot
        self.spacing = spacing
        self._held_fits: OrderedDict[tuple[str, Obstacle], np.ndarray] = OrderedDict()  # (link, object) -> spheres
        self._held_lock = threading.Lock()
        base = robot.spec.base_link
        # The base never moves: a sphere on it adds cost no joint can lower.
        skip = set(skip_links if skip_links is not None else (base,))
        urdf_dir = robot.spec.urdf_path.parent
        self.groups: list[tuple[str, torch.Tensor, torch.Tensor]] = []  # (chain link, offset, spheres (K, 4))
        for link in robot.urdf.robot.links:
            if link.name in skip:
                continue
            meshes = [m for m in (_collision_mesh(c, urdf_dir) for c in link.collisions) if m is not None]
            if meshes:
                # Off the chain (the fingers): rigid on a chain link while their joints are held.
                self._add_group(link.name, fit_spheres(trimesh.util.concatenate(meshes), spacing)[0])
        self._index()

    def _add_group(self, link: str, spheres: np.ndarray) -> None:
        parent, offset = self.robot.anchor(link)
        device, dtype = self.robot.device, self.robot.dtype
        self.groups.append((parent, torch.tensor(offset, dtype=dtype, device=device), torch.tensor(spheres, dtype=dtype, device=device)))

    def _index(self) -> None:
        robot = self.robot
        self.radii = torch.cat([s[:, 3] for _, _, s in self.groups])
        # (S, dof): 1 where joint j moves sphere s, for the point Jacobians of the sphere centres.
        moving = robot.joints_moving
        self.moved_by = torch.cat([
            (torch.arange(robot.dof, device=robot.device) < moving[parent]).to(robot.dtype).expand(len(spheres), -1)
            for parent, _, spheres in self.groups
        ])

    def holding(self, attached: Iterable[AttachedObject]) -> "RobotSpheres":
        """This model plus spheres covering each held object on its link, so that refinement pushes
        held objects out of obstacles as it does the links; this model is unchanged."""
        out = copy.copy(self)
        out.groups = list(self.groups)
        for held in attached:
            out._add_group(held.link, self._held_fit(held))
        out._index()
        return out

    def _held_fit(self, held: AttachedObject) -> np.ndarray:
        """The spheres of a held object in its link's frame, fitted once per (link, object) while it is kept."""
        key = (held.link, held.obstacle)
        with self._held_lock:
            spheres = self._held_fits.get(key)
            if spheres is not None:
                self._held_fits.move_to_end(key)
                return spheres
        meshes = [_shape_mesh(shape).apply_transform(pose.matrix()) for shape, pose in held.obstacle.shapes_in_base()]
        spheres = fit_spheres(trimesh.util.concatenate(meshes), self.spacing, surface_points=HELD_SURFACE_POINTS,
                              candidates=HELD_CANDIDATES)[0]
        with self._held_lock:
            self._held_fits[key] = spheres
            while len(self._held_fits) > HELD_FITS_KEPT:
                self._held_fits.popitem(last=False)
        return spheres

    @property
    def count(self) -> int:
        return len(self.radii)

    def centres(self, q: torch.Tensor) -> torch.Tensor:
        """(B, dof) → (B, S, 3) sphere centres in the base frame."""
        return self.place(self.robot.link_poses(q))

    def place(self, links: dict[str, torch.Tensor]) -> torch.Tensor:
        """Sphere centres (B, S, 3) from link poses the caller already has."""
        out = []
        for parent, offset, spheres in self.groups:
            pose = links[parent] @ offset
            out.append(spheres[:, :3] @ pose[:, :3, :3].transpose(1, 2) + pose[:, None, :3, 3])
        return torch.cat(out, dim=1)


@dataclass(frozen=True)
class ObstacleField:
    """Obstacles as analytic signed distance functions, batched: boxes (also the bounding boxes of
    cones and meshes), spheres and cylinders, each in its own frame."""

    box_inv: torch.Tensor  # (Nb, 4, 4) base → shape frame
    box_half: torch.Tensor  # (Nb, 3)
    sphere: torch.Tensor  # (Ns, 4) centre, radius
    cyl_inv: torch.Tensor  # (Nc, 4, 4)
    cyl_size: torch.Tensor  # (Nc, 2) half height, radius

    @staticmethod
    def build(obstacles: dict[str, Obstacle], device: torch.device, dtype: torch.dtype = torch.float32) -> "ObstacleField":
        boxes, halves, spheres, cyls, sizes = [], [], [], [], []
        for obstacle in obstacles.values():
            for shape, pose in obstacle.shapes_in_base():
                m = pose.matrix()
                if isinstance(shape, TriangleMesh) or shape.kind == "cone":
                    vertices = shape.vertices if isinstance(shape, TriangleMesh) else cone_mesh(*shape.dimensions)[0]
                    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
                    centre = np.eye(4)
                    centre[:3, 3] = (lo + hi) / 2
                    boxes.append(np.linalg.inv(m @ centre))
                    halves.append(np.maximum((hi - lo) / 2, 1e-6))
                elif shape.kind == "box":
                    boxes.append(np.linalg.inv(m))
                    halves.append(np.asarray(shape.dimensions) / 2)
                elif shape.kind == "sphere":
                    spheres.append([*m[:3, 3], shape.dimensions[0]])
                else:
                    cyls.append(np.linalg.inv(m))
                    sizes.append([shape.dimensions[0] / 2, shape.dimensions[1]])

        def tensor(values, shape) -> torch.Tensor:
            return torch.tensor(np.asarray(values, dtype=np.float64).reshape(shape), dtype=dtype, device=device)

        return ObstacleField(
            tensor(boxes, (-1, 4, 4)), tensor(halves, (-1, 3)), tensor(spheres, (-1, 4)), tensor(cyls, (-1, 4, 4)), tensor(sizes, (-1, 2))
        )

    @property
    def empty(self) -> bool:
        return not (len(self.box_half) or len(self.sphere) or len(self.cyl_size))

    def distance(self, points: torch.Tensor) -> torch.Tensor:
        """(..., 3) points → (...) signed distance to the nearest obstacle (inf when there is none)."""
        return self.distance_and_gradient(points)[0]

    def distance_and_gradient(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Signed distance to the nearest obstacle and its gradient in the point (unit length), analytically.

        Refinement needs both for every sphere at every step; autograd would cost twice the distance.
        Distances are taken to every shape, the gradient only for each point's nearest one.
        """
        flat = points.reshape(-1, 3)
        best = torch.full(flat.shape[:1], torch.inf, dtype=flat.dtype, device=flat.device)
        grad = torch.zeros_like(flat)
        rows = torch.arange(len(flat), device=flat.device)
        for kind in ("box", "sphere", "cylinder"):
            found = self._nearest(kind, flat, rows)
            if found is None:
                continue
            d, g = found
            closer = d < best
            best = torch.where(closer, d, best)
            grad = torch.where(closer.unsqueeze(1), g, grad)
        return best.reshape(points.shape[:-1]), grad.reshape(points.shape)

    def _nearest(self, kind: str, flat: torch.Tensor, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(P,) distance to the nearest shape of one kind and (P, 3) its gradient, or None if there is none."""
        if kind == "box" and len(self.box_half):
            local = _to_local(flat, self.box_inv)  # (P, N, 3)
            excess = local.abs() - self.box_half
            d, index = _box_like(excess).min(dim=1)
            inverse, sign = self.box_inv[index], torch.where(local[rows, index] < 0, -1.0, 1.0).to(flat.dtype)
            return d, _to_base(_box_like_gradient(excess[rows, index], sign), inverse)
        if kind == "sphere" and len(self.sphere):
            offset = flat[:, None, :] - self.sphere[:, :3]
            norm = offset.norm(dim=-1)
            d, index = (norm - self.sphere[:, 3]).min(dim=1)
            return d, offset[rows, index] / norm[rows, index].clamp(min=1e-9).unsqueeze(1)
        if kind == "cylinder" and len(self.cyl_size):
            local = _to_local(flat, self.cyl_inv)
            radial = local[..., :2].norm(dim=-1)
            excess = torch.stack([radial - self.cyl_size[:, 1], local[..., 2].abs() - self.cyl_size[:, 0]], dim=-1)
            d, index = _box_like(excess).min(dim=1)
            near, r = local[rows, index], radial[rows, index]
            g2 = _box_like_gradient(excess[rows, index], torch.stack([torch.ones_like(r), torch.where(near[:, 2] < 0, -1.0, 1.0).to(flat.dtype)], dim=1))
            direction = near[:, :2] / r.clamp(min=1e-9).unsqueeze(1)
            return d, _to_base(torch.cat([direction * g2[:, :1], g2[:, 1:]], dim=1), self.cyl_inv[index])
        return None


def _to_local(points: torch.Tensor, inverse: torch.Tensor) -> torch.Tensor:
    """(P, 3) points in the base frame → (P, N, 3) in each of N shape frames."""
    return torch.einsum("nij,pj->pni", inverse[:, :3, :3], points) + inverse[:, :3, 3]


def _to_base(local: torch.Tensor, inverse: torch.Tensor) -> torch.Tensor:
    """(P, 3) directions, each in its own shape frame (inverse (P, 4, 4)) → the base frame."""
    return torch.einsum("pji,pj->pi", inverse[:, :3, :3], local)


def _box_like(excess: torch.Tensor) -> torch.Tensor:
    """Signed distance from per-axis excess over the half sizes (..., A): outside norm + inside max."""
    return excess.clamp(min=0).norm(dim=-1) + excess.max(dim=-1).values.clamp(max=0)


def _box_like_gradient(excess: torch.Tensor, sign: torch.Tensor) -> torch.Tensor:
    """Gradient of `_box_like` in the local coordinates (P, A), given each coordinate's sign."""
    positive = excess.clamp(min=0)
    outside = positive.norm(dim=-1, keepdim=True)
    inside = torch.nn.functional.one_hot(excess.argmax(dim=-1), excess.shape[-1]).to(excess.dtype)
    return torch.where(outside > 0, positive / outside.clamp(min=1e-9), inside) * sign
