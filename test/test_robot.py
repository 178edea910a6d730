import numpy as np
import pybullet as pb
import pytest
import torch

from mace_ros.errors import InvalidInputError
from mace_ros.world.robot import RobotModel, RobotSpec

OFFICIAL_LOWER = [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]
OFFICIAL_UPPER = [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]


def test_uses_official_limits_not_the_urdf_ones(robot):
    assert list(robot.spec.lower) == OFFICIAL_LOWER
    assert list(robot.spec.upper) == OFFICIAL_UPPER
    assert robot.spec.tip_link == "panda_hand" and robot.spec.base_link == "panda_link0"
    assert len(robot.spec.self_collision_pairs) == 20


def test_fk_matches_pybullet_link_state(robot):
    client = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(str(robot.spec.urdf_path), useFixedBase=True, physicsClientId=client)
        hand = next(j for j in range(pb.getNumJoints(body, physicsClientId=client))
                    if pb.getJointInfo(body, j, physicsClientId=client)[12] == b"panda_hand")
        q = robot.uniform(5, torch.Generator().manual_seed(0))
        fk = robot.tip_position(q).numpy()
        for config, expected in zip(q.numpy(), fk):
            for j, v in enumerate(config):
                pb.resetJointState(body, j, float(v), physicsClientId=client)
            state = pb.getLinkState(body, hand, computeForwardKinematics=True, physicsClientId=client)
            np.testing.assert_allclose(state[4], expected, atol=1e-5)
    finally:
        pb.disconnect(client)


def test_jacobian_matches_finite_differences(robot):
    q = robot.uniform(3, torch.Generator().manual_seed(1)).double()
    _, jac = robot.position_jacobian(q)
    eps = 1e-3
    for j in range(robot.dof):
        dq = torch.zeros_like(q)
        dq[:, j] = eps
        numeric = (robot.tip_position(q + dq) - robot.tip_position(q - dq)) / (2 * eps)
        torch.testing.assert_close(jac[:, :, j], numeric.float(), atol=2e-3, rtol=0)


def test_batched_fk_handles_many_configurations(robot):
    q = robot.uniform(4096)
    assert robot.tip_position(q).shape == (4096, 3)
    assert robot.within_limits(q).all()


@pytest.mark.parametrize("bad", [torch.zeros(3, 6), torch.zeros(2, 2, 7), torch.full((1, 7), float("nan"))])
def test_bad_configurations_raise_clear_errors(robot, bad):
    with pytest.raises(InvalidInputError):
        robot.tip_position(bad)


def test_unknown_tip_link_is_refused():
    with pytest.raises(InvalidInputError, match="unknown link name 'panda_nose'"):
        RobotModel(RobotSpec.from_yaml(tip_link="panda_nose"))


def test_one_turn_places_every_link_alike_within_the_limits():
    """Folding a UR5's multi-turn joints into one turn (random and boundary values, ±2π included) moves
    no link; a Panda, with no joint spanning a full turn, is left as it is."""
    ur5 = RobotModel.from_config("config/ur5.yaml")
    lower, upper = torch.tensor(ur5.spec.lower), torch.tensor(ur5.spec.upper)
    gen = torch.Generator().manual_seed(3)
    q = lower + (upper - lower) * torch.rand(256, ur5.dof, generator=gen, dtype=torch.float64)
    q = torch.cat([q, lower.unsqueeze(0).double(), upper.unsqueeze(0).double(), torch.zeros(1, ur5.dof, dtype=torch.float64)])
    folded = ur5.spec.one_turn(q)
    assert ur5.spec.multi_turn_joints() == (0, 1, 2, 3, 4, 5)  # the elbow's ±π is one full turn too
    assert (folded >= lower - 1e-9).all() and (folded <= upper + 1e-9).all()
    assert (folded >= -np.pi - 1e-9).all() and (folded < np.pi + 1e-9).all()
    assert not torch.equal(folded, q)
    before, after = ur5.kinematics(q), ur5.kinematics(folded)
    for link, pose in before.links.items():
        torch.testing.assert_close(after.links[link], pose, atol=1e-5, rtol=0)  # the chain runs in float32


def test_one_turn_leaves_an_arm_without_multi_turn_joints_unchanged(robot):
    q = torch.rand(32, robot.dof, dtype=torch.float64)
    assert robot.spec.multi_turn_joints() == ()
    assert torch.equal(robot.spec.one_turn(q), q)
