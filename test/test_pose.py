"""Full-pose IK: refinement on the 6-D task, the pose score, and the solver's full-pose path."""

import numpy as np
import time

import pytest
import torch
from scipy.spatial.transform import Rotation

from mace_ros.errors import InvalidInputError
from mace_ros.ik.refine import RefineOptions, contact_cost, refine, refine_pose
from mace_ros.ik.score import RefinedIKScore, tuning_score
from mace_ros.prior.conditioned import TargetConditioned
from mace_ros.ik.solver import SolveOptions, SolveRequest, solve, solve_batch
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
    the collision term: the aware refinement ends with less penetration in most candidates and fewer in contact."""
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
    # Most candidates end no deeper, and together far less deep: with a one-dimensional null space a
    # candidate may end deeper than the blind refinement leaves it (its exact check fails it), so the worst tenth is left out.
    assert (aware.contact <= blind_contact).float().mean() >= 0.75
    kept = int(0.9 * len(start))
    assert aware.contact.sort().values[:kept].sum() < 0.5 * blind_contact.sort().values[:kept].sum()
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


# ---- the solver's full-pose path -----------------------------------------------------------------

@pytest.fixture(scope="module")
def shipped_pose_prior(robot) -> AutoregressiveGMM:
    from mace_ros.paths import DEFAULT_POSE_PRIOR
    from mace_ros.prior.checkpoint import load_prior

    return load_prior(DEFAULT_POSE_PRIOR, robot.spec)


@pytest.fixture(scope="module")
def oracle():
    from bench.oracle import Oracle

    return Oracle()


@pytest.fixture(scope="module")
def free_poses(robot) -> torch.Tensor:
    """Goal poses (4, 4) of random configurations free of self-collision: reachable by construction."""
    from mace_ros.world.collision import CollisionWorld

    world = CollisionWorld(robot)
    q = robot.uniform(64, torch.Generator().manual_seed(11))
    q = q[torch.from_numpy(world.verify(q, include_world=False))][:6]
    world.close()
    return robot.tip_pose(q)


def _judge(oracle, q: torch.Tensor, goal: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Pinocchio FK and scipy's rotation distance: position (m) and orientation (rad) errors, shared with nothing."""
    poses = np.stack([oracle.tip_pose(c) for c in q.double().numpy()])
    goal = goal.double().numpy()
    position = np.linalg.norm(poses[:, :3, 3] - goal[:3, 3], axis=1)
    angle = (Rotation.from_matrix(poses[:, :3, :3]) * Rotation.from_matrix(goal[:3, :3]).inv()).magnitude()
    return position, angle


def test_full_pose_answers_meet_both_tolerances_judged_independently(world, robot, shipped_pose_prior, oracle, free_poses):
    for i, goal in enumerate(free_poses):
        quaternion = Rotation.from_matrix(goal[:3, :3].double().numpy()).as_quat()  # x, y, z, w
        result = solve(goal[:3, 3], world, shipped_pose_prior, n_solutions=4, budget_s=2.0, orientation=torch.tensor(quaternion),
                       generator=torch.Generator().manual_seed(i))
        assert result.ok, result.message
        position, angle = _judge(oracle, result.solutions, goal)
        assert (position <= 1e-3).all() and (angle <= 0.01).all(), (position, angle)
        np.testing.assert_allclose(result.errors.numpy(), position, atol=2e-5)
        np.testing.assert_allclose(result.orientation_errors.numpy(), angle, atol=2e-4)
        assert all(oracle.within_limits(q) and not oracle.collides(q) for q in result.solutions.double().numpy())
        assert (torch.pdist(result.solutions) > 0.1).all()


