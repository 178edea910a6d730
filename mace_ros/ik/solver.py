"""The IK solve pipeline: candidates → screen → refine → check → verify → distinct, ranked answers.

Candidates come from a model (the prior, or a posterior MACE tuned for this target and scene). The
cheap stages run on tensors over the whole batch; only the final answers pay for the two collision
checkers. The loop draws new batches until it has enough distinct verified solutions or the budget
is spent, and returns what it has then.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from enum import Enum

import torch

from mace_ros.errors import InvalidInputError
from mace_ros.ik.score import TargetConditioned
from mace_ros.prior.model import AutoregressiveGMM
from mace_ros.world.collision import CollisionWorld
from mace_ros.world.robot import RobotModel


class Status(str, Enum):
    SUCCESS = "success"
    UNREACHABLE = "unreachable"
    TARGET_IN_OBSTACLE = "target_in_obstacle"
    NO_COLLISION_FREE = "no_collision_free"
    NOT_CONVERGED = "not_converged"
    NOT_VERIFIED = "not_verified"


@dataclass(frozen=True)
class SolveOptions:
    batch_size: int = 256  # candidates drawn per round
    refine_top_k: int = 64  # closest candidates refined per round
    position_tolerance: float = 1e-3  # metres
    refine_iterations: int = 12
    damping: float = 0.02  # damped least squares lambda
    max_step: float = 0.5  # rad, per refinement step
    distinct_threshold: float = 0.1  # rad, joint-space L2 distance between returned solutions
    avoid_collisions: bool = True
    fallback_fraction: float = 0.25  # share of each batch drawn from the fallback model (the prior), if given
    raw_check: int = 0  # first-round samples of the model checked as drawn (its raw collision-free rate)

    def validate(self) -> None:
        if self.batch_size < 1 or self.refine_top_k < 1 or self.refine_iterations < 0:
            raise InvalidInputError("batch_size and refine_top_k must be positive")
        if not 0 <= self.fallback_fraction < 1:
            raise InvalidInputError("fallback_fraction must be in [0, 1)")
        if not self.position_tolerance > 0 or not self.distinct_threshold >= 0:
            raise InvalidInputError("position_tolerance must be positive and distinct_threshold non-negative")


@dataclass
class SolveResult:
    status: Status
    message: str
    solutions: torch.Tensor  # (k, dof), ranked
    errors: torch.Tensor  # (k,) metres
    elapsed_s: float = 0.0
    time_to_first_s: float = math.nan
    stats: dict[str, int] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status is Status.SUCCESS


def refine(
    robot: RobotModel, q: torch.Tensor, target: torch.Tensor, options: SolveOptions, deadline: float = math.inf
) -> tuple[torch.Tensor, torch.Tensor]:
    """Damped least squares on the positional Jacobian, projected into the joint limits, in batch."""
    eye = torch.eye(3, dtype=q.dtype, device=q.device)
    for _ in range(options.refine_iterations):
        tip, jac = robot.position_jacobian(q)
        residual = target - tip
        error = residual.norm(dim=1)
        active = error > options.position_tolerance * 0.5
        if not active.any() or time.perf_counter() > deadline:
            break
        jjt = jac @ jac.transpose(1, 2) + options.damping**2 * eye
        step = (jac.transpose(1, 2) @ torch.linalg.solve(jjt, residual.unsqueeze(-1))).squeeze(-1)
        scale = (options.max_step / step.norm(dim=1).clamp(min=1e-12)).clamp(max=1.0)
        q = torch.where(active.unsqueeze(1), robot.clamp(q + step * scale.unsqueeze(1)), q)
    return q, (robot.tip_position(q) - target).norm(dim=1)


def _as_model(model: AutoregressiveGMM | TargetConditioned, target: torch.Tensor) -> TargetConditioned:
    return TargetConditioned(model, target) if isinstance(model, AutoregressiveGMM) else model


def solve(
    target: torch.Tensor,
    world: CollisionWorld,
    model: AutoregressiveGMM | TargetConditioned,
    n_solutions: int = 1,
    budget_s: float = 0.1,
    seed_q: torch.Tensor | None = None,
    options: SolveOptions = SolveOptions(),
    generator: torch.Generator | None = None,
    fallback: AutoregressiveGMM | TargetConditioned | None = None,
) -> SolveResult:
    """Up to `n_solutions` distinct, verified IK solutions for a tip position, within `budget_s` seconds.

    With a tuned posterior as `model`, pass the prior as `fallback`: a posterior tuned on scores
    that reward *near* the target can drift from configurations that reach it *exactly* without
    collision, and a share of prior samples keeps those in play.
    """
    start = time.perf_counter()
    options.validate()
    robot = world.robot
    target = robot.as_point(target)
    if n_solutions < 1:
        raise InvalidInputError(f"n_solutions must be positive, got {n_solutions}")
    if not budget_s > 0 or not math.isfinite(budget_s):
        raise InvalidInputError(f"budget must be a positive number of seconds, got {budget_s}")
    seed = robot.as_batch(seed_q)[0] if seed_q is not None else None
    deadline = start + budget_s
    empty = torch.empty(0, robot.dof, device=robot.device)
    stats = {"rounds": 0, "sampled": 0, "converged": 0, "checked": 0, "collision_free": 0, "verified": 0,
             "raw_checked": 0, "raw_collision_free": 0}

    def result(status: Status, message: str, found: list[torch.Tensor] = (), errors: list[float] = (), first: float = math.nan):
        q = torch.stack(list(found)) if found else empty
        return SolveResult(status, message, q, torch.tensor(list(errors)), time.perf_counter() - start, first, stats)

    spec = robot.spec
    reach = (target - torch.tensor(spec.reach_center, dtype=robot.dtype, device=robot.device)).norm().item()
    if reach > spec.reach_radius:
        return result(Status.UNREACHABLE, f"target is {reach:.3f} m from the shoulder; the arm reaches {spec.reach_radius:.3f} m")
    if options.avoid_collisions:
        inside = world.obstacle_at(tuple(target.tolist()))
        if inside is not None:
            return result(Status.TARGET_IN_OBSTACLE, f"target lies inside obstacle {inside!r}")

    sampler = _as_model(model, target)
    backup = _as_model(fallback, target) if fallback is not None else None
    n_backup = round(options.batch_size * options.fallback_fraction) if backup is not None else 0
    found: list[torch.Tensor] = []
    found_errors: list[float] = []
    time_to_first = math.nan
    while len(found) < n_solutions and time.perf_counter() < deadline:
        stats["rounds"] += 1
        candidates = sampler.sample(options.batch_size - n_backup, generator=generator)
        if n_backup:
            candidates = torch.cat([candidates, backup.sample(n_backup, generator=generator)])
        if stats["rounds"] == 1 and options.raw_check:
            # How good is the model itself? Check some of its draws before any refinement.
            raw = candidates[: options.raw_check]
            stats["raw_checked"] = len(raw)
            stats["raw_collision_free"] = int((~world.collides(raw, include_world=options.avoid_collisions)).sum())
        stats["sampled"] += len(candidates)
        error = (robot.tip_position(candidates) - target).norm(dim=1)
        closest = torch.topk(error, min(options.refine_top_k, len(error)), largest=False).indices
        refined, refined_error = refine(robot, candidates[closest], target, options, deadline)
        converged = refined_error <= options.position_tolerance
        stats["converged"] += int(converged.sum())
        refined, refined_error = refined[converged], refined_error[converged]
        if len(refined) == 0:
            continue
        rank = (refined - seed).norm(dim=1) if seed is not None else refined_error
        order = torch.argsort(rank)
        # Check collisions lazily, best-ranked first, in chunks: a request for a few answers
        # pays for a few checks, not for the whole batch.
        position = 0
        while position < len(order) and len(found) < n_solutions and time.perf_counter() < deadline:
            chunk = order[position : position + max(8, 2 * (n_solutions - len(found)))]
            position += len(chunk)
            free = ~world.collides(refined[chunk], include_world=options.avoid_collisions)
            stats["checked"] += len(chunk)
            stats["collision_free"] += int(free.sum())
            for i in chunk[free].tolist():
                if len(found) >= n_solutions or time.perf_counter() > deadline:
                    break
                q = refined[i]
                if found and torch.stack(found).sub(q).norm(dim=1).min() <= options.distinct_threshold:
                    continue
                if not world.verify(q.unsqueeze(0), include_world=options.avoid_collisions)[0]:
                    continue
                stats["verified"] += 1
                found.append(q)
                found_errors.append(float(refined_error[i]))
                if len(found) == 1:
                    time_to_first = time.perf_counter() - start
    if found:
        order = torch.argsort(torch.stack(found).sub(seed).norm(dim=1) if seed is not None else torch.tensor(found_errors))
        return result(
            Status.SUCCESS,
            f"{len(found)} of {n_solutions} solutions in {time.perf_counter() - start:.3f} s",
            [found[i] for i in order],
            [found_errors[i] for i in order],
            time_to_first,
        )
    if stats["converged"] == 0:
        return result(Status.NOT_CONVERGED, f"no candidate converged to {options.position_tolerance * 1000:.1f} mm in {budget_s:.3f} s ({stats['sampled']} sampled)")
    if stats["collision_free"] == 0:
        return result(Status.NO_COLLISION_FREE, f"all {stats['converged']} converged candidates collide ({stats['sampled']} sampled in {budget_s:.3f} s)")
    return result(Status.NOT_VERIFIED, f"{stats['collision_free']} candidates passed PyBullet but none the exact FCL check within {budget_s:.3f} s")
