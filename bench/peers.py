"""Peers that the IK service is measured against, on the same goals, budget and exact checks.

Both restart from uniform random seeds, the way MoveIt's /compute_ik retries KDL and the way TRAC-IK
runs its KDL thread; an answer counts only if it is within the official limits, within the position
tolerance and collision-free by the project's exact check (`CollisionWorld.verify`, the node's own).
- `PyBulletPeer`: PyBullet's `calculateInverseKinematics` (damped least squares with null space).
- `DLSPeer`: damped least squares / Levenberg–Marquardt position IK on the project's batched
  Jacobian, a batch of seeds at a time (the torch equivalent of KDL's and TRAC-IK's loop).

Full-pose peers (`mace-ros bench pose`), accepted at 1 mm and 0.01 rad (the orientation error is the
angle of R_goal Rᵀ) by the same exact collision check:
- `PosePyBulletPeer`: `calculateInverseKinematics` with `targetOrientation`, random restarts.
- `PoseDLSPeer`: random-restart 6-D DLS / LM on the geometric Jacobian, the residual being the
  position error and a scaled rotation error (log map), batched over seeds: the TRAC-IK approach.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb
import torch

from mace_ros.world.collision import CollisionWorld
from mace_ros.world.rotation import as_rotation_matrix, rotation_error

TOLERANCE = 1e-3  # metres: the node's position tolerance
ANGLE_TOLERANCE = 0.01  # radians: the orientation tolerance IKFlow reports at, the node's default
DISTINCT = 0.1  # radians (joint-space L2): closer answers count as one


def count_distinct(configs: list[np.ndarray]) -> int:
    """How many of `configs` are more than DISTINCT apart (greedy, in order): the benches' distinct answers."""
    kept: list[np.ndarray] = []
    for q in configs:
        if all(np.linalg.norm(q - k) > DISTINCT for k in kept):
            kept.append(q)
    return len(kept)


@dataclass
class PeerRun:
    """Distinct valid answers in the order found, with the time (s from the start) each was found."""

    solutions: list[np.ndarray] = field(default_factory=list)
    found_s: list[float] = field(default_factory=list)
    errors: list[float] = field(default_factory=list)
    elapsed_s: float = 0.0

    @property
    def first_s(self) -> float:
        return self.found_s[0] if self.found_s else float("nan")

    def add(self, q: np.ndarray, error: float, at: float) -> None:
        if all(np.linalg.norm(q - s) > DISTINCT for s in self.solutions):
            self.solutions.append(q)
            self.found_s.append(at)
            self.errors.append(error)


