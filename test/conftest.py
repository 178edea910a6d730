"""Shared fixtures: one robot model per session (loading the URDF is the slow part)."""

from __future__ import annotations

import pytest
import torch

from mace_ros.world.collision import CollisionWorld, DetachObject
from mace_ros.world.robot import RobotModel, RobotSpec

# One thread per test process: the node under test runs in a subprocess with its own threads, and
# two processes each spinning two OpenMP threads on two cores slow each other down by 10x.
torch.set_num_threads(1)

HOME = list(RobotSpec.from_yaml().ready)  # the SRDF's ready pose


def pytest_collection_modifyitems(config, items):
    """Every test is `node` or `unit` (setup.cfg's markers; `make test-node`, `make test-unit`).

    Node modules say so with `pytestmark`; a test marked neither is a node test if it uses a module's
    `server` fixture (a running ik_server, as `client` below does) and a unit test otherwise, so a new
    test lands on one side without anyone remembering to mark it.
    """
    for item in items:
        if item.get_closest_marker("node") or item.get_closest_marker("unit"):
            continue
        item.add_marker(pytest.mark.node if "server" in getattr(item, "fixturenames", ()) else pytest.mark.unit)


@pytest.fixture(scope="session")
def robot() -> RobotModel:
    return RobotModel.from_config()


@pytest.fixture()
def world(robot: RobotModel):
    w = CollisionWorld(robot)  # MoveIt's default padding, 0
    yield w
    w.close()


@pytest.fixture(scope="module")
def module_world(robot: RobotModel):
    w = CollisionWorld(robot)
    yield w
    w.close()


@pytest.fixture()
def emptied_world(module_world: CollisionWorld) -> CollisionWorld:
    """The module's world, emptied (nothing held, no obstacles): cheaper than a new one per test."""
    module_world.apply([DetachObject(i, HOME) for i in module_world.attached()])
    module_world.clear()
    return module_world


@pytest.fixture()
def client(server):
    """A node test's client (`server`: the module's (ServerProcess, IKClient)), on an empty scene; the node must outlive the test."""
    proc, client = server
    assert client.clear().success
    yield client
    assert proc.alive(), "the node died"


@pytest.fixture()
def home() -> torch.Tensor:
    return torch.tensor(HOME)


@pytest.fixture(scope="session")
def prior(robot):
    """The shipped prior: the pipeline's contracts are about its real use."""
    from mace_ros.prior.checkpoint import load_prior

    return load_prior(robot=robot.spec)

