"""The IK solve pipeline: candidates → screen → obstacle-aware refine → exact check → distinct, ranked answers.

Candidates come from a model (the prior, or a posterior MACE tuned for this target and scene). The
cheap stages run on tensors over the whole batch (FK screen, refinement against the sphere model);
only the best refined candidates pay for the exact check on the robot's meshes, which decides. The
loop draws new batches until it has enough distinct verified solutions or the budget is spent, and
returns what it has then.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from enum import Enum

import torch

from mace_ros.errors import InvalidInputError
from mace_ros.ik.refine import RefineOptions, refine
from mace_ros.ik.score import TargetConditioned
from mace_ros.prior.model import AutoregressiveGMM
from mace_ros.world.collision import CollisionWorld


class Status(str, Enum):
    SUCCESS = "success"
    UNREACHABLE = "unreachable"
    TARGET_IN_OBSTACLE = "target_in_obstacle"
    NO_COLLISION_FREE = "no_collision_free"
    NOT_CONVERGED = "not_converged"


@dataclass(frozen=True)
class SolveOptions:
    batch_size: int = 256  # candidates drawn per round
    refine_top_k: int = 64  # closest candidates refined per round
    position_tolerance: float = 1e-3  # metres
    refine: RefineOptions = RefineOptions()
    distinct_threshold: float = 0.1  # rad, joint-space L2 distance between returned solutions
    avoid_collisions: bool = True
    fallback_fraction: float = 0.25  # share of each batch drawn from the fallback model (the prior), if given
    raw_check: int = 0  # first-round samples of the model checked as drawn (its raw collision-free rate)

    def validate(self) -> None:
        if self.batch_size < 1 or self.refine_top_k < 1 or self.refine.iterations < 0:
            raise InvalidInputError("batch_size and refine_top_k must be positive")
        if not 0 <= self.fallback_fraction < 1:
            raise InvalidInputError("fallback_fraction must be in [0, 1)")
        if not self.position_tolerance > 0 or not self.distinct_threshold >= 0:
            raise InvalidInputError("position_tolerance must be positive and distinct_threshold non-negative")

    def refine_options(self) -> RefineOptions:
        return replace(self.refine, position_tolerance=self.position_tolerance)


@dataclass
class SolveResult:
    status: Status
    message: str
    solutions: torch.Tensor  # (k, dof), ranked
    errors: torch.Tensor  # (k,) metres
    elapsed_s: float = 0.0
    time_to_first_s: float = math.nan
    stats: dict[str, int] = field(default_factory=dict)
    scene_version: int = -1  # the scene every solution was verified in

    @property
    def ok(self) -> bool:
        return self.status is Status.SUCCESS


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

    The whole solve reads one published scene: edits made meanwhile apply to later requests, and
    the result names the version its answers were verified in. With a tuned posterior as `model`,
    pass the prior as `fallback`: a share of prior samples keeps the rest of the solution set in play.
    """
    start = time.perf_counter()
    options.validate()
    robot = world.robot
    scene = world.scene
    target = robot.as_point(target)
    if n_solutions < 1:
        raise InvalidInputError(f"n_solutions must be positive, got {n_solutions}")
    if not budget_s > 0 or not math.isfinite(budget_s):
        raise InvalidInputError(f"budget must be a positive number of seconds, got {budget_s}")
    seed = robot.as_batch(seed_q)[0] if seed_q is not None else None
    deadline = start + budget_s
    empty = torch.empty(0, robot.dof, device=robot.device)
    stats = {"rounds": 0, "sampled": 0, "converged": 0, "clear": 0, "checked": 0, "verified": 0,
             "raw_checked": 0, "raw_collision_free": 0}

    def result(status: Status, message: str, found: list[torch.Tensor] = (), errors: list[float] = (), first: float = math.nan):
        q = torch.stack(list(found)) if found else empty
        return SolveResult(status, message, q, torch.tensor(list(errors)), time.perf_counter() - start, first, stats, scene.version)

    spec = robot.spec
    reach = (target - torch.tensor(spec.reach_center, dtype=robot.dtype, device=robot.device)).norm().item()
    if reach > spec.reach_radius:
        return result(Status.UNREACHABLE, f"target is {reach:.3f} m from the shoulder; the arm reaches {spec.reach_radius:.3f} m")
    avoid = options.avoid_collisions
    if avoid:
        inside = scene.obstacle_containing(tuple(target.tolist()))
        if inside is not None:
            return result(Status.TARGET_IN_OBSTACLE, f"target lies inside obstacle {inside!r}")

    sampler = _as_model(model, target)
    backup = _as_model(fallback, target) if fallback is not None else None
    # One answer wanted: half batches, so the first round (and the first answer) comes sooner.
    batch_size, top_k = (options.batch_size, options.refine_top_k) if n_solutions > 1 else (
        max(1, options.batch_size // 2), max(1, options.refine_top_k // 2))
    n_backup = round(batch_size * options.fallback_fraction) if backup is not None else 0
    refine_options = options.refine_options()
    spheres, field = (world.spheres, scene.field) if avoid else (None, None)
    found: list[torch.Tensor] = []
    found_errors: list[float] = []
    time_to_first = math.nan
    while len(found) < n_solutions and time.perf_counter() < deadline:
        stats["rounds"] += 1
        candidates = sampler.sample(batch_size - n_backup, generator=generator)
        if n_backup:
            candidates = torch.cat([candidates, backup.sample(n_backup, generator=generator)])
        if stats["rounds"] == 1 and options.raw_check:
            # How good is the model itself? Check some of its draws before any refinement.
            raw = candidates[: options.raw_check]
            stats["raw_checked"] = len(raw)
            stats["raw_collision_free"] = int(world.verify(raw, include_world=avoid, scene=scene).sum())
        stats["sampled"] += len(candidates)
        error = (robot.tip_position(candidates) - target).norm(dim=1)
        closest = torch.topk(error, min(top_k, len(error)), largest=False).indices
        wanted = max(4, 2 * (n_solutions - len(found)))
        refined = refine(robot, candidates[closest], target, refine_options, spheres, field, deadline, enough=wanted)
        converged = refined.error <= options.position_tolerance
        stats["converged"] += int(converged.sum())
        q_ok, error_ok, contact = refined.q[converged], refined.error[converged], refined.contact[converged]
        stats["clear"] += int((contact == 0).sum())
        if len(q_ok) == 0:
            continue
        rank = (q_ok - seed).norm(dim=1) if seed is not None else error_ok
        # Candidates the sphere model sees clear go first: they are the likeliest to pass.
        order = torch.argsort(rank + (contact > 0).to(rank.dtype) * 1e3)
        # Check lazily, best-ranked first, in chunks: a request for a few answers pays for a few checks.
        position = 0
        while position < len(order) and len(found) < n_solutions and time.perf_counter() < deadline:
            chunk = order[position : position + wanted]
            position += len(chunk)
            stats["checked"] += len(chunk)
            valid = world.verify(q_ok[chunk], include_world=avoid, scene=scene)
            for i in chunk[torch.from_numpy(valid)].tolist():
                q = q_ok[i]
                if found and torch.stack(found).sub(q).norm(dim=1).min() <= options.distinct_threshold:
                    continue
                stats["verified"] += 1
                found.append(q)
                found_errors.append(float(error_ok[i]))
                if len(found) == 1:
                    time_to_first = time.perf_counter() - start
                if len(found) >= n_solutions:
                    break
    if found:
        order = torch.argsort(torch.stack(found).sub(seed).norm(dim=1) if seed is not None else torch.tensor(found_errors))
        return result(
            Status.SUCCESS,
            f"{len(found)} of {n_solutions} solutions in {time.perf_counter() - start:.3f} s (scene {scene.version})",
            [found[i] for i in order],
            [found_errors[i] for i in order],
            time_to_first,
        )
    if stats["converged"] == 0:
        return result(Status.NOT_CONVERGED, f"no candidate converged to {options.position_tolerance * 1000:.1f} mm in {budget_s:.3f} s ({stats['sampled']} sampled)")
    return result(
        Status.NO_COLLISION_FREE,
        f"all {stats['checked']} checked of {stats['converged']} converged candidates collide on the robot's meshes "
        f"({stats['sampled']} sampled in {budget_s:.3f} s, scene {scene.version})",
    )
