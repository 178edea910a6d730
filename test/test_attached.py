"""Objects the robot holds (MoveIt's AttachedCollisionObject): they move with their link, collide with
the world and with every link but their own and their touch links, and go back to the world where
they are when detached. The exact check is judged by the independent oracle."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from mace_ros.world.robot import RobotSpec
from bench.oracle import Oracle
from mace_ros.errors import InvalidInputError, UnknownObjectError
from mace_ros.ik.refine import RefineOptions, contact_cost, refine
from mace_ros.world.collision import (
    AddObject, AttachObject, AttachWorldObject, DetachObject, MoveObject, RemoveObject,
)
from mace_ros.world.shapes import AttachedObject, Obstacle, Pose, Primitive, TriangleMesh, box

HOME = torch.tensor(RobotSpec.from_yaml().ready)  # the SRDF's ready pose: hand over x = 0.31, z = 0.59, pointing down
FINGERS = ("panda_leftfinger", "panda_rightfinger")
# Hangs 13-25 cm below the hand origin, clear of the fingertips (~11 cm).
HELD = Obstacle("held", Pose((0.0, 0.0, 0.19)), (Primitive("box", (0.04, 0.04, 0.12)),))
# Its top is 4 cm above the held box's bottom at HOME and 11 cm below the fingertips.
TABLE = box("table", (0.3, 0.3, 0.05), (0.307, 0.0, 0.355))
# Between and through the open fingers at the tool centre point.
GRASPED = Obstacle("grasped", Pose((0.0, 0.0, 0.1034)), (Primitive("box", (0.03, 0.1, 0.04)),))


def _icosphere(radius: float, pose: Pose) -> TriangleMesh:
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=radius)
    return TriangleMesh(mesh.vertices, mesh.faces, pose)


CLUTTER = [
    Obstacle("plate", Pose((0.45, 0.0, 0.3), (0.0, 0.2588, 0.0, 0.9659)), (Primitive("box", (0.02, 0.6, 0.4)),)),
    Obstacle("balls", Pose((0.3, 0.3, 0.5)), (Primitive("sphere", (0.08,)), Primitive("sphere", (0.05,), Pose((0.0, -0.6, -0.2))))),
    Obstacle("post", Pose((-0.35, 0.3, 0.3)), (Primitive("cylinder", (0.6, 0.04)),)),
    Obstacle("blob", Pose((0.1, -0.45, 0.5)), meshes=(_icosphere(0.1, Pose()),)),
    Obstacle("floor_block", Pose((0.2, -0.5, 0.1)), (Primitive("box", (0.3, 0.2, 0.2)),)),
]
# A box in the hand and a mesh ball on a stalk off panda_link8 (a link with no geometry of its own).
HOLDING = [
    AttachedObject("panda_hand", Obstacle("carton", Pose((0.0, 0.0, 0.17)), (Primitive("box", (0.08, 0.12, 0.1)),)), frozenset(FINGERS)),
    AttachedObject("panda_link8", Obstacle("tool", Pose((0.16, 0.0, 0.02)), (
        Primitive("cylinder", (0.1, 0.01), Pose((-0.05, 0.0, 0.0), (0.0, 0.7071, 0.0, 0.7071))),
    ), (_icosphere(0.04, Pose((0.02, 0.0, 0.0))),))),
]


@pytest.fixture()
def world(emptied_world):
    return emptied_world


def _side(angle: float = 1.2) -> torch.Tensor:
    q = HOME.clone()
    q[0] += angle
    return q


def test_a_held_box_hits_the_table_where_the_bare_robot_does_not(world):
    world.add(TABLE)
    bare = world.scene
    assert world.verify(HOME)[0]
    world.apply([AttachObject("panda_hand", HELD, FINGERS)])
    assert not world.verify(HOME)[0]
    assert world.verify(HOME, scene=bare)[0], "a solve pinned to the scene before the attach sees the bare robot"
    assert world.verify(HOME, include_world=False)[0], "the table is the world: the self check alone is clear"
    assert world.verify(_side())[0], "turned away, the held box is over the floor"
    assert "held" not in world.obstacles() and set(world.scene.attached) == {"held"}
    table_only = Oracle([TABLE], attached=world.attached().values())
    assert table_only.collides(HOME.double().numpy()) and not Oracle([TABLE]).collides(HOME.double().numpy())


def test_detach_leaves_the_object_in_the_world_at_its_forward_kinematics_pose(world, robot):
    world.apply([AttachObject("panda_hand", HELD, FINGERS)])
    held = world.scene
    q = _side()
    world.apply([DetachObject("held", q)])
    placed = world.obstacles()["held"].pose.matrix()
    assert np.allclose(placed, robot.frame_pose("panda_hand", q) @ HELD.pose.matrix(), atol=1e-6)
    # Independently: Pinocchio's hand pose composed with the pose in the hand frame.
    assert np.allclose(placed, Oracle().tip_pose(q.double().numpy()) @ HELD.pose.matrix(), atol=1e-5)
    assert world.attached() == {} and world.scene.attached == {}
    assert world.verify(q)[0], "released where it was held: clear of the fingers"
    # The hand lowered 15 cm along its axis, where the box was left: the bare robot now hits it, and
    # the robot still holding it (the scene before the detach) does not, the box having moved with the hand.
    hand = robot.frame_pose("panda_hand", q)
    down = refine(robot, q.unsqueeze(0), torch.tensor(hand[:3, 3] + 0.15 * hand[:3, 2], dtype=torch.float32)).q
    assert not world.verify(down)[0]
    assert world.verify(down, scene=held)[0]
    assert Oracle(world.obstacles().values()).collides(down[0].double().numpy())


def test_a_world_object_attached_by_id_keeps_its_pose_until_the_arm_moves(world, robot):
    crate = box("crate", (0.05, 0.05, 0.05), (0.307, 0.0, 0.40))
    world.add(crate)
    world.apply([AttachWorldObject("crate", "panda_hand", HOME, FINGERS)])
    assert "crate" not in world.obstacles()
    held = world.attached()["crate"]
    assert np.allclose(held.in_world(robot.frame_pose("panda_hand", HOME)).pose.matrix(), crate.pose.matrix(), atol=1e-6)
    q = _side(0.5)
    moved = held.in_world(robot.frame_pose("panda_hand", q)).pose.position
    assert np.linalg.norm(np.subtract(moved, crate.pose.position)) > 0.1
    world.apply([DetachObject("crate", HOME)])
    assert np.allclose(world.obstacles()["crate"].pose.matrix(), crate.pose.matrix(), atol=1e-6)


@pytest.mark.parametrize("touch, collides", [(FINGERS, False), ((), True), (("panda_leftfinger",), True)])
def test_touch_links_may_touch_the_held_object(world, touch, collides):
    world.apply([AttachObject("panda_hand", GRASPED, touch)])
    assert world.verify(HOME, include_world=False)[0] == (not collides)
    assert world.verify(HOME)[0] == (not collides)
    assert Oracle(attached=world.attached().values()).collides(HOME.double().numpy()) == collides


def test_the_parent_link_may_touch_and_objects_held_on_other_links_may_not(world):
    inside_hand = Obstacle("inside", Pose((0.0, 0.0, 0.03)), (Primitive("box", (0.04, 0.15, 0.04)),))
    world.apply([AttachObject("panda_hand", inside_hand)])
    assert world.verify(HOME, include_world=False)[0], "its own link: allowed"
    world.apply([DetachObject("inside", HOME), RemoveObject("inside"), AttachObject("panda_link8", inside_hand)])
    assert not world.verify(HOME, include_world=False)[0], "held on panda_link8, it is inside panda_hand"
    world.apply([AttachObject("panda_link8", inside_hand, ("panda_hand",))])
    assert world.verify(HOME, include_world=False)[0], "unless panda_hand is a touch link"
    # A second object overlapping the first: allowed on the same link, a collision from another link.
    twin = Obstacle("twin", inside_hand.pose, inside_hand.primitives)
    world.apply([AttachObject("panda_link8", twin, ("panda_hand",))])
    assert world.verify(HOME, include_world=False)[0]
    world.apply([AttachObject("panda_hand", twin)])
    assert not world.verify(HOME, include_world=False)[0]
    oracle = Oracle(attached=world.attached().values())
    assert oracle.collides(HOME.double().numpy())
    assert {tuple(sorted(p)) for p in oracle.colliding_pairs(HOME.double().numpy())} == {("attached:inside:0", "attached:twin:0")}


def test_the_exact_check_and_the_oracle_agree_on_held_objects_in_clutter(world, robot):
    world.apply([AddObject(o) for o in CLUTTER] + [AttachObject(a.link, a.obstacle, tuple(a.touch_links)) for a in HOLDING])
    q = robot.uniform(300, torch.Generator().manual_seed(11))
    ours = ~world.verify(q)
    oracle = Oracle(CLUTTER, attached=HOLDING)
    theirs = oracle.collides(q.double().numpy())
    bare = Oracle(CLUTTER).collides(q.double().numpy())
    assert 0.3 < theirs.mean() < 0.9
    assert (theirs & ~bare).sum() >= 15, "the held objects must decide a fair share of the sample"
    disagree = np.flatnonzero(ours != theirs)
    assert len(disagree) <= 2, [(i, ours[i], oracle.colliding_pairs(q[i].double().numpy())) for i in disagree[:5]]


def test_bad_edits_are_refused_and_leave_the_scene_as_it_was(world):
    world.apply([AddObject(TABLE), AttachObject("panda_hand", HELD, FINGERS)])
    before, attached, obstacles = world.scene, world.attached(), world.obstacles()
    other = Obstacle("other", Pose(), (Primitive("sphere", (0.02,)),))
    bad = [
        ([AttachObject("panda_wrist", other)], InvalidInputError),
        ([AttachObject("panda_hand", other, ("panda_thumb",))], InvalidInputError),
        ([AttachObject("panda_hand", TABLE)], InvalidInputError),  # a world object's id
        ([AttachWorldObject("missing", "panda_hand", HOME)], UnknownObjectError),
        ([AttachWorldObject("table", "panda_wrist", HOME)], InvalidInputError),
        ([DetachObject("missing", HOME)], UnknownObjectError),
        ([DetachObject("table", HOME)], UnknownObjectError),  # in the world, not held
        ([DetachObject("held", HOME[:3])], InvalidInputError),
        ([DetachObject("held", torch.full((7,), float("nan")))], InvalidInputError),
        ([AddObject(Obstacle("held", Pose(), other.primitives))], InvalidInputError),  # held: detach it first
        ([RemoveObject("held")], UnknownObjectError),
        ([MoveObject("held", Pose())], UnknownObjectError),
        ([AttachObject("panda_hand", other), DetachObject("missing", HOME)], UnknownObjectError),  # all or none
    ]
    for edits, error in bad:
        with pytest.raises(error):
            world.apply(edits)
        assert world.scene is before and world.version == before.version
        assert world.attached() == attached and world.obstacles() == obstacles


def test_refinement_pushes_the_held_object_out_of_the_table(world, robot):
    world.add(TABLE)
    bare = world.scene
    world.apply([AttachObject("panda_hand", HELD, FINGERS)])
    scene = world.scene
    assert scene.spheres.count > bare.spheres.count and world.spheres is scene.spheres
    q = HOME + 0.05 * torch.randn(16, 7, generator=torch.Generator().manual_seed(0))
    target = robot.tip_position(HOME)[0]

    def held_contact(x: torch.Tensor) -> torch.Tensor:
        return contact_cost(scene.spheres, scene.field, scene.spheres.centres(x), RefineOptions().clearance)

    blind = refine(robot, q, target, RefineOptions(), bare.spheres, scene.field)
    aware = refine(robot, q, target, RefineOptions(), scene.spheres, scene.field)
    assert (held_contact(q) > 0).float().mean() > 0.8
    assert held_contact(aware.q).sum() < 1e-3 * held_contact(blind.q).sum()
    assert (aware.error <= 1e-3).all()
    assert world.verify(aware.q, scene=scene).mean() >= 0.9
    assert world.verify(blind.q, scene=scene).mean() <= 0.1
