"""The compiled refinement iteration against its torch reference: the same residual, convergence,
contact cost and step to 1e-6 in float64, on random and degenerate batches, in every bench scene and
in a scene of every primitive kind, for position and full-pose tasks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from bench.scenes import SCENE_NAMES, load_scene
from mace_ros.ik import kernel
from mace_ros.ik.refine import RefineOptions, pose_task, position_task, probe
from mace_ros.world.robot import DEFAULT_ROBOT_CONFIG, RobotModel, RobotSpec
from mace_ros.world.shapes import AttachedObject, Obstacle, Pose, Primitive
from mace_ros.world.spheres import ObstacleField, RobotSpheres

TOL = 1e-6
REFERENCE = RefineOptions(compiled=False)
COMPILED = RefineOptions(compiled=True)
MIXED = {  # every kind the field models, turned and overlapping, so the nearest-shape choice matters
    "box": Obstacle("box", Pose((0.45, 0.1, 0.4), tuple(Rotation.from_euler("xyz", [0.3, -0.2, 0.7]).as_quat())),
                    (Primitive("box", (0.3, 0.2, 0.25)),)),
    "ball": Obstacle("ball", Pose((0.3, -0.3, 0.6)), (Primitive("sphere", (0.12,)),)),
    "post": Obstacle("post", Pose((-0.2, 0.4, 0.5), tuple(Rotation.from_euler("xyz", [0.9, 0.1, 0.0]).as_quat())),
                     (Primitive("cylinder", (0.6, 0.08)),)),
    "cone": Obstacle("cone", Pose((0.0, -0.5, 0.3)), (Primitive("cone", (0.3, 0.1)),)),
}


@pytest.fixture(scope="module")
def robot64() -> RobotModel:
    return RobotModel(RobotSpec.from_yaml(DEFAULT_ROBOT_CONFIG), dtype=torch.float64)


@pytest.fixture(scope="module")
def spheres64(robot64) -> RobotSpheres:
    return RobotSpheres(robot64)


def _batch(robot: RobotModel, rows: int, seed: int) -> torch.Tensor:
    """Random configurations, some at the limits and one at zero (degenerate rows)."""
    g = torch.Generator().manual_seed(seed)
    q = robot.uniform(rows, generator=g)
    q[0] = robot.lower
    q[1] = robot.upper
    q[2] = robot.clamp(torch.zeros(robot.dof, dtype=robot.dtype))
    return q


def _targets(robot: RobotModel, q: torch.Tensor, seed: int) -> torch.Tensor:
    """Targets near, at and far from the rows' tips (row 3 exactly at its tip: a zero residual)."""
    g = torch.Generator().manual_seed(seed)
    tip = robot.tip_position(q)
    target = tip + 0.2 * torch.randn(tip.shape, generator=g, dtype=robot.dtype)
    target[3] = tip[3]
    target[4] = tip[4] + torch.tensor([2.0, 0.0, 0.0], dtype=robot.dtype)
    return target


def _rotations(robot: RobotModel, q: torch.Tensor, seed: int) -> torch.Tensor:
    """Random goal rotations, and some a half turn (and nearly one) from the rows' own (the log map's hard regime)."""
    rotation = torch.tensor(Rotation.random(len(q), random_state=seed).as_matrix(), dtype=robot.dtype)
    own = robot.tip_pose(q)[:, :3, :3]
    for row, angle in ((5, np.pi), (6, np.pi - 1e-3), (7, np.pi - 0.05), (8, 1e-6)):
        turn = torch.tensor(Rotation.from_rotvec(angle * np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])).as_matrix(),
                            dtype=robot.dtype)
        rotation[row] = turn @ own[row]
    return rotation


def _same(reference, compiled) -> None:
    for name in ("residual", "contact", "stepped"):
        want, got = getattr(reference, name), getattr(compiled, name)
        assert got.shape == want.shape and got.dtype == want.dtype, name
        torch.testing.assert_close(got, want, atol=TOL, rtol=0, msg=name)
    assert torch.equal(compiled.converged, reference.converged)


def _compare(robot, spheres, field, task_for, seed: int, rows: int = 48) -> None:
    q = _batch(robot, rows, seed)
    aware = torch.rand(rows, generator=torch.Generator().manual_seed(seed + 1)) < 0.7
    task = task_for(q, seed)
    for a in (aware, None):  # with the contact descent on some rows, and a task-only step
        _same(probe(robot, q, task, REFERENCE, spheres, field, a), probe(robot, q, task, COMPILED, spheres, field, a))


def _position(robot):
    return lambda q, seed: position_task(_targets(robot, q, seed), REFERENCE)


def _pose(robot):
    return lambda q, seed: pose_task(robot.spec.tip_link, _targets(robot, q, seed), _rotations(robot, q, seed), REFERENCE)


@pytest.mark.parametrize("scene", SCENE_NAMES)
def test_the_kernel_matches_torch_in_every_bench_scene(robot64, spheres64, scene):
    field = ObstacleField.build({o.id: o for o in load_scene(scene).obstacles}, robot64.device, torch.float64)
    for seed in range(2):
        _compare(robot64, spheres64, field, _position(robot64), seed)
        _compare(robot64, spheres64, field, _pose(robot64), seed + 10)


