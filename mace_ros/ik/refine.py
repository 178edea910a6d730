"""Obstacle-aware refinement: converge to the target while moving out of contact, for a whole batch.

Each step is damped least squares on the positional Jacobian (the task) plus a descent of the
sphere model's penetration cost projected into the task's null space: position-only IK leaves the
Panda four redundant degrees of freedom, and moving in them does not undo the task to first order.
The null-space step is a Gauss-Newton step along the projected gradient, so a candidate 1 cm in
contact moves about 1 cm out of it per step. Joints stay inside their limits.

`refine_pose` runs the same loop on the full pose: the 6-D task stacks the position error over the
rotation error (the log map of R_target R^T) scaled by `rotation_scale` metres per radian, and the
geometric Jacobian (angular rows: the joint axes). A 7-DoF arm then has a one-dimensional null
space left for the collision descent.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch

from mace_ros.ik import kernel
from mace_ros.world.fk_kernel import as_f64, chain_of
from mace_ros.world.robot import RobotModel
from mace_ros.world.rotation import rotation_error
from mace_ros.world.spheres import ObstacleField, RobotSpheres


MIN_POLISH = 3  # task-only steps taken even past the deadline: a candidate pushed off the target returns


@dataclass(frozen=True)
class RefineOptions:
    position_tolerance: float = 1e-3  # m: converged when the tip is this close
    iterations: int = 8  # with the collision term
    damping: float = 0.02  # damped least squares lambda
    max_step: float = 0.5  # rad, norm of one step
    # m: the margin to obstacles refinement aims for on the sphere model, beyond the world's padding (the
    # solver adds it). 0: the spheres already reach up to 1.5 cm beyond the links (`spheres.SPHERE_TOLERANCE`);
    # in process, 60 goals a scene, 0 against 5 mm: tunnel, slot, back_cubby, side_box x 0.91-0.95 in time.
    clearance: float = 0.0
    max_null_step: float = 0.5  # rad, norm of one null-space (collision) step
    polish: int = 6  # final iterations on the task alone (no collision term)
    orientation_tolerance: float = 0.01  # rad: refine_pose's convergence on the rotation
    rotation_scale: float = 0.1  # m per rad: weight of the rotation error against the position error (refine_pose)
    compiled: bool = True  # on the CPU, each iteration is one compiled kernel call (False: the torch path, the reference)


@dataclass
class Refined:
    q: torch.Tensor  # (B, dof)
    error: torch.Tensor  # (B,) m, tip distance to the target
    contact: torch.Tensor  # (B,) the sphere model's penetration cost (0: clear by the margin)


@dataclass
class RefinedPose(Refined):
    rotation_error: torch.Tensor  # (B,) rad, angle between the tip's rotation and the target's


def contact_cost(spheres: RobotSpheres, field: ObstacleField, centres: torch.Tensor, clearance: float) -> torch.Tensor:
    """(B,) sum over spheres of the squared depth by which each is closer than `clearance` to an obstacle."""
    depth = (clearance - (field.distance(centres) - spheres.radii)).clamp(min=0)
    return depth.square().sum(dim=1)


def _contact_and_gradient(
    spheres: RobotSpheres, field: ObstacleField, links: dict[str, torch.Tensor], origins: torch.Tensor, axes: torch.Tensor,
    clearance: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Contact cost (B,) and its gradient in the joints (B, dof), from one forward pass.

    The distance field gives its gradient analytically; the chain rule to the joints uses each
    sphere centre's point Jacobian, z_j x (c - p_j), folded into two sums per joint (triple product).
    """
    centres = spheres.place(links)
    distance, normal = field.distance_and_gradient(centres)
    depth = (clearance - (distance - spheres.radii)).clamp(min=0)
    cost = depth.square().sum(dim=1)
    g = -2 * depth.unsqueeze(-1) * normal  # (B, S, 3): d cost / d centre
    moved = spheres.moved_by  # (S, dof)
    moment = torch.einsum("bsk,sj->bjk", torch.linalg.cross(centres, g, dim=2), moved)
    force = torch.einsum("bsk,sj->bjk", g, moved)
    gradient = (axes * (moment - torch.linalg.cross(origins, force, dim=2))).sum(dim=2)
    return cost, gradient


