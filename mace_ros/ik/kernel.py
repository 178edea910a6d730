"""One refinement iteration as a single compiled loop on the CPU: the twin of `refine.probe`'s torch path.

Why: the torch path is some sixty small tensor operations per iteration (forward kinematics, the
Jacobian, sphere centres, signed distances, the damped least-squares and null-space steps), and for
the batches refinement runs (16-128 rows) each costs more in dispatch than in arithmetic. Here numba
compiles one loop over the rows that does the same arithmetic in registers; it is cached on disk,
so a process compiles it once per install. The torch path stays for `device: cuda` and as the
reference this one is tested against (same results to 1e-6 in float64).

Arrays are float64 whatever the robot's dtype: the kernel reads its inputs once and writes its
outputs once, so the conversion is cheap, and the comparison with the reference is exact to rounding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from mace_ros.world.fk_kernel import ChainArrays, as_f64, cached, walk_chain

SMALL_ANGLE = 1e-4  # rotation.so3_log's regimes, repeated here as the kernel cannot call torch
NEAR_PI = 0.1


@dataclass(frozen=True)
class SphereArrays:
    """The robot's spheres: the chain frame each rides on, its centre in that frame, its radius and
    how many of the first joints move it; and per part (a link or held object, its spheres
    `part_start[i]:part_start[i + 1]`) one sphere around all of them, so that a part far from an
    obstacle skips it in one test instead of one per sphere."""

    frame: np.ndarray  # (S,) int64
    centre: np.ndarray  # (S, 3)
    radius: np.ndarray  # (S,)
    joints: np.ndarray  # (S,) int64
    part_start: np.ndarray  # (P + 1,) int64
    part_frame: np.ndarray  # (P,) int64
    part_centre: np.ndarray  # (P, 3)
    part_radius: np.ndarray  # (P,)


@dataclass(frozen=True)
class FieldArrays:
    """An `ObstacleField` as float64 arrays (same layout), with a bounding sphere (centre, radius) per
    box and cylinder: a robot sphere farther than its margin from a shape's bound cannot touch it."""

    box_inv: np.ndarray
    box_half: np.ndarray
    sphere: np.ndarray
    cyl_inv: np.ndarray
    cyl_size: np.ndarray
    box_bound: np.ndarray  # (Nb, 4)
    cyl_bound: np.ndarray  # (Nc, 4)


@dataclass(frozen=True)
class StepSettings:
    """What one iteration needs of `RefineOptions` and the task."""

    position_tolerance: float
    orientation_tolerance: float
    damping: float
    max_step: float
    clearance: float
    max_null_step: float
    rotation_scale: float


def spheres_of(spheres) -> SphereArrays:
    return cached(spheres, sphere_arrays)


def field_of(field) -> FieldArrays:
    return cached(field, field_arrays)


def settings_of(options) -> StepSettings:
    return StepSettings(options.position_tolerance, options.orientation_tolerance, options.damping, options.max_step,
                        options.clearance, options.max_null_step, options.rotation_scale)


def sphere_arrays(spheres) -> SphereArrays:
    """`RobotSpheres` as the kernel reads them: each centre moved into its chain frame."""
    robot = spheres.robot
    index = {link: i for i, link in enumerate(robot.chain_links)}
    moving = robot.joints_moving
    frame, centre, radius, joints = [], [], [], []
    part_start, part_frame, part_centre, part_radius = [0], [], [], []
    for parent, offset, balls in spheres.groups:
        offset, balls = as_f64(offset), as_f64(balls)
        centres = balls[:, :3] @ offset[:3, :3].T + offset[:3, 3]
        frame += [index[parent]] * len(balls)
        centre += list(centres)
        radius += list(balls[:, 3])
        joints += [moving[parent]] * len(balls)
        middle = (centres.min(axis=0) + centres.max(axis=0)) / 2
        part_start.append(len(radius))
        part_frame.append(index[parent])
        part_centre.append(middle)
        part_radius.append(float(np.max(np.linalg.norm(centres - middle, axis=1) + balls[:, 3])))
    return SphereArrays(np.array(frame, dtype=np.int64), np.array(centre, dtype=np.float64).reshape(-1, 3),
                        np.array(radius, dtype=np.float64), np.array(joints, dtype=np.int64), np.array(part_start, dtype=np.int64),
                        np.array(part_frame, dtype=np.int64), np.array(part_centre, dtype=np.float64).reshape(-1, 3),
                        np.array(part_radius, dtype=np.float64))


