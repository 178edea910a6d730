"""The prior seen for one target: p(q | target) as an unconditional model, what MACE samples from
and fine-tunes, and what a tuned posterior serves requests with."""

from __future__ import annotations

import torch
from torch import nn

from mace_ros.prior.model import AutoregressiveGMM


class TargetConditioned(nn.Module):
    """p(q | target) as an unconditional model: what MACE samples from and fine-tunes.

    `target` is the tip position (3,); a pose prior also needs the target `rotation` (3, 3), which a
    position prior ignores.
    """

    def __init__(self, prior: AutoregressiveGMM, target: torch.Tensor, rotation: torch.Tensor | None = None):
        super().__init__()
        self.prior = prior
        condition = prior.check_targets(prior.condition(target, rotation))[0]
        self.register_buffer("target", condition[:3].clone())
        self.register_buffer("condition", condition.clone())

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        return self.prior.sample(self.condition, n, generator=generator)

    def log_prob(self, q: torch.Tensor) -> torch.Tensor:
        return self.prior.log_prob(q, self.condition)
