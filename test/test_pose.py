"""Full-pose IK: refinement on the 6-D task, the pose score, and the solver's full-pose path."""

import pytest
import torch

from mace_ros.ik.refine import RefineOptions, contact_cost, refine, refine_pose
from mace_ros.ik.score import RefinedIKScore, TargetConditioned, tuning_score
from mace_ros.prior.model import AutoregressiveGMM, PriorConfig
from mace_ros.world.rotation import rotation_error
from mace_ros.world.shapes import box


def _pose_errors(robot, q: torch.Tensor, position: torch.Tensor, rotation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Position (m) and orientation (rad) errors, from the link poses (not the refinement's own numbers)."""
    hand = robot.link_poses(q)["panda_hand"]
    return (hand[:, :3, 3] - position).norm(dim=1), rotation_error(rotation, hand[:, :3, :3]).norm(dim=1)


def test_refine_pose_converges_to_a_millimetre_and_a_hundredth_of_a_radian(robot):
    gen = torch.Generator().manual_seed(0)
    q_true = robot.uniform(128, gen)
    pose = robot.tip_pose(q_true)
    start = robot.clamp(q_true + 0.15 * torch.randn(128, 7, generator=gen))
    refined = refine_pose(robot, start, pose[:, :3, 3], pose[:, :3, :3], RefineOptions(iterations=0, polish=30))
    position_error, angle = _pose_errors(robot, refined.q, pose[:, :3, 3], pose[:, :3, :3])
    torch.testing.assert_close(refined.error, position_error)
    torch.testing.assert_close(refined.rotation_error, angle, atol=1e-5, rtol=1e-4)
    assert ((position_error <= 1e-3) & (angle <= 0.01)).float().mean() >= 0.95
    assert robot.within_limits(refined.q).all()
    # One pose (3,), (3, 3) broadcasts over the batch.
    near = robot.clamp(q_true[:1] + 0.1 * torch.randn(8, 7, generator=gen))
    one = refine_pose(robot, near, pose[0, :3, 3], pose[0, :3, :3], RefineOptions(iterations=0, polish=30))
    assert ((one.error <= 1e-3) & (one.rotation_error <= 0.01)).sum() >= 7


def test_refine_pose_moves_candidates_out_of_contact_along_the_one_dimensional_null_space(world, robot, prior):
    """Goal poses near a wall, from collision-free answers; perturbed starts refined with and without
    the collision term: the aware refinement ends with less penetration and fewer spheres in contact."""
    world.add(box("wall", (0.02, 1.0, 0.40), (0.45, 0.0, 0.2)))
    spheres, field = world.spheres, world.scene.field
    gen = torch.Generator().manual_seed(0)
    goals = []
    for target in ([0.55, 0.0, 0.38], [0.6, 0.1, 0.37], [0.55, 0.2, 0.38]):
        target = torch.tensor(target)
        r = refine(robot, prior.sample(target, 64, generator=gen), target, RefineOptions(), spheres, field)
        ok = (r.error <= 1e-3) & torch.from_numpy(world.verify(r.q))
        goals.append(r.q[ok][:20])
    q_true = torch.cat(goals)
    assert len(q_true) >= 40
    pose = robot.tip_pose(q_true)
    start = robot.clamp(q_true + 0.3 * torch.randn(q_true.shape, generator=gen))
    blind = refine_pose(robot, start, pose[:, :3, 3], pose[:, :3, :3], RefineOptions(iterations=0, polish=14))
    aware = refine_pose(robot, start, pose[:, :3, 3], pose[:, :3, :3], RefineOptions(), spheres, field)
    blind_contact = contact_cost(spheres, field, spheres.centres(blind.q), 0.005)
    assert aware.contact.sum() < 0.8 * blind_contact.sum()
    assert (aware.contact > 0).sum() < (blind_contact > 0).sum()
    converged = (aware.error <= 1e-3) & (aware.rotation_error <= 0.01)
    assert converged.float().mean() >= 0.8
    assert robot.within_limits(aware.q).all()


@pytest.fixture(scope="module")
def pose_prior(robot) -> AutoregressiveGMM:
    torch.manual_seed(0)
    return AutoregressiveGMM(robot.lower, robot.upper, torch.tensor([0.0, 0.0, 0.5]), torch.tensor([0.4, 0.4, 0.3]),
                             PriorConfig(condition="pose"))


def test_target_conditioned_pose_view(pose_prior, robot):
    pose = robot.tip_pose(torch.tensor([0.3, 0.2, -0.2, -2.0, 0.1, 2.2, 0.5]))[0]
    view = TargetConditioned(pose_prior, pose[:3, 3], pose[:3, :3])
    torch.testing.assert_close(view.target, pose[:3, 3])
    q = view.sample(8, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(view.log_prob(q), pose_prior.log_prob(q, pose_prior.condition(pose[:3, 3], pose[:3, :3])[0]))
    with pytest.raises(ValueError):
        TargetConditioned(pose_prior, pose[:3, 3])  # the orientation is missing


def test_pose_score_counts_the_orientation(world, robot):
    """The right position with the hand turned 90° scores as an exact answer for the position score;
    the pose score ranks it far below a sample at the pose."""
    q = torch.tensor([[0.3, 0.2, -0.2, -2.0, 0.1, 2.2, 0.5], [0.3, 0.2, -0.2, -2.0, 0.1, 2.2, 0.5 + 1.5708]])
    pose = robot.tip_pose(q[:1])[0]
    position_score = tuning_score("refined", robot, world, pose[:3, 3])
    pose_score = tuning_score("refined", robot, world, pose[:3, 3], rotation=pose[:3, :3])
    assert isinstance(pose_score, RefinedIKScore) and pose_score.rotation is not None
    position_scores = position_score(q)
    assert position_scores.valid.tolist() == [True, True] and (position_scores.score > 0.99).all()
    scores = pose_score(q)
    assert scores.valid[0] and scores.score[0] > 0.99
    # The turned hand may still refine into the pose (joint 7 turns back), but it starts 1.57 rad x 0.1 m/rad away.
    assert scores.error[1] == pytest.approx(0.1 * 1.5708, abs=1e-3)
    assert scores.score[1] < 0.51
    with pytest.raises(ValueError):
        tuning_score("paper", robot, world, pose[:3, 3], rotation=pose[:3, :3])
