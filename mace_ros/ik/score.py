"""Scores MACE tunes with.

`IKScore` is the paper's (collision-free, exp(-distance in metres)): nearly flat at the centimetre
scale, so a posterior tuned on it learns "near and collision-free", which is what Table 1 measures.
`RefinedIKScore` scores what a request needs: each sample is refined as the solver refines it and
counts as a success only if it becomes a valid exact answer (converged, collision-free on the meshes).
Given a target rotation it scores full-pose answers: refined with `refine_pose`, converged in position
and orientation, and ranked by a distance that counts `rotation_scale` metres per radian.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import torch

from mace_ros.errors import InvalidInputError
from mace_ros.ik.refine import RefineOptions, refine, refine_pose
from mace_ros.mace.tuner import Scores
from mace_ros.world.collision import CollisionWorld
from mace_ros.world.exact import ExactChecker
from mace_ros.world.robot import RobotModel
from mace_ros.world.rotation import rotation_error


class IKScore:
    """S(q) = 0 if q collides (self or world) or leaves the limits, else exp(-||p_target - p_tip(q)||)."""

    def __init__(self, robot: RobotModel, world: CollisionWorld, target: torch.Tensor, avoid_collisions: bool = True):
        self.robot = robot
        self.world = world
        self.target = torch.as_tensor(target, dtype=robot.dtype, device=robot.device).reshape(3)
        self.avoid_collisions = avoid_collisions

    def upper_bound(self, q: torch.Tensor) -> torch.Tensor:
        """exp(-distance): the score if q turns out collision-free; costs FK only."""
        return torch.exp(-(self.robot.tip_position(q) - self.target).norm(dim=1))

    def __call__(self, q: torch.Tensor) -> Scores:
        error = (self.robot.tip_position(q) - self.target).norm(dim=1)
        valid = self.robot.within_limits(q) & ~self.world.collides(q, include_world=self.avoid_collisions)
        return Scores(torch.where(valid, torch.exp(-error), torch.zeros_like(error)), valid, error)


class RefinedIKScore:
    """S(q) in [0, 1]: above 1/2 exactly when q refines into a valid answer, higher when q starts closer.

    valid: 1/2 + 1/2 exp(-d/sigma); otherwise 1/2 exp(-d/sigma) exp(-depth/sigma), with d the raw
    sample's tip distance and depth the sphere model's penetration after refinement. The elite then
    holds the samples that become answers, and the posterior learns to start near them; a sample that
    fails still ranks by how close it came, so a batch with few successes has a useful elite too.
    With `rotation`, d adds `rotation_scale` x the raw sample's orientation error (rad), and a valid
    answer must also be within `orientation_tolerance`.
    """

    def __init__(
        self, robot: RobotModel, world: CollisionWorld, target: torch.Tensor, avoid_collisions: bool = True,
        refine_options: RefineOptions = RefineOptions(), sigma: float = 0.02, rotation: torch.Tensor | None = None,
        pause: Callable[[], object] | None = None, chunk: int = 16, checker: ExactChecker | None = None,
    ):
        """`pause` is called before refining each 4 x `chunk` samples and before each `chunk` exact
        checks, so a server's requests wait for little of a tuning iteration; `checker`, an exact checker of the
        tuning thread's own (`CollisionWorld.exact_checker`), keeps its checks off the solver's lock."""
        self.pause = pause
        self.chunk = chunk
        self.checker = checker
        self.robot = robot
        self.world = world
        self.scene = world.scene  # tune against one scene version, as a solve does
        self.target = torch.as_tensor(target, dtype=robot.dtype, device=robot.device).reshape(3)
        self.rotation = None if rotation is None else torch.as_tensor(rotation, dtype=robot.dtype, device=robot.device).reshape(3, 3)
        self.avoid_collisions = avoid_collisions
        self.refine_options = refine_options
        self.sigma = sigma

    def _yield(self) -> None:
        if self.pause is not None:
            self.pause()

    def _verify(self, q: torch.Tensor) -> torch.Tensor:
        """Exact checks in chunks, yielding between them."""
        verdicts = []
        for start in range(0, len(q), self.chunk):
            self._yield()
            verdicts.append(torch.from_numpy(self.world.verify(q[start : start + self.chunk], self.avoid_collisions, self.scene,
                                                               self.checker)))
        return torch.cat(verdicts).to(q.device)

    def __call__(self, q: torch.Tensor) -> Scores:
        parts = [self._score(q[start : start + 4 * self.chunk]) for start in range(0, len(q), 4 * self.chunk)]
        return Scores(*(torch.cat([getattr(p, name) for p in parts]) for name in ("score", "valid", "error")))

    def _score(self, q: torch.Tensor) -> Scores:
        """Refine `q` (a yield before it) and check the converged ones (a yield before each chunk)."""
        self._yield()
        spheres, field = (self.scene.spheres, self.scene.field) if self.avoid_collisions else (None, None)
        options = self.refine_options
        if self.rotation is None:
            raw_error = (self.robot.tip_position(q) - self.target).norm(dim=1)
            refined = refine(self.robot, q, self.target, options, spheres, field)
            valid = refined.error <= options.position_tolerance
        else:
            pose = self.robot.tip_pose(q)
            raw_error = (pose[:, :3, 3] - self.target).norm(dim=1) + options.rotation_scale * rotation_error(
                self.rotation, pose[:, :3, :3]).norm(dim=1)
            refined = refine_pose(self.robot, q, self.target, self.rotation, options, spheres, field)
            valid = (refined.error <= options.position_tolerance) & (refined.rotation_error <= options.orientation_tolerance)
        if valid.any():
            valid[valid.clone()] = self._verify(refined.q[valid])
        closeness = torch.exp(-raw_error / self.sigma)
        depth = refined.contact.sqrt()
        score = torch.where(valid, 0.5 + 0.5 * closeness, 0.5 * closeness * torch.exp(-depth / self.sigma))
        return Scores(score, valid, raw_error)


ScoreKind = Literal["refined", "paper"]
SCORES: dict[str, type] = {"refined": RefinedIKScore, "paper": IKScore}


def tuning_score(
    kind: ScoreKind, robot: RobotModel, world: CollisionWorld, target: torch.Tensor, rotation: torch.Tensor | None = None, **options
) -> IKScore | RefinedIKScore:
    """The score a tune uses: `refined` (exact answers, the node's default) or `paper` (Table 1's).

    With a target `rotation` (3, 3), `refined` scores exact full-pose answers; the paper's score is
    position-only and refuses one.
    """
    if kind not in SCORES:
        raise ValueError(f"unknown score {kind!r}; expected one of {sorted(SCORES)}")
    if rotation is None:
        return SCORES[kind](robot, world, target, **options)
    if kind != "refined":
        raise InvalidInputError(f"the {kind!r} score is position-only; a pose target needs the 'refined' score")
    return RefinedIKScore(robot, world, target, rotation=rotation, **options)
