import numpy as np
import torch

from mace_ros.world.exact import ExactChecker, ObstacleSet
from mace_ros.world.shapes import Obstacle, Pose, Primitive, box

PADDING = 0.01


def cluttered(world):
    world.add(box("shelf", (0.3, 0.8, 0.02), (0.5, 0.0, 0.4)))
    world.add(box("post", (0.1, 0.1, 0.8), (0.0, 0.45, 0.4)))
    world.add(Obstacle("ball", Pose((0.3, -0.4, 0.6)), (Primitive("sphere", (0.1,)),)))
    world.add(Obstacle("can", Pose((-0.4, 0.0, 0.3)), (Primitive("cylinder", (0.4, 0.08)),)))


def test_fcl_and_pybullet_agree_and_disagree_only_near_the_threshold(robot):
    """PyBullet (each link mesh as its convex hull) and FCL (the real triangles) load the same meshes."""
    from mace_ros.world.collision import CollisionWorld

    world = CollisionWorld(robot, padding=PADDING)
    cluttered(world)
    exact = ExactChecker(robot, padding=PADDING)
    exact.set_obstacles(ObstacleSet.build(world.version, world.obstacles()))
    q = robot.uniform(400, torch.Generator().manual_seed(7))
    fast = world.collides(q).numpy()
    self_d, world_d = exact.clearances(q)
    slow = (self_d <= 0) | (world_d < PADDING)  # meshes in contact: FCL reports distance 0
    # The bounding-sphere shortcut of collides() decides exactly as the exhaustive distances do.
    assert (exact.collides(q) == slow).all()
    assert 0.1 < fast.mean() < 0.9, "the scene must make both answers occur"
    assert (fast == slow).mean() >= 0.98
    for i in np.flatnonzero(fast != slow):
        # Each disagreement is a near-contact: within the padding of the decision boundary.
        near_self = abs(self_d[i]) <= PADDING
        near_world = abs(world_d[i] - PADDING) <= PADDING
        assert near_self or near_world, (self_d[i], world_d[i])


def test_exact_checker_sees_self_collision_and_obstacles(world, robot, home):
    exact = ExactChecker(robot, padding=PADDING)
    assert not exact.collides(home)[0]
    folded = torch.tensor([0.0, 1.5, 0.0, -3.0, 0.0, 0.0, 0.0])  # hand driven into link0/link1
    assert world.collides(folded).item() == bool(exact.collides(folded)[0])
    exact.set_obstacles(ObstacleSet.build(1, {"b": box("b", (0.1, 0.1, 0.1), (0.307, 0.0, 0.59))}))
    assert exact.collides(home)[0]


def test_link_poses_equal_the_whole_trees_kinematics(robot):
    """The meshes are placed by the chain's compiled kinematics and each link's fixed offset (the fingers
    ride on the hand): the same poses as pytorch-kinematics' FK of the whole tree, fingers at their
    configured opening, at random configurations and at the joint limits."""
    import pytorch_kinematics as pk

    checker = ExactChecker(robot)
    q = torch.cat([robot.uniform(32, generator=torch.Generator().manual_seed(5)), torch.stack([robot.lower, robot.upper])]).double()
    tree = pk.build_chain_from_urdf(robot.spec.urdf_path.read_bytes()).to(dtype=torch.float64)
    names = tree.get_joint_parameter_names()
    values = [q[:, robot.spec.joint_names.index(n)] if n in robot.spec.joint_names else
              torch.full((len(q),), robot.spec.fixed_joints.get(n, 0.0), dtype=torch.float64) for n in names]
    reference = tree.forward_kinematics(torch.stack(values, dim=1))
    poses = checker.link_poses(q.numpy())
    assert set(poses) == set(checker._links)
    for name, pose in poses.items():
        np.testing.assert_allclose(pose, reference[name].get_matrix().numpy(), atol=1e-5)  # a float32 chain's rounding
