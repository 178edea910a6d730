"""moveit_msgs/PlanningScene → scene edits with MoveIt's semantics, and the scene back as get_planning_scene
answers it; real moveit_msgs messages, a real CollisionWorld and its exact check."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from geometry_msgs.msg import Point
from geometry_msgs.msg import Pose as PoseMsg
from moveit_msgs.msg import (
    AllowedCollisionEntry, AllowedCollisionMatrix, AttachedCollisionObject, CollisionObject, LinkPadding, PlanningScene,
    PlanningSceneComponents,
)
from sensor_msgs.msg import JointState
from shape_msgs.msg import Mesh, MeshTriangle, Plane, SolidPrimitive

from mace_ros.world.robot import RobotSpec
from mace_ros.errors import InvalidInputError, UnknownFrameError, UnknownObjectError
from mace_ros.ros.conversions import pose_to_msg
from mace_ros.ros.planning_scene import (
    edits_from_attached_collision_object, edits_from_planning_scene, planning_scene_from,
)
from mace_ros.world.collision import DetachObject
from mace_ros.world.shapes import Pose, Primitive

HOME = RobotSpec.from_yaml().ready  # the SRDF's ready pose
SIDE = (1.2, *HOME[1:])
FINGERS = ["panda_leftfinger", "panda_rightfinger"]
JOINTS = [f"panda_joint{i}" for i in range(1, 8)]


def _pose(position=(0.0, 0.0, 0.0), orientation=(0.0, 0.0, 0.0, 1.0)) -> PoseMsg:
    msg = PoseMsg()
    msg.position.x, msg.position.y, msg.position.z = (float(v) for v in position)
    msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = (float(v) for v in orientation)
    return msg


def _object(id: str, op=CollisionObject.ADD, frame="panda_link0", pose=(0.0, 0.0, 0.0), size=(0.1, 0.1, 0.1),
            shape_pose=(0.0, 0.0, 0.0)) -> CollisionObject:
    msg = CollisionObject(id=id, operation=op, pose=_pose(pose))
    msg.header.frame_id = frame
    if size is not None:
        msg.primitives = [SolidPrimitive(type=SolidPrimitive.BOX, dimensions=list(size))]
        msg.primitive_poses = [_pose(shape_pose)]
    return msg


def _attached(obj: CollisionObject, link="panda_hand", touch=()) -> AttachedCollisionObject:
    return AttachedCollisionObject(link_name=link, object=obj, touch_links=list(touch))


def _scene(objects=(), attached=(), is_diff=True, q=None, state_diff=True) -> PlanningScene:
    msg = PlanningScene(is_diff=is_diff)
    msg.world.collision_objects = list(objects)
    msg.robot_state.attached_collision_objects = list(attached)
    msg.robot_state.is_diff = state_diff
    if q is not None:
        msg.robot_state.joint_state = JointState(name=JOINTS, position=list(q))
    return msg


# A table under the hand at HOME, a box held 19 cm along the hand's axis (into the table), and a box
# between the open fingers (touching them).
TABLE = _object("table", pose=(0.307, 0.0, 0.355), size=(0.3, 0.3, 0.05))
HELD = _object("held", frame="panda_hand", pose=(0.0, 0.0, 0.19), size=(0.04, 0.04, 0.12))
GRASPED = _object("grasped", frame="panda_hand", pose=(0.0, 0.0, 0.1034), size=(0.03, 0.1, 0.04))


@pytest.fixture()
def world(emptied_world):
    return emptied_world


def _apply(world, msg, **options) -> int:
    return world.apply(edits_from_planning_scene(msg, world.scene, world.robot, padding=world.padding, **options))


def test_a_diff_adds_appends_moves_and_removes_world_objects(world):
    _apply(world, _scene([TABLE, _object("a", pose=(0.5, 0.5, 0.5)), _object("b", pose=(-0.5, 0.0, 0.2))]))
    assert set(world.obstacles()) == {"table", "a", "b"}
    _apply(world, _scene([
        _object("a", CollisionObject.APPEND, pose=(0.5, 0.5, 0.7), size=(0.02, 0.02, 0.02)),
        _object("b", CollisionObject.MOVE, pose=(-0.5, 0.0, 0.4), size=None),
        _object("table", CollisionObject.REMOVE, size=None),
    ]))
    obstacles = world.obstacles()
    assert set(obstacles) == {"a", "b"}
    assert [s.dimensions for s in obstacles["a"].primitives] == [(0.1, 0.1, 0.1), (0.02, 0.02, 0.02)]
    assert np.allclose(obstacles["a"].shapes_in_base()[1][1].position, (0.5, 0.5, 0.7))
    assert np.allclose(obstacles["b"].pose.position, (-0.5, 0.0, 0.4))
    _apply(world, _scene([_object("", CollisionObject.REMOVE, size=None)]))  # MoveIt: an empty id removes all
    assert world.obstacles() == {}


def test_an_unset_object_pose_takes_its_lone_shape_pose_as_moveit_does(world):
    old_style = _object("old", shape_pose=(0.4, 0.0, 0.3))
    old_style.pose.orientation.w = 0.0  # all zeros: MoveIt's "no object pose"
    _apply(world, _scene([old_style]))
    assert np.allclose(world.obstacles()["old"].pose.position, (0.4, 0.0, 0.3))
    _apply(world, _scene([_object("old", CollisionObject.MOVE, pose=(0.4, 0.1, 0.3), size=None)]))
    assert np.allclose(world.obstacles()["old"].shapes_in_base()[0][1].position, (0.4, 0.1, 0.3))


def test_a_full_scene_replaces_every_world_and_held_object(world):
    _apply(world, _scene([TABLE, _object("old", pose=(0.5, 0.5, 0.5))], [_attached(HELD, touch=FINGERS)]))
    assert set(world.attached()) == {"held"}
    _apply(world, _scene([_object("new", pose=(-0.5, 0.5, 0.5))], [_attached(GRASPED, touch=FINGERS)], is_diff=False, state_diff=False))
    assert set(world.obstacles()) == {"new"} and set(world.attached()) == {"grasped"}


def test_an_attached_pose_in_the_base_frame_is_converted_at_the_message_joints(world, robot):
    _apply(world, _scene(attached=[_attached(HELD, touch=FINGERS)]))
    in_link = world.attached()["held"].obstacle.pose.matrix()
    assert np.allclose(in_link[:3, 3], (0.0, 0.0, 0.19))
    world_pose = Pose.from_matrix(robot.frame_pose("panda_hand", SIDE) @ in_link)
    from_base = _object("held", frame="panda_link0", pose=world_pose.position, size=(0.04, 0.04, 0.12))
    from_base.pose = pose_to_msg(world_pose)
    with pytest.raises(InvalidInputError, match="joint positions"):
        _apply(world, _scene(attached=[_attached(from_base, touch=FINGERS)]))
    _apply(world, _scene(attached=[_attached(from_base, touch=FINGERS)], q=SIDE))
    assert np.allclose(world.attached()["held"].obstacle.pose.matrix(), in_link, atol=1e-6)
    # The joints the message leaves out come from what the node knows.
    _apply(world, _scene(attached=[_attached(from_base, touch=FINGERS)]), current_q=SIDE)
    assert np.allclose(world.attached()["held"].obstacle.pose.matrix(), in_link, atol=1e-6)


def test_a_held_object_moves_with_the_hand_and_hits_the_table(world):
    _apply(world, _scene([TABLE]))
    assert world.verify(HOME)[0]
    _apply(world, _scene(attached=[_attached(HELD, touch=FINGERS)]))
    assert not world.verify(HOME)[0], "the held box reaches into the table"
    assert world.verify(SIDE)[0], "turned away, it is over the floor"


def test_a_world_object_is_attached_by_id_where_it_is_and_detached_at_the_fk_pose(world, robot):
    crate = _object("crate", pose=(0.307, 0.0, 0.40), size=(0.05, 0.05, 0.05))
    _apply(world, _scene([crate]))
    by_id = _attached(CollisionObject(id="crate", operation=CollisionObject.ADD), touch=FINGERS)
    with pytest.raises(InvalidInputError, match="joint positions"):
        _apply(world, _scene(attached=[by_id]))
    _apply(world, _scene(attached=[by_id], q=HOME))
    assert "crate" not in world.obstacles()
    held = world.attached()["crate"]
    assert held.touch_links == frozenset(FINGERS)
    assert np.allclose(held.in_world(robot.frame_pose("panda_hand", HOME)).pose.position, (0.307, 0.0, 0.40), atol=1e-6)
    detach = _attached(CollisionObject(id="crate", operation=CollisionObject.REMOVE), link="")
    _apply(world, _scene(attached=[detach], q=SIDE))
    placed = world.obstacles()["crate"].pose.matrix()
    assert np.allclose(placed, robot.frame_pose("panda_hand", SIDE) @ held.obstacle.pose.matrix(), atol=1e-6)
    assert world.attached() == {}


def test_remove_with_an_empty_id_detaches_everything_on_that_link(world):
    tool = _object("tool", frame="panda_link8", pose=(0.16, 0.0, 0.02), size=(0.02, 0.02, 0.1))
    _apply(world, _scene(attached=[_attached(HELD, touch=FINGERS), _attached(GRASPED, touch=FINGERS), _attached(tool, link="panda_link8")]))
    every_on_hand = _attached(CollisionObject(operation=CollisionObject.REMOVE))
    _apply(world, _scene(attached=[every_on_hand], q=SIDE))
    assert set(world.attached()) == {"tool"} and {"held", "grasped"} <= set(world.obstacles())
    edits = edits_from_attached_collision_object(_attached(CollisionObject(operation=CollisionObject.REMOVE), link=""), world.scene,
                                                 world.robot, q=SIDE)
    world.apply(edits)
    assert world.attached() == {} and "tool" in world.obstacles()


def test_append_adds_shapes_to_a_held_object_and_add_takes_over_a_world_object_of_that_id(world):
    _apply(world, _scene(attached=[_attached(HELD, touch=["panda_leftfinger"])]))
    more = _object("held", CollisionObject.APPEND, frame="panda_hand", pose=(0.0, 0.0, 0.3), size=(0.02, 0.02, 0.02))
    _apply(world, _scene(attached=[_attached(more, touch=["panda_rightfinger"])]))
    held = world.attached()["held"]
    assert len(held.obstacle.primitives) == 2 and held.touch_links == frozenset(FINGERS)
    assert np.allclose(held.obstacle.shapes_in_base()[1][1].position, (0.0, 0.0, 0.3))
    _apply(world, _scene([_object("crate", pose=(0.5, 0.5, 0.5))]))
    _apply(world, _scene(attached=[_attached(_object("crate", frame="panda_hand", pose=(0.0, 0.0, 0.2)))]))
    assert "crate" not in world.obstacles() and np.allclose(world.attached()["crate"].obstacle.pose.position, (0.0, 0.0, 0.2))


@pytest.mark.parametrize("touch, clear", [(FINGERS, True), ((), False), (("panda_leftfinger",), False)])
def test_touch_links_may_touch_the_held_object(world, touch, clear):
    _apply(world, _scene(attached=[_attached(GRASPED, touch=touch)]))
    assert world.verify(HOME, include_world=False)[0] == clear
    assert world.verify(HOME)[0] == clear


def _acm(names, allowed_pairs) -> AllowedCollisionMatrix:
    pairs = {frozenset(p) for p in allowed_pairs}
    return AllowedCollisionMatrix(entry_names=list(names), entry_values=[
        AllowedCollisionEntry(enabled=[frozenset((a, b)) in pairs for b in names]) for a in names
    ])


def test_an_allowed_collision_matrix_that_repeats_the_rules_is_accepted(world, robot):
    _apply(world, _scene([TABLE], [_attached(GRASPED, touch=FINGERS)]))
    full = planning_scene_from(world.scene, robot, PlanningSceneComponents.ALLOWED_COLLISION_MATRIX).allowed_collision_matrix
    srdf_disabled = _acm(["panda_link0", "panda_link1", "table"], [("panda_link0", "panda_link1")])
    for acm in (full, srdf_disabled):
        msg = _scene()
        msg.allowed_collision_matrix = acm
        assert edits_from_planning_scene(msg, world.scene, robot) == []


def _bad_messages() -> list[tuple[str, PlanningScene, type[Exception], str]]:
    nan = _object("nan", pose=(math.nan, 0.0, 0.0))
    zero_quaternion = _object("zq")
    zero_quaternion.primitive_poses[0].orientation.w = 0.0
    plane = _object("floor", size=None)
    plane.planes, plane.plane_poses = [Plane(coef=[0.0, 0.0, 1.0, 0.0])], [_pose()]
    octomap = _scene()
    octomap.world.octomap.octomap.data = [1, 2, 3]
    octomap.world.octomap.octomap.id = "OcTree"
    padded = _scene()
    padded.link_padding = [LinkPadding(link_name="panda_link3", padding=0.02)]
    link_vs_world, srdf_pair, default_allow, recheck = _scene(), _scene(), _scene(), _scene()
    recheck.allowed_collision_matrix = _acm(["panda_link0", "panda_link1"], [])
    link_vs_world.allowed_collision_matrix = _acm(["panda_hand", "table"], [("panda_hand", "table")])
    srdf_pair.allowed_collision_matrix = _acm(["panda_link1", "panda_link5"], [("panda_link1", "panda_link5")])
    default_allow.allowed_collision_matrix = _acm(["panda_hand"], [])
    default_allow.allowed_collision_matrix.default_entry_names = ["table"]
    default_allow.allowed_collision_matrix.default_entry_values = [True]
    remove = CollisionObject.REMOVE
    return [
        ("unknown link", _scene(attached=[_attached(_object("x", frame="panda_wrist"), link="panda_wrist")]), InvalidInputError, "unknown link"),
        ("unknown touch link", _scene(attached=[_attached(GRASPED, touch=["panda_thumb"])]), InvalidInputError, "touch links"),
        ("remove unknown", _scene([_object("ghost", remove, size=None)]), UnknownObjectError, "ghost"),
        ("remove a held object", _scene([_object("held", remove, size=None)]), UnknownObjectError, "detach it first"),
        ("detach unknown", _scene(attached=[_attached(CollisionObject(id="ghost", operation=remove))], q=HOME), UnknownObjectError, "holds no"),
        ("detach from the wrong link", _scene(attached=[_attached(CollisionObject(id="held", operation=remove), link="panda_link8")], q=HOME),
         InvalidInputError, "attached to panda_hand"),
        ("detach without joints", _scene(attached=[_attached(CollisionObject(id="held", operation=remove))]), InvalidInputError, "joint positions"),
        ("attached move", _scene(attached=[_attached(_object("held", CollisionObject.MOVE, frame="panda_hand"))]), InvalidInputError, "MOVE"),
        ("attach unknown by id", _scene(attached=[_attached(CollisionObject(id="ghost"))], q=HOME), InvalidInputError, "no geometry"),
        ("NaN", _scene([nan]), InvalidInputError, "NaN"),
        ("NaN joint", _scene([TABLE], q=(math.nan,) * 7), InvalidInputError, "NaN"),
        ("zero quaternion", _scene([zero_quaternion]), InvalidInputError, "quaternion"),
        ("unknown frame", _scene([_object("box", frame="camera")]), UnknownFrameError, "camera"),
        ("plane", _scene([plane]), InvalidInputError, "planes"),
        ("octomap", octomap, InvalidInputError, "octomap"),
        ("link padding", padded, InvalidInputError, "link_padding"),
        ("robot may touch the world", link_vs_world, InvalidInputError, "allows 'panda_hand' to touch 'table'"),
        ("an SRDF-checked pair allowed", srdf_pair, InvalidInputError, "SRDF"),
        ("an SRDF-disabled pair checked", recheck, InvalidInputError, "forbids 'panda_link0' touching 'panda_link1'"),
        ("default entry allows", default_allow, InvalidInputError, "default entry"),
        ("world id held", _scene([_object("held")]), InvalidInputError, "detach it first"),
        ("full scene modifies attached", _scene(attached=[_attached(CollisionObject(id="held", operation=remove))], is_diff=False,
                                                state_diff=False, q=HOME), InvalidInputError, "is_diff is false"),
        ("all or none", _scene([_object("fine", pose=(0.5, 0.5, 0.5)), _object("ghost", remove, size=None)]), UnknownObjectError, "ghost"),
    ]


@pytest.mark.parametrize("case", range(len(_bad_messages())), ids=[c[0] for c in _bad_messages()])
def test_bad_input_is_refused_and_the_scene_stays_as_it_was(world, case):
    _apply(world, _scene([TABLE], [_attached(HELD, touch=FINGERS)]))
    before, obstacles, attached = world.scene, world.obstacles(), world.attached()
    _, msg, error, match = _bad_messages()[case]
    with pytest.raises(error, match=match):
        _apply(world, msg)
    assert world.scene is before and world.obstacles() == obstacles and world.attached() == attached


def _geometry(scene) -> tuple[dict, dict]:
    def shapes(o):
        return [(s.kind, s.dimensions) if isinstance(s, Primitive) else (s.vertices.tolist(), s.triangles.tolist())
                for s, _ in o.shapes_in_base()] + [np.round(p.matrix(), 6).tolist() for _, p in o.shapes_in_base()]
    return ({i: shapes(o) for i, o in scene.obstacles.items()},
            {i: (h.link, sorted(h.touch_links), shapes(h.obstacle)) for i, h in scene.attached.items()})


def test_scene_to_message_to_edits_gives_the_same_scene(world, robot):
    empty = planning_scene_from(world.scene, robot)
    assert empty.world.collision_objects == [] and empty.robot_state.attached_collision_objects == []
    ico = trimesh.creation.icosphere(subdivisions=1, radius=0.1)
    mesh = CollisionObject(id="ball", operation=CollisionObject.ADD, pose=_pose((0.1, -0.45, 0.5), (0.0, 0.0, 0.3827, 0.9239)))
    mesh.header.frame_id = "panda_link0"
    mesh.meshes = [Mesh(vertices=[Point(x=float(x), y=float(y), z=float(z)) for x, y, z in ico.vertices],
                        triangles=[MeshTriangle(vertex_indices=[int(v) for v in t]) for t in ico.faces])]
    mesh.mesh_poses = [_pose((0.0, 0.0, 0.05))]
    tool = _object("tool", frame="panda_link8", pose=(0.16, 0.0, 0.02), size=(0.02, 0.02, 0.1), shape_pose=(0.0, 0.01, 0.0))
    _apply(world, _scene([TABLE, mesh], [_attached(GRASPED, touch=FINGERS), _attached(tool, link="panda_link8")]))
    original = _geometry(world.scene)
    msg = planning_scene_from(world.scene, robot, q=HOME)
    assert not msg.is_diff
    world.apply([DetachObject(i, SIDE) for i in world.attached()])
    world.clear()
    _apply(world, msg)
    assert _geometry(world.scene) == original
    _apply(world, msg)  # the same full scene again: nothing changes
    assert _geometry(world.scene) == original


def test_get_planning_scene_fills_only_the_components_asked_for(world, robot):
    _apply(world, _scene([TABLE], [_attached(GRASPED, touch=FINGERS)]))
    C = PlanningSceneComponents
    names = planning_scene_from(world.scene, robot, C(components=C.WORLD_OBJECT_NAMES))
    assert [o.id for o in names.world.collision_objects] == ["table"] and not names.world.collision_objects[0].primitives
    assert names.robot_state.attached_collision_objects == [] and names.allowed_collision_matrix.entry_names == []
    geometry = planning_scene_from(world.scene, robot, C.WORLD_OBJECT_GEOMETRY)
    table = geometry.world.collision_objects[0]
    assert table.header.frame_id == "panda_link0" and list(table.primitives[0].dimensions) == [0.3, 0.3, 0.05]
    assert np.isclose(table.pose.position.z, 0.355)
    held = planning_scene_from(world.scene, robot, C.ROBOT_STATE_ATTACHED_OBJECTS).robot_state.attached_collision_objects
    assert [(a.link_name, a.object.id, a.object.header.frame_id, sorted(a.touch_links)) for a in held] == [
        ("panda_hand", "grasped", "panda_hand", FINGERS)]
    nothing = planning_scene_from(world.scene, robot, 0)
    assert nothing.world.collision_objects == [] and nothing.robot_state.attached_collision_objects == []
    assert nothing.robot_model_name == "" and nothing.link_padding == []
    state = planning_scene_from(world.scene, robot, C.ROBOT_STATE, q=HOME).robot_state
    assert list(state.joint_state.name) == JOINTS and np.allclose(state.joint_state.position, HOME)
    assert state.attached_collision_objects == []
    acm = planning_scene_from(world.scene, robot, C.ALLOWED_COLLISION_MATRIX).allowed_collision_matrix
    index = {n: i for i, n in enumerate(acm.entry_names)}
    assert acm.entry_values[index["panda_link0"]].enabled[index["panda_link1"]]  # SRDF: adjacent
    assert not acm.entry_values[index["panda_link1"]].enabled[index["panda_link5"]]
    assert acm.entry_values[index["grasped"]].enabled[index["panda_leftfinger"]]
