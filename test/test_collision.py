import threading

import numpy as np
import pytest
import torch

from mace_ros.errors import InvalidInputError, UnknownObjectError
from mace_ros.world.collision import AddObject, AppendObject, CollisionWorld, MoveObject, RemoveObject
from mace_ros.world.shapes import Obstacle, Pose, Primitive, TriangleMesh, box

# At HOME the hand origin is at (0.307, 0, 0.590) m, pointing down.
HAND = (0.307, 0.0, 0.59)
FAR = (2.0, 2.0, 2.0)


def cube_mesh(size: float):
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float) * size / 2
    t = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, t


def test_home_is_free_and_pybullets_own_hand_contacts_are_filtered(world, home):
    assert not world.collides(home).item()


@pytest.mark.parametrize(
    "shape",
    [
        Primitive("box", (0.1, 0.1, 0.1)),
        Primitive("sphere", (0.06,)),
        Primitive("cylinder", (0.2, 0.05)),
        Primitive("cone", (0.2, 0.08)),
    ],
)
def test_each_primitive_collides_where_it_overlaps_the_hand(world, home, shape):
    world.add(Obstacle("o", Pose(HAND), (shape,)))
    assert world.collides(home).item()
    world.move("o", Pose(FAR))
    assert not world.collides(home).item()


def test_triangle_mesh_obstacle(world, home):
    v, t = cube_mesh(0.3)
    world.add(Obstacle("m", Pose(HAND), meshes=(TriangleMesh(v, t),)))
    assert world.collides(home).item()


def test_add_move_remove_and_version(world, home):
    assert world.version == 0
    assert world.add(box("b", (0.1, 0.1, 0.1), HAND)) == 1
    assert world.collides(home).item()
    assert world.move("b", Pose(FAR)) == 2
    assert not world.collides(home).item()
    assert world.remove("b") == 3
    assert world.obstacles() == {}


def test_primitive_poses_are_relative_to_the_object_pose(world, home):
    shifted = Obstacle("b", Pose((0.307, 0.0, 0.0)), (Primitive("box", (0.1, 0.1, 0.1), Pose((0, 0, 0.59))),))
    world.add(shifted)
    assert world.collides(home).item()


def test_padding_counts_near_misses_as_collisions(robot, home):
    # Lower a plate under the hand until it just clears the fingers, then compare with a padded world.
    tight = CollisionWorld(robot, padding=0.0)
    padded = CollisionWorld(robot, padding=0.03)
    try:
        for z in np.arange(0.55, 0.30, -0.005):
            tight.add(box("plate", (0.3, 0.3, 0.01), (0.307, 0.0, float(z))))  # too wide to slip between the fingers
            if not tight.collides(home).item():
                break
        assert z < 0.55, "the plate must start in contact with the hand"
        padded.add(tight.obstacles()["plate"])
        assert padded.collides(home).item()
        padded.move("plate", Pose((0.307, 0.0, float(z) - 0.06)))
        assert not padded.collides(home).item()
    finally:
        tight.close()
        padded.close()


@pytest.mark.parametrize(
    "make",
    [
        lambda: Primitive("box", (0.1, 0.1)),
        lambda: Primitive("box", (0.1, -0.1, 0.1)),
        lambda: Primitive("sphere", (float("nan"),)),
        lambda: Primitive("torus", (1.0,)),
        lambda: Pose((0, 0, 0), (0, 0, 0, 0)),
        lambda: TriangleMesh(np.zeros((3, 3)), np.array([[0, 1, 5]])),
        lambda: Obstacle("empty"),
        lambda: Obstacle("", primitives=(Primitive("sphere", (0.1,)),)),
    ],
)
def test_malformed_geometry_is_rejected(make):
    with pytest.raises(InvalidInputError):
        make()


def test_a_bad_edit_leaves_the_world_unchanged(world, home):
    world.add(box("keep", (0.1, 0.1, 0.1), HAND))
    before = world.snapshot()
    with pytest.raises(UnknownObjectError):
        world.apply([RemoveObject("keep"), AddObject(box("new", (0.1, 0.1, 0.1), FAR)), MoveObject("ghost", Pose())])
    assert world.snapshot() == before
    assert world.collides(home).item()
    with pytest.raises(UnknownObjectError):
        world.remove("ghost")
    assert world.version == before[0]


def test_append_adds_shapes_to_an_existing_object(world, home):
    world.add(box("o", (0.1, 0.1, 0.1), FAR))
    assert not world.collides(home).item()
    world.apply([AppendObject(Obstacle("o", Pose(HAND), (Primitive("sphere", (0.05,)),)))])
    assert len(world.obstacles()["o"].primitives) == 2
    assert world.collides(home).item()


def test_clear_and_batch(world, robot):
    world.add(box("wall", (0.05, 2.0, 2.0), (0.45, 0.0, 0.5)))
    q = robot.uniform(200, torch.Generator().manual_seed(0))
    hits = world.collides(q)
    assert hits.shape == (200,) and hits.dtype == torch.bool and 0 < hits.sum() < 200
    world.clear()
    assert world.collides(q).sum() < hits.sum()


def test_concurrent_queries_and_edits_are_safe(world, robot):
    q = robot.uniform(100, torch.Generator().manual_seed(0))
    errors = []

    def query():
        try:
            for _ in range(5):
                world.collides(q)
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)

    def edit():
        try:
            for i in range(20):
                world.add(box(f"b{i % 3}", (0.1, 0.1, 0.1), (0.5, 0.0, 0.1 * (i % 5))))
        except Exception as e:  # pragma: no cover
            errors.append(e)

    threads = [threading.Thread(target=query) for _ in range(2)] + [threading.Thread(target=edit)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert world.version == 20