def _accept(world: CollisionWorld, q: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows of q (B, dof) that are answers — limits, tolerance, exact collision check — and their errors."""
    robot = world.robot
    error = (robot.tip_position(q) - target).norm(dim=1)
    keep = robot.within_limits(q) & (error <= TOLERANCE)
    if keep.any():
        keep[keep.clone()] = torch.from_numpy(np.asarray(world.verify(q[keep]), dtype=bool)).to(keep.device)
    return q[keep], error[keep]


class PyBulletPeer:
    """PyBullet's own IK restarted from random seeds, one seed at a time."""

    def __init__(self, world: CollisionWorld):
        self.world = world
        robot = world.robot
        self.client = pb.connect(pb.DIRECT)
        self.body = pb.loadURDF(str(robot.spec.urdf_path), useFixedBase=True, physicsClientId=self.client)
        info = [pb.getJointInfo(self.body, j, physicsClientId=self.client) for j in range(pb.getNumJoints(self.body, physicsClientId=self.client))]
        names = {i[1].decode(): i[0] for i in info}
        links = {i[12].decode(): i[0] for i in info}
        self.joints = [names[n] for n in robot.spec.joint_names]
        self.tip = links[robot.spec.tip_link]
        movable = [i[0] for i in info if i[2] != pb.JOINT_FIXED]
        self.arm_columns = [movable.index(j) for j in self.joints]
        self.extra = len(movable) - len(self.joints)  # the fingers: held open
        self.lower = list(robot.spec.lower) + [0.0] * self.extra
        self.upper = list(robot.spec.upper) + [0.04] * self.extra
        self.ranges = [u - lo for lo, u in zip(self.lower, self.upper)]

    def solve(self, target: torch.Tensor, budget_s: float, rng: np.random.Generator, first_only: bool = False) -> PeerRun:
        robot, run = self.world.robot, PeerRun()
        start = time.perf_counter()
        while time.perf_counter() - start < budget_s and not (first_only and run.solutions):
            seed = rng.uniform(robot.spec.lower, robot.spec.upper)
            pb.resetJointStatesMultiDof(self.body, self.joints, [[float(v)] for v in seed], physicsClientId=self.client)
            sol = pb.calculateInverseKinematics(
                self.body, self.tip, target.tolist(), lowerLimits=self.lower, upperLimits=self.upper,
                jointRanges=self.ranges, restPoses=list(seed) + [0.04] * self.extra, maxNumIterations=100,
                residualThreshold=1e-5, physicsClientId=self.client,
            )
            q, error = _accept(self.world, torch.tensor([[sol[c] for c in self.arm_columns]], dtype=robot.dtype), target)
            if len(q):
                run.add(q[0].numpy().astype(np.float64), error[0].item(), time.perf_counter() - start)
        run.elapsed_s = time.perf_counter() - start
        return run

    def close(self) -> None:
        if pb.isConnected(self.client):
            pb.disconnect(self.client)


class DLSPeer:
    """Random-restart damped least squares (Levenberg–Marquardt damping), batched over seeds."""

    def __init__(self, world: CollisionWorld, batch: int = 64, iterations: int = 30, damping: float = 0.02,
                 max_step: float = 0.5, converge_tol: float = 1e-4, enough: float = 0.5, verify_chunk: int = 8):
        """Defaults measured on the Panda: a DLS step costs the same for 16 or 64 seeds (torch
        overhead), half the seeds converge within ~9 steps and 90 % of those that converge within 16,
        so a batch stops once `enough` of it has converged (fresh seeds beat stragglers); verifying
        in chunks gives the first answer as soon as one chunk holds it."""
        self.world = world
        self.batch, self.iterations, self.damping = batch, iterations, damping
        self.max_step, self.converge_tol, self.enough, self.verify_chunk = max_step, converge_tol, enough, verify_chunk

    def _descend(self, q: torch.Tensor, target: torch.Tensor, deadline: float) -> torch.Tensor:
        """DLS steps on the whole batch, clamped to the limits, until enough converged, the cap or the deadline."""
        robot = self.world.robot
        eye = torch.eye(3, dtype=q.dtype) * self.damping**2
        for _ in range(self.iterations):
            tip, jac = robot.position_jacobian(q)
            error = target - tip
            if (error.norm(dim=1) < self.converge_tol).float().mean() >= self.enough or time.perf_counter() > deadline:
                break
            jjt = jac @ jac.transpose(1, 2) + eye
            step = (jac.transpose(1, 2) @ torch.linalg.solve(jjt, error.unsqueeze(2))).squeeze(2)
            scale = (self.max_step / step.norm(dim=1, keepdim=True).clamp_min(1e-12)).clamp(max=1.0)
            q = robot.clamp(q + step * scale)
        return q

    def solve(self, target: torch.Tensor, budget_s: float, generator: torch.Generator, first_only: bool = False) -> PeerRun:
        robot, run = self.world.robot, PeerRun()
        target = robot.as_point(target)
        start = time.perf_counter()
        deadline = start + budget_s
        while time.perf_counter() < deadline and not (first_only and run.solutions):
            q = self._descend(robot.uniform(self.batch, generator), target, deadline)
            converged = q[(robot.tip_position(q) - target).norm(dim=1) <= TOLERANCE]
            for chunk in converged.split(self.verify_chunk):
                if time.perf_counter() > deadline or (first_only and run.solutions):
                    break  # an answer verified after the budget is not an answer within it
                good, errors = _accept(self.world, chunk, target)
                now = time.perf_counter() - start
                for config, error in zip(good.numpy().astype(np.float64), errors.tolist()):
                    run.add(config, error, now)
        run.elapsed_s = time.perf_counter() - start
        return run


def _accept_pose(world: CollisionWorld, q: torch.Tensor, target: torch.Tensor, rotation: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows of q (B, dof) that are full-pose answers — limits, 1 mm, 0.01 rad, exact collision check —
    and their position errors."""
    robot = world.robot
    pose = robot.tip_pose(q)
    error = (pose[:, :3, 3] - target).norm(dim=1)
    angle = rotation_error(rotation, pose[:, :3, :3]).norm(dim=1)
    keep = robot.within_limits(q) & (error <= TOLERANCE) & (angle <= ANGLE_TOLERANCE)
    if keep.any():
        keep[keep.clone()] = torch.from_numpy(np.asarray(world.verify(q[keep]), dtype=bool)).to(keep.device)
    return q[keep], error[keep]


class PosePyBulletPeer(PyBulletPeer):
    """PyBullet's IK with an orientation target, restarted from random seeds, one seed at a time.

    Measured on free-space full-pose goals (12 goals, 0.1 s): the null-space variant (limits, ranges,
    rest poses) solved 6 against 11 without it, so the seed is the start (`resetJointStates`) and the
    limits are enforced by the acceptance check; 100 iterations found 3 distinct answers per goal
    (median), 300–1000 about 6, 30 almost none."""

    def __init__(self, world: CollisionWorld, iterations: int = 1000, null_space: bool = False):
        super().__init__(world)
        self.iterations, self.null_space = iterations, null_space

    def solve_pose(self, target: torch.Tensor, orientation, budget_s: float, rng: np.random.Generator,
                   first_only: bool = False) -> PeerRun:
        robot, run = self.world.robot, PeerRun()
        quat = np.asarray(orientation, dtype=float)
        quat = (quat / np.linalg.norm(quat)).tolist()
        rotation = as_rotation_matrix(quat, dtype=robot.dtype)
        position = target.tolist()
        start = time.perf_counter()
        while time.perf_counter() - start < budget_s and not (first_only and run.solutions):
            seed = rng.uniform(robot.spec.lower, robot.spec.upper)
            pb.resetJointStatesMultiDof(self.body, self.joints, [[float(v)] for v in seed], physicsClientId=self.client)
            extra = dict(lowerLimits=self.lower, upperLimits=self.upper, jointRanges=self.ranges,
                         restPoses=list(seed) + [0.04] * self.extra) if self.null_space else {}
            sol = pb.calculateInverseKinematics(
                self.body, self.tip, position, targetOrientation=quat, maxNumIterations=self.iterations,
                residualThreshold=1e-6, physicsClientId=self.client, **extra,
            )
            q, error = _accept_pose(self.world, torch.tensor([[sol[c] for c in self.arm_columns]], dtype=robot.dtype), target, rotation)
            if len(q):
                run.add(q[0].numpy().astype(np.float64), error[0].item(), time.perf_counter() - start)
        run.elapsed_s = time.perf_counter() - start
        return run


class PoseDLSPeer(DLSPeer):
    """Random-restart 6-D damped least squares, batched over seeds: residual (position error,
    `rotation_scale` x rotation error), Jacobian (positional rows, `rotation_scale` x joint axes)."""

    def __init__(self, world: CollisionWorld, batch: int = 64, iterations: int = 30, damping: float = 0.02,
                 max_step: float = 0.5, rotation_scale: float = 1.0, enough: float = 0.05, verify_chunk: int = 8):
        """Defaults measured on free-space full-pose goals (12 goals, 0.1 s): stopping a batch once 5 %
        of it has converged halves the time to the first answer (41 → 12 ms median) against waiting
        for half; 64 seeds find more distinct answers than 16 or 32 at the same first-answer time;
        rotation_scale 0.2–1.0 made little difference."""
        super().__init__(world, batch=batch, iterations=iterations, damping=damping, max_step=max_step,
                         enough=enough, verify_chunk=verify_chunk)
        self.rotation_scale = rotation_scale

    def _errors(self, q: torch.Tensor, target: torch.Tensor, rotation: torch.Tensor):
        fk = self.world.robot.kinematics(q)
        angular_error = rotation_error(rotation, fk.links[self.world.robot.spec.tip_link][:, :3, :3])
        return target - fk.tip, angular_error, fk.jacobian, fk.joint_axes

    def _descend_pose(self, q: torch.Tensor, target: torch.Tensor, rotation: torch.Tensor, deadline: float) -> torch.Tensor:
        robot, s = self.world.robot, self.rotation_scale
        eye = torch.eye(6, dtype=q.dtype) * self.damping**2
        for _ in range(self.iterations):
            position_error, angular_error, jac, axes = self._errors(q, target, rotation)
            done = (position_error.norm(dim=1) < 0.25 * TOLERANCE) & (angular_error.norm(dim=1) < 0.25 * ANGLE_TOLERANCE)
            if done.float().mean() >= self.enough or time.perf_counter() > deadline:
                break
            residual = torch.cat([position_error, s * angular_error], dim=1)
            full = torch.cat([jac, s * axes.transpose(1, 2)], dim=1)  # (B, 6, dof)
            jjt = full @ full.transpose(1, 2) + eye
            step = (full.transpose(1, 2) @ torch.linalg.solve(jjt, residual.unsqueeze(2))).squeeze(2)
            scale = (self.max_step / step.norm(dim=1, keepdim=True).clamp_min(1e-12)).clamp(max=1.0)
            q = robot.clamp(q + step * scale)
        return q

    def solve_pose(self, target: torch.Tensor, orientation, budget_s: float, generator: torch.Generator,
                   first_only: bool = False) -> PeerRun:
        robot, run = self.world.robot, PeerRun()
        target = robot.as_point(target)
        rotation = as_rotation_matrix(np.asarray(orientation, dtype=float), dtype=robot.dtype)
        start = time.perf_counter()
        deadline = start + budget_s
        while time.perf_counter() < deadline and not (first_only and run.solutions):
            q = self._descend_pose(robot.uniform(self.batch, generator), target, rotation, deadline)
            position_error, angular_error, _, _ = self._errors(q, target, rotation)
            converged = q[(position_error.norm(dim=1) <= TOLERANCE) & (angular_error.norm(dim=1) <= ANGLE_TOLERANCE)]
            for chunk in converged.split(self.verify_chunk):
                if time.perf_counter() > deadline or (first_only and run.solutions):
                    break  # an answer verified after the budget is not an answer within it
                good, errors = _accept_pose(self.world, chunk, target, rotation)
                now = time.perf_counter() - start
                for config, error in zip(good.numpy().astype(np.float64), errors.tolist()):
                    run.add(config, error, now)
        run.elapsed_s = time.perf_counter() - start
        return run
