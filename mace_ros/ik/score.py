"""The paper's IK score and the target-conditioned view of the prior that MACE tunes."""

from __future__ import annotations

import torch
from torch import nn

from mace_ros.mace.tuner import Scores
from mace_ros.prior.model import AutoregressiveGMM
from mace_ros.world.collision import CollisionWorld
from mace_ros.world.robot import RobotModel


class TargetConditioned(nn.Module):
    """p(q | target) as an unconditional model: what MACE samples from and fine-tunes."""

    def __init__(self, prior: AutoregressiveGMM, target: torch.Tensor):
        super().__init__()
        self.prior = prior
        self.register_buffer("target", prior.check_targets(target)[0].clone())

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        return self.prior.sample(self.target, n, generator=generator)

    def log_prob(self, q: torch.Tensor) -> torch.Tensor:
        return self.prior.log_prob(q, self.target)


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
