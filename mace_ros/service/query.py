"""One IK request as a typed value: made and validated once, where it enters (the ROS edge or a library
caller), and trusted from there on: the service and the solver assert, they do not re-check."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from mace_ros.errors import InvalidInputError
from mace_ros.ik.budget import REPLY_RESERVE_S, TimeBudget
from mace_ros.world.robot import RobotModel


class InvalidQueryError(InvalidInputError):
    """A request that cannot be served; `part` names what is wrong with it ("target", "rotation",
    "tolerance", "seed", "num_solutions", "timeout" or "rows"), so that an edge can answer with its own code."""

    def __init__(self, part: str, message: str):
        super().__init__(message)
        self.part = part


@dataclass(frozen=True)
class IKQuery:
    target: torch.Tensor  # (3,) base frame, finite
    budget: TimeBudget
    n_solutions: int = 1
    rotation: torch.Tensor | None = None  # (3, 3) target orientation: a full-pose request; None: position only
    seed_q: torch.Tensor | None = None  # (dof,) within the description's joint order
    avoid_collisions: bool = True
    use_tuned: bool = True
    raw_check: int = 0  # unscreened first draws followed through refinement (sample_ik reports the model's own rate)
    position_tolerance: float | None = None  # m; None: the server's
    orientation_tolerance: float | None = None  # rad; None: the server's
    rows: int | None = None  # candidate rows refined at once (draws: twice that); None: the solver's rule


def make_query(
    robot: RobotModel,
    target: torch.Tensor,
    n_solutions: int,
    timeout_s: float,
    *,
    max_solutions: int,
    received: float | None = None,
    reply_reserve_s: float = REPLY_RESERVE_S,
    rotation: torch.Tensor | None = None,
    seed_q: torch.Tensor | None = None,
    avoid_collisions: bool = True,
    use_tuned: bool = True,
    raw_check: int = 0,
    position_tolerance: float | None = None,
    orientation_tolerance: float | None = None,
    rows: int | None = None,
) -> IKQuery:
    """The typed request, or InvalidQueryError saying which part is wrong and how.

    `timeout_s` > 0 (the caller puts its default in for a zero timeout); the budget counts from
    `received` (`time.monotonic()`, default now) and keeps `reply_reserve_s` (at most a fifth of the
    timeout) for the answer's trip back.
    """
    try:
        target = robot.as_point(target)
    except InvalidInputError as error:
        raise InvalidQueryError("target", str(error)) from None
    if not 1 <= n_solutions <= max_solutions:
        raise InvalidQueryError("num_solutions", f"num_solutions must be in [1, {max_solutions}] (max_solutions), got {n_solutions}")
    if not math.isfinite(timeout_s) or timeout_s <= 0:
        raise InvalidQueryError("timeout", f"timeout must be a positive number of seconds, got {timeout_s}")
    if seed_q is not None:
        seed_q = robot.as_batch(seed_q)[0]
        if seed_q.shape != (robot.dof,) or not torch.isfinite(seed_q).all():
            raise InvalidQueryError("seed", f"seed must be {robot.dof} finite joint positions, got {seed_q.tolist()}")
    if rotation is not None and (rotation.shape != (3, 3) or not torch.isfinite(rotation).all()):
        raise InvalidQueryError("rotation", f"rotation must be a finite 3x3 matrix, got shape {tuple(rotation.shape)}")
    for name, value in (("position_tolerance", position_tolerance), ("orientation_tolerance", orientation_tolerance)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise InvalidQueryError("tolerance", f"{name} must be a positive number, got {value}")
    if rows is not None and rows < 1:
        raise InvalidQueryError("rows", f"rows must be positive, got {rows}")
    budget = TimeBudget.starting(timeout_s, received, reply_reserve_s)
    return IKQuery(target, budget, n_solutions, rotation, seed_q, avoid_collisions, use_tuned, raw_check,
                   position_tolerance, orientation_tolerance, rows)