@dataclass(frozen=True)
class PositionTask:
    """The tip at `target` ((B, 3) or (3,)); converged at half the tolerance, so the check has slack.

    A task maps one forward pass (tip, positional Jacobian, link poses, joint axes) to its residual
    (B, m), Jacobian (B, m, dof) and which candidates have converged (B,); the compiled kernel reads
    its fields instead."""

    target: torch.Tensor
    options: RefineOptions
    rotation: None = None

    def __call__(self, tip: torch.Tensor, jac: torch.Tensor, links: dict, axes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        residual = self.target - tip
        return residual, jac, residual.norm(dim=1) <= self.options.position_tolerance * 0.5


@dataclass(frozen=True)
class PoseTask:
    """The tip at `target` with `rotation` ((B, 3, 3) or (3, 3)): the position error over `rotation_scale` x
    the rotation error (log map), and the geometric Jacobian (angular rows: the joint axes)."""

    tip_link: str
    target: torch.Tensor
    rotation: torch.Tensor
    options: RefineOptions

    def __call__(self, tip: torch.Tensor, jac: torch.Tensor, links: dict, axes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        options, scale = self.options, self.options.rotation_scale
        position_error = self.target - tip
        angular_error = rotation_error(self.rotation, links[self.tip_link][:, :3, :3])
        converged = (position_error.norm(dim=1) <= options.position_tolerance * 0.5) & (
            angular_error.norm(dim=1) <= options.orientation_tolerance * 0.5)
        residual = torch.cat([position_error, scale * angular_error], dim=1)
        return residual, torch.cat([jac, scale * axes.transpose(1, 2)], dim=1), converged


Task = PositionTask | PoseTask


def position_task(target: torch.Tensor, options: RefineOptions) -> PositionTask:
    return PositionTask(target, options)


def pose_task(tip_link: str, target: torch.Tensor, rotation: torch.Tensor, options: RefineOptions) -> PoseTask:
    return PoseTask(tip_link, target, rotation, options)


@dataclass
class Probe:
    """What one forward pass says about a batch, and where one step would take each candidate."""

    residual: torch.Tensor  # (B, m) the task's residual at q
    converged: torch.Tensor  # (B,) at q
    contact: torch.Tensor  # (B,) the sphere model's penetration cost at q (zeros without obstacles)
    stepped: torch.Tensor  # (B, dof) q after one step: the task's, plus the contact descent on `aware` rows


def probe(
    robot: RobotModel, q: torch.Tensor, task: Task, options: RefineOptions, spheres: RobotSpheres | None,
    field: ObstacleField | None, aware: torch.Tensor | None,
) -> Probe:
    """One refinement iteration's arithmetic for a batch; the caller decides which candidates move.

    `aware` (B,) selects the rows that also descend the contact cost (None: none do, and the contact
    cost is not computed: a task-only step). On the CPU with `options.compiled`, the kernel does it
    in one call (`kernel.py`); this torch path is the reference and runs on other devices."""
    if options.compiled and q.device.type == "cpu":
        return _compiled_probe(robot, q, task, options, spheres, field, aware)
    fk = robot.kinematics(q)
    residual, jac, converged = task(fk.tip, fk.jacobian, fk.links, fk.joint_axes)
    pinv, step = _task_step(jac, residual, options)
    if aware is None or spheres is None or field is None or field.empty:
        return Probe(residual, converged, torch.zeros_like(residual[:, 0]), robot.clamp(q + step))
    contact, gradient = _contact_and_gradient(spheres, field, fk.links, fk.joint_origins, fk.joint_axes, options.clearance)
    identity = torch.eye(robot.dof, dtype=q.dtype, device=q.device)
    projected = ((identity - pinv @ jac) @ gradient.unsqueeze(-1)).squeeze(-1)
    null = -projected * (2 * contact / projected.square().sum(dim=1).clamp(min=1e-12)).unsqueeze(1)
    null = null * (options.max_null_step / null.norm(dim=1, keepdim=True).clamp(min=1e-12)).clamp(max=1.0)
    return Probe(residual, converged, contact, robot.clamp(q + step + null * aware.unsqueeze(1).to(q.dtype)))


def _compiled_probe(
    robot: RobotModel, q: torch.Tensor, task: Task, options: RefineOptions, spheres: RobotSpheres | None,
    field: ObstacleField | None, aware: torch.Tensor | None,
) -> Probe:
    rows = len(q)
    contact_on = aware is not None and spheres is not None and field is not None and not field.empty
    target = task.target.expand(rows, 3)
    rotation = None if task.rotation is None else as_f64(task.rotation.expand(rows, 3, 3))
    residual, converged, contact, stepped = kernel.probe_rows(
        chain_of(robot), as_f64(q), as_f64(target), rotation, kernel.settings_of(options),
        kernel.spheres_of(spheres) if contact_on else None, kernel.field_of(field) if contact_on else None,
        aware.numpy() if contact_on else None)
    return Probe(torch.from_numpy(residual).to(q.dtype), torch.from_numpy(converged), torch.from_numpy(contact).to(q.dtype),
                 torch.from_numpy(stepped).to(q.dtype))


@dataclass
class Advanced:
    """One step of the refinement policy over a batch: where each candidate is now and whether it is done."""

    probe: Probe  # the forward pass at the rows' previous q
    q: torch.Tensor  # (B, dof) after the step (rows that are done keep their q)
    iterations: torch.Tensor  # (B,) contact-descent steps taken
    polished: torch.Tensor  # (B,) task-only steps taken
    finished: torch.Tensor  # (B,) converged, and clear while it still descends the contact cost
    gave_up: torch.Tensor  # (B,) out of steps without converging

    @property
    def done(self) -> torch.Tensor:
        return self.finished | self.gave_up


def advance(
    robot: RobotModel, q: torch.Tensor, iterations: torch.Tensor, polished: torch.Tensor, task: Task, options: RefineOptions,
    spheres: RobotSpheres | None, field: ObstacleField | None, stop_descent: torch.Tensor | bool = False,
    short_polish: torch.Tensor | bool = False,
) -> Advanced:
    """The one refinement policy, for serving (`BatchSolver`) and tuning (`refine`) alike.

    Among obstacles each candidate first descends the contact cost in the task's null space for up
    to `iterations` steps (until converged and clear, or `stop_descent`), then polishes on the task alone for
    up to `polish` steps (without obstacles: `iterations + polish` task steps). With `short_polish`, a
    candidate still polishing stops after `MIN_POLISH` steps, so that one pushed off the target by the
    descent comes back to it first.
    """
    aware_scene = spheres is not None and field is not None and not field.empty
    aware = (iterations < options.iterations) & ~torch.as_tensor(stop_descent, device=q.device) if aware_scene else None
    p = probe(robot, q, task, options, spheres if aware_scene else None, field if aware_scene else None, aware)
    descending = aware if aware is not None else torch.zeros_like(p.converged)
    finished = p.converged & ((p.contact <= 0) | ~descending)
    limit = options.polish if aware_scene else options.iterations + options.polish
    short_polish = torch.as_tensor(short_polish, device=q.device)
    gave_up = ~finished & ~descending & ((polished >= limit) | ((polished >= MIN_POLISH) & short_polish))
    moving = ~(finished | gave_up)
    return Advanced(p, torch.where(moving.unsqueeze(1), p.stepped, q), iterations + (moving & descending),
                    polished + (moving & ~descending), finished, gave_up)


def _rows(value: torch.Tensor, rows: torch.Tensor, single: int) -> torch.Tensor:
    """`value` for the candidates `rows`: one shared target (`single` dimensions) or one per candidate."""
    return value if value.dim() == single else value[rows]


def _descend(
    robot: RobotModel, q: torch.Tensor, task_for: Callable[[torch.Tensor], Task], options: RefineOptions, spheres: RobotSpheres | None,
    field: ObstacleField | None, deadline: float, enough: int, enough_in_free_space: bool = False,
) -> torch.Tensor:
    """Refine a batch until every candidate is done (`advance`), or `enough` of them are converged and
    clear (among no obstacles only with `enough_in_free_space`); past `deadline` the contact descent
    stops and the polish ends after `MIN_POLISH` steps. `task_for(rows)` is the task of those candidates."""
    aware = spheres is not None and field is not None and not field.empty
    count_enough = enough > 0 and (aware or enough_in_free_space)
    q = q.detach().clone()
    rows = torch.arange(len(q), device=q.device)  # the candidates still moving
    iterations = torch.zeros(len(q), dtype=torch.long, device=q.device)
    polished = torch.zeros_like(iterations)
    good = 0
    while len(rows):
        past_deadline = time.monotonic() > deadline
        a = advance(robot, q[rows], iterations, polished, task_for(rows), options, spheres, field,
                    stop_descent=past_deadline, short_polish=past_deadline)
        q[rows] = a.q
        good += int((a.finished & (a.probe.contact <= 0)).sum())
        if count_enough and good >= enough:
            break
        keep = ~a.done
        rows, iterations, polished = rows[keep], a.iterations[keep], a.polished[keep]
    return q


def _task_step(jac: torch.Tensor, residual: torch.Tensor, options: RefineOptions) -> tuple[torch.Tensor, torch.Tensor]:
    """Damped least squares: the task's pseudo-inverse (B, dof, m) and its step (B, dof), norm-capped."""
    eye = torch.eye(residual.shape[1], dtype=jac.dtype, device=jac.device)
    pinv = jac.transpose(1, 2) @ torch.linalg.inv(jac @ jac.transpose(1, 2) + options.damping**2 * eye)
    step = (pinv @ residual.unsqueeze(-1)).squeeze(-1)
    return pinv, step * (options.max_step / step.norm(dim=1, keepdim=True).clamp(min=1e-12)).clamp(max=1.0)


def _final_contact(spheres: RobotSpheres | None, field: ObstacleField | None, links: dict[str, torch.Tensor],
                   options: RefineOptions, like: torch.Tensor) -> torch.Tensor:
    if spheres is not None and field is not None and not field.empty:
        return contact_cost(spheres, field, spheres.place(links), options.clearance)
    return torch.zeros(len(like), dtype=like.dtype, device=like.device)


@torch.no_grad()
def refine(
    robot: RobotModel,
    q: torch.Tensor,
    target: torch.Tensor,
    options: RefineOptions = RefineOptions(),
    spheres: RobotSpheres | None = None,
    field: ObstacleField | None = None,
    deadline: float = math.inf,
    enough: int = 0,
) -> Refined:
    """Refine a batch toward `target`; with `spheres` and a non-empty `field`, also out of contact.

    The last `polish` iterations drop the collision term, so that a candidate that cannot get clear
    still converges to the target (the exact check then has the last word). With `enough` > 0 it
    stops as soon as that many candidates are converged and clear: a request for one answer need
    not wait for the hardest candidates of the batch.
    """
    q = _descend(robot, q, lambda rows: position_task(_rows(target, rows, 1), options), options, spheres, field, deadline, enough)
    fk = robot.kinematics(q)
    return Refined(q, (fk.tip - target).norm(dim=1), _final_contact(spheres, field, fk.links, options, q))


@torch.no_grad()
def refine_pose(
    robot: RobotModel,
    q: torch.Tensor,
    target: torch.Tensor,
    rotation: torch.Tensor,
    options: RefineOptions = RefineOptions(),
    spheres: RobotSpheres | None = None,
    field: ObstacleField | None = None,
    deadline: float = math.inf,
    enough: int = 0,
) -> RefinedPose:
    """Refine a batch toward the pose (`target` (B, 3) or (3,), `rotation` (B, 3, 3) or (3, 3)), as `refine` does
    for a position: converged when within `position_tolerance` and `orientation_tolerance`.

    `enough` applies in free space too: with one redundant degree of freedom some candidates end at
    a joint limit and never converge, so without it every call would run all its iterations.
    """
    tip_link = robot.spec.tip_link
    q = _descend(robot, q, lambda rows: pose_task(tip_link, _rows(target, rows, 1), _rows(rotation, rows, 2), options), options,
                 spheres, field, deadline, enough, enough_in_free_space=True)
    fk = robot.kinematics(q)
    angle = rotation_error(rotation, fk.links[tip_link][:, :3, :3]).norm(dim=1)
    return RefinedPose(q, (fk.tip - target).norm(dim=1), _final_contact(spheres, field, fk.links, options, q), angle)