def test_the_kernel_matches_torch_among_every_kind_of_shape(robot64, spheres64):
    field = ObstacleField.build(MIXED, robot64.device, torch.float64)
    # Holding a carton: a part of its own on the hand, skipped or not apart from the hand's spheres.
    held = spheres64.holding([AttachedObject("panda_hand", Obstacle("carton", Pose((0.0, 0.0, 0.17)), (Primitive("box", (0.08, 0.12, 0.1)),)))])
    for seed in range(5):
        _compare(robot64, held, field, _position(robot64), 100 + seed, rows=64)
        _compare(robot64, held, field, _pose(robot64), 200 + seed, rows=64)


def test_parts_far_from_every_obstacle_are_skipped_without_changing_the_answer(robot64, spheres64):
    """The per-part bounding sphere skips whole links: with a clearance that reaches some shapes from some
    parts and not others, the kernel still matches torch, and each part's bound holds all its spheres."""
    arrays = kernel.sphere_arrays(spheres64)
    for part in range(len(arrays.part_radius)):
        spheres = slice(arrays.part_start[part], arrays.part_start[part + 1])
        assert (arrays.frame[spheres] == arrays.part_frame[part]).all()
        reach = np.linalg.norm(arrays.centre[spheres] - arrays.part_centre[part], axis=1) + arrays.radius[spheres]
        assert (reach <= arrays.part_radius[part] + 1e-12).all()
    field = ObstacleField.build(MIXED, robot64.device, torch.float64)
    for clearance in (0.0, 0.02, 0.1):
        options = replace(REFERENCE, clearance=clearance)
        q = _batch(robot64, 64, 7)
        task = position_task(_targets(robot64, q, 7), options)
        aware = torch.ones(64, dtype=torch.bool)
        _same(probe(robot64, q, task, options, spheres64, field, aware),
              probe(robot64, q, task, replace(options, compiled=True), spheres64, field, aware))


def test_one_target_for_every_row_and_other_options(robot64, spheres64):
    """A shared (3,) target, and options the defaults do not exercise (tolerances, caps, damping)."""
    field = ObstacleField.build(MIXED, robot64.device, torch.float64)
    q = _batch(robot64, 32, 7)
    options = replace(REFERENCE, damping=0.3, max_step=0.05, clearance=0.03, max_null_step=0.02, position_tolerance=0.05)
    target = torch.tensor([0.4, 0.1, 0.5], dtype=torch.float64)
    aware = torch.ones(32, dtype=torch.bool)
    _same(probe(robot64, q, position_task(target, options), options, spheres64, field, aware),
          probe(robot64, q, position_task(target, options), replace(options, compiled=True), spheres64, field, aware))


def test_a_float32_robot_gets_float32_answers_close_to_its_reference():
    robot = RobotModel.from_config()
    q = _batch(robot, 16, 3)
    target = robot.tip_position(q) + 0.05
    reference = probe(robot, q, position_task(target, REFERENCE), REFERENCE, None, None, None)
    compiled = probe(robot, q, position_task(target, COMPILED), COMPILED, None, None, None)
    assert compiled.stepped.dtype == torch.float32
    torch.testing.assert_close(compiled.stepped, reference.stepped, atol=1e-4, rtol=0)


@pytest.mark.parametrize("kind", ["random", "limits", "zeros"])
def test_forward_kinematics_kernel_matches_torch(robot64, kind):
    """Every frame's pose by the compiled loop equals the torch chain's, at random configurations and at
    the degenerate ones (joint limits, the zero pose); link_poses and tip_pose take it on the CPU."""
    from mace_ros.world import fk_kernel

    generator = torch.Generator().manual_seed(3)
    q = {"random": robot64.uniform(64, generator=generator), "limits": torch.stack([robot64.lower, robot64.upper]),
         "zeros": torch.zeros(2, robot64.dof, dtype=torch.float64)}[kind]
    reference: dict[str, torch.Tensor] = {}
    tip, _ = robot64._forward(q, reference)
    frames = fk_kernel.frame_poses(fk_kernel.chain_of(robot64), q.numpy())
    for f, link in enumerate(robot64.chain_links):
        np.testing.assert_allclose(frames[:, f], reference[link].numpy(), atol=TOL)
    np.testing.assert_allclose(robot64.tip_pose(q).numpy(), tip.numpy(), atol=TOL)
    for link, pose in robot64.link_poses(q).items():
        np.testing.assert_allclose(pose.numpy(), reference[link].numpy(), atol=TOL)


def test_forward_kinematics_keeps_gradients(robot64):
    """A configuration that carries a gradient goes through the torch chain, so the gradient flows."""
    q = robot64.uniform(4).requires_grad_(True)
    robot64.tip_position(q).sum().backward()
    assert q.grad is not None and torch.isfinite(q.grad).all() and q.grad.abs().sum() > 0
