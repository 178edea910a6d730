"""Peers that the IK service is measured against, on the same goals, budget and exact checks.

Both restart from uniform random seeds, the way MoveIt's /compute_ik retries KDL and the way TRAC-IK
runs its KDL thread; an answer counts only if it is within the official limits, within the position
tolerance and collision-free by the project's exact check (`CollisionWorld.verify`, the node's own).
- `PyBulletPeer`: PyBullet's `calculateInverseKinematics` (damped least squares with null space).
- `DLSPeer`: damped least squares / Levenberg–Marquardt position IK on the project's batched
  Jacobian, a batch of seeds at a time (the torch equivalent of KDL's and TRAC-IK's loop).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb
import torch

from mace_ros.world.collision import CollisionWorld

TOLERANCE = 1e-3  # metres: the node's position tolerance
DISTINCT = 0.1  # radians (joint-space L2): closer answers count as one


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
