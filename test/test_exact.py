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