def _bounds(inverse: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """(N, 4): each shape's frame origin in the base frame (inverse maps base → shape) and `radius`."""
    centre = -np.einsum("nji,nj->ni", inverse[:, :3, :3], inverse[:, :3, 3])
    return np.concatenate([centre, radius[:, None]], axis=1)


def field_arrays(field) -> FieldArrays:
    box_inv, box_half = as_f64(field.box_inv).reshape(-1, 4, 4), as_f64(field.box_half).reshape(-1, 3)
    cyl_inv, cyl_size = as_f64(field.cyl_inv).reshape(-1, 4, 4), as_f64(field.cyl_size).reshape(-1, 2)
    return FieldArrays(box_inv, box_half, as_f64(field.sphere).reshape(-1, 4), cyl_inv, cyl_size,
                       _bounds(box_inv, np.linalg.norm(box_half, axis=1)), _bounds(cyl_inv, np.linalg.norm(cyl_size, axis=1)))


EMPTY_FIELD = FieldArrays(np.zeros((0, 4, 4)), np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 4, 4)), np.zeros((0, 2)),
                          np.zeros((0, 4)), np.zeros((0, 4)))
NO_SPHERES = SphereArrays(np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros(1, dtype=np.int64),
                          np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros(0))


def probe_rows(chain: ChainArrays, q: np.ndarray, target: np.ndarray, rotation: np.ndarray | None, settings: StepSettings,
               spheres: SphereArrays | None, field: FieldArrays | None, aware: np.ndarray | None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(residual (B, m), converged (B,), contact (B,), stepped (B, dof)) for rows `q` (B, dof), each with
    its `target` (B, 3) and, for the full pose, `rotation` (B, 3, 3); `aware` (B,) as in `refine.probe`
    (None: a task-only step, no contact cost)."""
    rows, dof = q.shape
    pose = rotation is not None
    contact_on = aware is not None and spheres is not None and field is not None
    m = 6 if pose else 3
    residual = np.empty((rows, m))
    converged = np.empty(rows, dtype=np.bool_)
    contact = np.zeros(rows)
    stepped = np.empty((rows, dof))
    _probe(q, chain.offsets, chain.axes, chain.joint, chain.lower, chain.upper, target,
           rotation if pose else np.zeros((rows, 3, 3)), pose, settings.rotation_scale, settings.position_tolerance,
           settings.orientation_tolerance, settings.damping, settings.max_step,
           *(_spheres(spheres if contact_on else NO_SPHERES)), *(_field(field if contact_on else EMPTY_FIELD)),
           np.ascontiguousarray(aware) if contact_on else np.zeros(rows, dtype=np.bool_), contact_on, settings.clearance, settings.max_null_step,
           residual, converged, contact, stepped)
    return residual, converged, contact, stepped


def _spheres(s: SphereArrays) -> tuple:
    return s.centre, s.radius, s.joints, s.part_start, s.part_frame, s.part_centre, s.part_radius  # a sphere's frame: its part's


def _field(f: FieldArrays) -> tuple:
    return f.box_inv, f.box_half, f.sphere, f.cyl_inv, f.cyl_size, f.box_bound, f.cyl_bound


# ---- the compiled loop ---------------------------------------------------------------------------
_jit = numba.njit(cache=True, nogil=True)
# Helpers are inlined into the loop: a call that passes arrays costs a reference count per array,
# which for a sphere's distance query was most of its time.
_inline = numba.njit(cache=True, nogil=True, inline="always")


@_inline
def _so3_log(r: np.ndarray, out: np.ndarray) -> None:
    """rotation.so3_log for one matrix."""
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    cos = min(1.0, max(-1.0, (trace - 1.0) / 2.0))
    s0, s1, s2 = r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]
    angle = math.atan2(math.sqrt(s0 * s0 + s1 * s1 + s2 * s2) / 2.0, cos)
    if angle > math.pi - NEAR_PI:
        best, column = -np.inf, 0
        for i in range(3):
            d = r[i, i] - cos
            if d > best:
                best, column = d, i
        a = np.empty(3)
        for i in range(3):
            a[i] = (r[i, column] + r[column, i]) / 2.0 - (cos if i == column else 0.0)
        norm = max(math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]), 1e-12)
        sign = -1.0 if (a[0] * s0 + a[1] * s1 + a[2] * s2) / norm < 0 else 1.0
        for i in range(3):
            out[i] = sign * a[i] / norm * angle
        return
    scale = 0.5 + angle * angle / 12.0 if angle < SMALL_ANGLE else angle / max(2.0 * math.sin(angle), 1e-12)
    out[0], out[1], out[2] = s0 * scale, s1 * scale, s2 * scale


@_inline
def _box_like(e0: float, e1: float, e2: float, n: int, s0: float, s1: float, s2: float, g: np.ndarray) -> float:
    """spheres._box_like and its gradient (into g[:n]) for n = 2 or 3 excesses with their signs."""
    p0, p1, p2 = max(e0, 0.0), max(e1, 0.0), max(e2, 0.0) if n == 3 else 0.0
    outside = math.sqrt(p0 * p0 + p1 * p1 + p2 * p2)
    top, arg = e0, 0
    if e1 > top:
        top, arg = e1, 1
    if n == 3 and e2 > top:
        top, arg = e2, 2
    if outside > 0:
        g[0], g[1], g[2] = p0 / outside * s0, p1 / outside * s1, p2 / outside * s2
    else:
        g[0], g[1], g[2] = (s0 if arg == 0 else 0.0), (s1 if arg == 1 else 0.0), (s2 if arg == 2 else 0.0)
    return outside + min(top, 0.0)


@_inline
def _far(p: np.ndarray, bound: np.ndarray, k: int, limit: float) -> bool:
    """Whether p is at least `limit` from everything inside the bounding sphere `bound[k]`."""
    d0, d1, d2 = p[0] - bound[k, 0], p[1] - bound[k, 1], p[2] - bound[k, 2]
    reach = limit + bound[k, 3]
    return d0 * d0 + d1 * d1 + d2 * d2 >= reach * reach


@_inline
def _box_distance(p: np.ndarray, k: int, box_inv, box_half, g: np.ndarray, local: np.ndarray) -> float:
    """Signed distance from p to box k; its gradient in the box's frame into g, p in that frame into `local`."""
    for i in range(3):
        local[i] = box_inv[k, i, 0] * p[0] + box_inv[k, i, 1] * p[1] + box_inv[k, i, 2] * p[2] + box_inv[k, i, 3]
    return _box_like(abs(local[0]) - box_half[k, 0], abs(local[1]) - box_half[k, 1], abs(local[2]) - box_half[k, 2], 3,
                     -1.0 if local[0] < 0 else 1.0, -1.0 if local[1] < 0 else 1.0, -1.0 if local[2] < 0 else 1.0, g)


@_inline
def _cylinder_distance(p: np.ndarray, k: int, cyl_inv, cyl_size, g: np.ndarray, local: np.ndarray) -> float:
    """Signed distance from p to cylinder k; its (radial, axial) gradient into g[:2], p in its frame into `local`."""
    for i in range(3):
        local[i] = cyl_inv[k, i, 0] * p[0] + cyl_inv[k, i, 1] * p[1] + cyl_inv[k, i, 2] * p[2] + cyl_inv[k, i, 3]
    radial = math.sqrt(local[0] * local[0] + local[1] * local[1])
    return _box_like(radial - cyl_size[k, 1], abs(local[2]) - cyl_size[k, 0], 0.0, 2, 1.0, -1.0 if local[2] < 0 else 1.0, 1.0, g)


@_inline
def _nearest(p: np.ndarray, limit: float, box_inv, box_half, sphere, cyl_inv, cyl_size, box_bound, cyl_bound, near: np.ndarray,
             normal: np.ndarray, g: np.ndarray, local: np.ndarray) -> float:
    """ObstacleField.distance_and_gradient for one point, where it is below `limit`: the signed distance
    to the nearest shape (boxes, then spheres, then cylinders; the first of equals) and its unit
    gradient in `normal`. Shapes not `near` (boxes, spheres, cylinders in that order), or whose bounding
    sphere is `limit` away, are skipped: the result is the same whenever the distance is below `limit`
    (inf otherwise). `g` and `local` are scratch space."""
    best = np.inf
    boxes, spheres = box_half.shape[0], sphere.shape[0]
    for k in range(boxes):
        if not near[k] or _far(p, box_bound, k, limit):
            continue
        d = _box_distance(p, k, box_inv, box_half, g, local)
        if d < best:
            best = d
            for i in range(3):
                normal[i] = box_inv[k, 0, i] * g[0] + box_inv[k, 1, i] * g[1] + box_inv[k, 2, i] * g[2]
    for k in range(spheres):
        if not near[boxes + k]:
            continue
        o0, o1, o2 = p[0] - sphere[k, 0], p[1] - sphere[k, 1], p[2] - sphere[k, 2]
        norm = math.sqrt(o0 * o0 + o1 * o1 + o2 * o2)
        d = norm - sphere[k, 3]
        if d < best:
            best = d
            norm = max(norm, 1e-9)
            normal[0], normal[1], normal[2] = o0 / norm, o1 / norm, o2 / norm
    for k in range(cyl_size.shape[0]):
        if not near[boxes + spheres + k] or _far(p, cyl_bound, k, limit):
            continue
        d = _cylinder_distance(p, k, cyl_inv, cyl_size, g, local)
        if d < best:
            best = d
            r = max(math.sqrt(local[0] * local[0] + local[1] * local[1]), 1e-9)
            l0, l1, l2 = local[0] / r * g[0], local[1] / r * g[0], g[1]
            for i in range(3):
                normal[i] = cyl_inv[k, 0, i] * l0 + cyl_inv[k, 1, i] * l1 + cyl_inv[k, 2, i] * l2
    return best


@_inline
def _mark_near(p: np.ndarray, limit: float, box_inv, box_half, sphere, cyl_inv, cyl_size, box_bound, cyl_bound, near: np.ndarray,
               g: np.ndarray, local: np.ndarray) -> bool:
    """Which shapes come closer than `limit` to p (into `near`, boxes then spheres then cylinders), and
    whether any does. With p a part's bounding centre and `limit` its radius plus the clearance, a shape
    not near is at least the clearance from every sphere of the part: the signed distance moves no
    faster than the point, so it is skipped for all of them and nothing they compute changes."""
    boxes, spheres = box_half.shape[0], sphere.shape[0]
    any_near = False
    for k in range(boxes):
        near[k] = not _far(p, box_bound, k, limit) and _box_distance(p, k, box_inv, box_half, g, local) < limit
        any_near = any_near or near[k]
    for k in range(spheres):
        o0, o1, o2 = p[0] - sphere[k, 0], p[1] - sphere[k, 1], p[2] - sphere[k, 2]
        near[boxes + k] = math.sqrt(o0 * o0 + o1 * o1 + o2 * o2) - sphere[k, 3] < limit
        any_near = any_near or near[boxes + k]
    for k in range(cyl_size.shape[0]):
        near[boxes + spheres + k] = not _far(p, cyl_bound, k, limit) and _cylinder_distance(p, k, cyl_inv, cyl_size, g, local) < limit
        any_near = any_near or near[boxes + spheres + k]
    return any_near


@_jit
def _probe(q, offsets, axes, joint, lower, upper, target, rotation, pose, scale, tol, angle_tol, damping, max_step,
           s_centre, s_radius, s_joints, part_start, part_frame, part_centre, part_radius, box_inv, box_half, sphere, cyl_inv,
           cyl_size, box_bound, cyl_bound, aware, contact_on, clearance, max_null_step, residual, converged, contact, stepped):
    rows, dof = q.shape
    frames = offsets.shape[0]
    m = 6 if pose else 3
    links = np.empty((frames, 4, 4))
    origins = np.empty((dof, 3))
    world_axes = np.empty((dof, 3))
    jac = np.empty((m, dof))
    a = np.empty((m, m))
    x = np.empty((m, dof))  # A^-1 J: the pseudo-inverse is its transpose
    t = np.empty((4, 4))
    fk_scratch = np.empty((4, 4))
    rot = np.empty((3, 3))
    err = np.empty((3, 3))
    log = np.empty(3)
    centre = np.empty(3)
    normal = np.empty(3)
    g_scratch = np.empty(3)
    local_scratch = np.empty(3)
    gradient = np.empty(dof)
    step = np.empty(dof)
    null = np.empty(dof)
    jg = np.empty(m)
    near = np.empty(box_half.shape[0] + sphere.shape[0] + cyl_size.shape[0], dtype=np.bool_)
    for b in range(rows):
        walk_chain(q, b, offsets, axes, joint, t, links, origins, world_axes, fk_scratch, rot)
        # The task: residual, Jacobian, converged.
        for j in range(dof):
            d0, d1, d2 = t[0, 3] - origins[j, 0], t[1, 3] - origins[j, 1], t[2, 3] - origins[j, 2]
            w0, w1, w2 = world_axes[j, 0], world_axes[j, 1], world_axes[j, 2]
            jac[0, j] = w1 * d2 - w2 * d1
            jac[1, j] = w2 * d0 - w0 * d2
            jac[2, j] = w0 * d1 - w1 * d0
        for i in range(3):
            residual[b, i] = target[b, i] - t[i, 3]
        position_error = math.sqrt(residual[b, 0] ** 2 + residual[b, 1] ** 2 + residual[b, 2] ** 2)
        done = position_error <= tol * 0.5
        if pose:
            for i in range(3):
                for j in range(3):
                    err[i, j] = rotation[b, i, 0] * t[j, 0] + rotation[b, i, 1] * t[j, 1] + rotation[b, i, 2] * t[j, 2]
            _so3_log(err, log)
            done = done and math.sqrt(log[0] ** 2 + log[1] ** 2 + log[2] ** 2) <= angle_tol * 0.5
            for i in range(3):
                residual[b, 3 + i] = scale * log[i]
                for j in range(dof):
                    jac[3 + i, j] = scale * world_axes[j, i]
        converged[b] = done
        # Damped least squares: x = (J J^T + damping^2 I)^-1 J by Cholesky; the step is x^T r, norm-capped.
        for i in range(m):
            for j in range(i + 1):
                v = 0.0
                for k in range(dof):
                    v += jac[i, k] * jac[j, k]
                a[i, j] = v + (damping * damping if i == j else 0.0)
        for i in range(m):  # a's lower triangle becomes L, A = L L^T
            for j in range(i + 1):
                v = a[i, j]
                for k in range(j):
                    v -= a[i, k] * a[j, k]
                a[i, j] = math.sqrt(v) if i == j else v / a[j, j]
        for c in range(dof):
            for i in range(m):  # forward: L y = J[:, c]
                v = jac[i, c]
                for k in range(i):
                    v -= a[i, k] * x[k, c]
                x[i, c] = v / a[i, i]
            for i in range(m - 1, -1, -1):  # back: L^T x = y
                v = x[i, c]
                for k in range(i + 1, m):
                    v -= a[k, i] * x[k, c]
                x[i, c] = v / a[i, i]
        norm = 0.0
        for c in range(dof):
            v = 0.0
            for i in range(m):
                v += x[i, c] * residual[b, i]
            step[c] = v
            norm += v * v
        cap = min(max_step / max(math.sqrt(norm), 1e-12), 1.0)
        for c in range(dof):
            step[c] *= cap
        if contact_on:
            # Contact cost of the spheres and its gradient in the joints (chain rule through each centre's point Jacobian).
            cost = 0.0
            for c in range(dof):
                gradient[c] = 0.0
            for part in range(part_radius.shape[0]):
                f = part_frame[part]
                for i in range(3):
                    centre[i] = (links[f, i, 0] * part_centre[part, 0] + links[f, i, 1] * part_centre[part, 1]
                                 + links[f, i, 2] * part_centre[part, 2] + links[f, i, 3])
                if not _mark_near(centre, clearance + part_radius[part], box_inv, box_half, sphere, cyl_inv, cyl_size, box_bound,
                                  cyl_bound, near, g_scratch, local_scratch):
                    continue
                for s in range(part_start[part], part_start[part + 1]):  # on the part's frame f
                    for i in range(3):
                        centre[i] = (links[f, i, 0] * s_centre[s, 0] + links[f, i, 1] * s_centre[s, 1] + links[f, i, 2] * s_centre[s, 2]
                                     + links[f, i, 3])
                    distance = _nearest(centre, clearance + s_radius[s], box_inv, box_half, sphere, cyl_inv, cyl_size, box_bound,
                                        cyl_bound, near, normal, g_scratch, local_scratch)
                    depth = max(clearance - (distance - s_radius[s]), 0.0)
                    if depth <= 0.0:
                        continue
                    cost += depth * depth
                    g0, g1, g2 = -2.0 * depth * normal[0], -2.0 * depth * normal[1], -2.0 * depth * normal[2]
                    for j in range(s_joints[s]):
                        d0, d1, d2 = centre[0] - origins[j, 0], centre[1] - origins[j, 1], centre[2] - origins[j, 2]
                        gradient[j] += (world_axes[j, 0] * (d1 * g2 - d2 * g1) + world_axes[j, 1] * (d2 * g0 - d0 * g2)
                                        + world_axes[j, 2] * (d0 * g1 - d1 * g0))
            contact[b] = cost
            # Null-space descent: (I - x^T J) gradient, a Gauss-Newton length, norm-capped; only on aware rows.
            for i in range(m):
                v = 0.0
                for c in range(dof):
                    v += jac[i, c] * gradient[c]
                jg[i] = v
            square = 0.0
            for c in range(dof):
                v = gradient[c]
                for i in range(m):
                    v -= x[i, c] * jg[i]
                null[c] = v
                square += v * v
            length = 2.0 * cost / max(square, 1e-12)
            norm = 0.0
            for c in range(dof):
                null[c] = -null[c] * length
                norm += null[c] * null[c]
            cap = min(max_null_step / max(math.sqrt(norm), 1e-12), 1.0)
            for c in range(dof):
                step[c] += null[c] * cap if aware[b] else 0.0
        for c in range(dof):
            stepped[b, c] = min(max(q[b, c] + step[c], lower[c]), upper[c])


def _compile() -> None:
    """Compile (or load from the on-disk cache) every variant the solver calls, at import: a first
    compile takes seconds, and inside a request's budget it would spend all of it."""
    chain = ChainArrays(np.eye(4)[None].repeat(2, axis=0), np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0]]), np.array([0, -1]),
                        np.array([-1.0]), np.array([1.0]))
    q, target, settings = np.zeros((1, 1)), np.zeros((1, 3)), StepSettings(1e-3, 1e-2, 0.02, 0.5, 0.005, 0.5, 0.1)
    spheres = SphereArrays(np.array([1]), np.zeros((1, 3)), np.array([0.05]), np.array([1]), np.array([0, 1]), np.array([1]),
                           np.zeros((1, 3)), np.array([0.05]))
    for rotation in (None, np.eye(3)[None]):
        probe_rows(chain, q, target, rotation, settings, None, None, None)
        probe_rows(chain, q, target, rotation, settings, spheres, EMPTY_FIELD, np.ones(1, dtype=np.bool_))


_compile()
