"""Shared fixtures: one robot model per session (loading the URDF is the slow part)."""

from __future__ import annotations

import pytest
import torch

from mace_ros.world.collision import CollisionWorld
from mace_ros.world.robot import RobotModel

# One thread per test process: the node under test runs in a subprocess with its own threads, and
# two processes each spinning two OpenMP threads on two cores slow each other down by 10x.
torch.set_num_threads(1)

HOME = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]


@pytest.fixture(scope="session")
def robot() -> RobotModel:
    return RobotModel.from_config()


@pytest.fixture()
def world(robot: RobotModel):
    w = CollisionWorld(robot)  # MoveIt's default padding, 0
    yield w
    w.close()


@pytest.fixture()
def home() -> torch.Tensor:
    return torch.tensor(HOME)


@pytest.fixture(scope="session")
def prior(robot):
    """The shipped prior: the pipeline's contracts are about its real use."""
    from mace_ros.prior.checkpoint import load_prior

    return load_prior(robot=robot.spec)