def test_orientation_input_forms_and_invalid_quaternions(world, robot, shipped_pose_prior, free_poses):
    goal = free_poses[0]
    quaternion = torch.tensor(Rotation.from_matrix(goal[:3, :3].double().numpy()).as_quat(), dtype=torch.float32)
    answers = []
    for orientation in (goal[:3, :3], quaternion, -3.0 * quaternion):  # matrix, unit, non-unit with the other sign
        result = solve(goal[:3, 3], world, shipped_pose_prior, budget_s=2.0, orientation=orientation,
                       generator=torch.Generator().manual_seed(0))
        assert result.ok and result.orientation_errors.max() <= 0.01
        answers.append(result.solutions)
    torch.testing.assert_close(answers[0], answers[1])
    torch.testing.assert_close(answers[1], answers[2])
    for bad in (torch.zeros(4), torch.tensor([float("nan"), 0.0, 0.0, 1.0]), torch.zeros(3)):
        with pytest.raises(InvalidInputError):
            solve(goal[:3, 3], world, shipped_pose_prior, orientation=bad)
    with pytest.raises(InvalidInputError, match="orientation"):
        solve(goal[:3, 3], world, shipped_pose_prior)  # a pose prior needs the orientation


def test_a_batch_mixes_position_and_pose_requests(world, robot, prior, shipped_pose_prior, oracle, free_poses):
    """One solve_batch: position-only requests go the position way (no orientation errors reported),
    pose requests the pose way, each answered within its own tolerances."""
    deadline = time.monotonic() + 2.0
    requests = [SolveRequest(free_poses[0, :3, 3], deadline, 2),
                SolveRequest(free_poses[1, :3, 3], deadline, 2, rotation=free_poses[1, :3, :3]),
                SolveRequest(free_poses[2, :3, 3], deadline, 1, rotation=free_poses[2, :3, :3])]
    results = solve_batch(requests, world, prior, generator=torch.Generator().manual_seed(0), pose_prior=shipped_pose_prior)
    assert all(r.ok for r in results), [r.message for r in results]
    assert results[0].orientation_errors is None
    assert (np.array([np.linalg.norm(oracle.fk(q) - free_poses[0, :3, 3].numpy()) for q in results[0].solutions.double().numpy()]) <= 1e-3).all()
    for result, goal in zip(results[1:], free_poses[1:3]):
        position, angle = _judge(oracle, result.solutions, goal)
        assert (position <= 1e-3).all() and (angle <= 0.01).all()


def test_without_a_pose_prior_the_position_prior_still_answers_a_pose(world, prior, oracle, free_poses):
    goal = free_poses[3]
    result = solve(goal[:3, 3], world, prior, n_solutions=2, budget_s=3.0, orientation=goal[:3, :3],
                   generator=torch.Generator().manual_seed(0))
    assert result.ok, result.message
    position, angle = _judge(oracle, result.solutions, goal)
    assert (position <= 1e-3).all() and (angle <= 0.01).all()
    assert solve(goal[:3, 3], world, prior, budget_s=1.0).orientation_errors is None


def test_orientation_tolerance_is_an_option(world, shipped_pose_prior, oracle, free_poses):
    goal = free_poses[4]
    loose = SolveOptions(orientation_tolerance=0.05)
    result = solve(goal[:3, 3], world, shipped_pose_prior, n_solutions=2, budget_s=2.0, orientation=goal[:3, :3], options=loose,
                   generator=torch.Generator().manual_seed(0))
    assert result.ok and (_judge(oracle, result.solutions, goal)[1] <= 0.05).all()
    with pytest.raises(InvalidInputError):
        SolveOptions(orientation_tolerance=0.0).validate()


def test_mace_tunes_the_pose_prior_toward_exact_full_pose_answers(world, robot, shipped_pose_prior, free_poses):
    """On the goal the prior serves worst of these, the tuned posterior's samples refine into valid
    full-pose answers more often. The pose prior's conditionals are sharp: a learning rate of 5e-4
    (the position prior's) degrades it within a few iterations; 5e-5 tunes it."""
    from mace_ros.mace.tuner import MaceTuner, TunerConfig

    goal = free_poses[5]
    base = TargetConditioned(shipped_pose_prior, goal[:3, 3], goal[:3, :3])
    score = tuning_score("refined", robot, world, goal[:3, 3], rotation=goal[:3, :3])
    result = MaceTuner(TunerConfig(n_samples=128, max_iterations=5, time_budget_s=60.0, lr=5e-5)).tune(base, score)
    before = score(base.sample(256, generator=torch.Generator().manual_seed(1)))
    after = score(result.model.sample(256, generator=torch.Generator().manual_seed(1)))
    assert after.score.mean() > before.score.mean() + 0.02, (before.score.mean(), after.score.mean())
    assert after.valid.float().mean() >= before.valid.float().mean()
