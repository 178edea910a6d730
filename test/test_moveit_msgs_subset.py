"""The moveit_msgs subset (moveit_msgs_subset/) as built into the venv: upstream names, fields, constants
and RIHS01 type hashes, and a GetPositionIK / ApplyPlanningScene round trip between two rclpy nodes.

Where a real moveit_msgs is installed instead (the build script then skips ours), the same checks hold
for it: that is the point of wire identity.
"""

from __future__ import annotations

import json
import os
import threading
import uuid
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")
moveit_msgs = pytest.importorskip("moveit_msgs")

from builtin_interfaces.msg import Duration  # noqa: E402
from geometry_msgs.msg import Pose, PoseStamped  # noqa: E402
from moveit_msgs import msg as mm  # noqa: E402
from moveit_msgs import srv as ms  # noqa: E402
from object_recognition_msgs.msg import ObjectType  # noqa: E402
from octomap_msgs.msg import Octomap, OctomapWithPose  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import MultiThreadedExecutor  # noqa: E402
from shape_msgs.msg import SolidPrimitive  # noqa: E402

pytestmark = pytest.mark.timeout(120)

# Fields in order, as get_fields_and_field_types() spells them, transcribed from upstream:
# - moveit_msgs: the Jazzy (2.6.x, ros2 branch) .msg/.srv files of github.com/moveit/moveit_msgs, read as
#   msg/PositionIKRequest.msg @ 1dca501f and as the definitions generated from /opt/ros/jazzy in
#   VizMini2/VizMini2 app/src/main/assets/ros_interfaces.txt @ ce5dc550 (the stored copies of some
#   moveit/moveit_msgs files are older ROS 1 revisions), and MoveItErrorCodes as the raw source embedded
#   in rosidl_generator_c's moveit_msgs/msg/detail/move_it_error_codes__description.c of a Jazzy build;
# - object_recognition_msgs/msg/ObjectType.msg (wg-perception, ros2 branch: `key`, `db`) and
#   octomap_msgs/msg/Octomap.msg, OctomapWithPose.msg (OctoMap, ros2 branch: float64 resolution), read
#   in the same generated definitions (the stored ROS 1 copies have `type` and int32 resolution).
FIELDS = {
    mm.AllowedCollisionEntry: [("enabled", "sequence<boolean>")],
    mm.AllowedCollisionMatrix: [
        ("entry_names", "sequence<string>"),
        ("entry_values", "sequence<moveit_msgs/AllowedCollisionEntry>"),
        ("default_entry_names", "sequence<string>"),
        ("default_entry_values", "sequence<boolean>"),
    ],
    mm.AttachedCollisionObject: [
        ("link_name", "string"),
        ("object", "moveit_msgs/CollisionObject"),
        ("touch_links", "sequence<string>"),
        ("detach_posture", "trajectory_msgs/JointTrajectory"),
        ("weight", "double"),
    ],
    mm.BoundingVolume: [
        ("primitives", "sequence<shape_msgs/SolidPrimitive>"),
        ("primitive_poses", "sequence<geometry_msgs/Pose>"),
        ("meshes", "sequence<shape_msgs/Mesh>"),
        ("mesh_poses", "sequence<geometry_msgs/Pose>"),
    ],
    mm.CollisionObject: [
        ("header", "std_msgs/Header"),
        ("pose", "geometry_msgs/Pose"),
        ("id", "string"),
        ("type", "object_recognition_msgs/ObjectType"),
        ("primitives", "sequence<shape_msgs/SolidPrimitive>"),
        ("primitive_poses", "sequence<geometry_msgs/Pose>"),
        ("meshes", "sequence<shape_msgs/Mesh>"),
        ("mesh_poses", "sequence<geometry_msgs/Pose>"),
        ("planes", "sequence<shape_msgs/Plane>"),
        ("plane_poses", "sequence<geometry_msgs/Pose>"),
        ("subframe_names", "sequence<string>"),
        ("subframe_poses", "sequence<geometry_msgs/Pose>"),
        ("operation", "octet"),
    ],
    mm.Constraints: [
        ("name", "string"),
        ("joint_constraints", "sequence<moveit_msgs/JointConstraint>"),
        ("position_constraints", "sequence<moveit_msgs/PositionConstraint>"),
        ("orientation_constraints", "sequence<moveit_msgs/OrientationConstraint>"),
        ("visibility_constraints", "sequence<moveit_msgs/VisibilityConstraint>"),
    ],
    mm.JointConstraint: [
        ("joint_name", "string"),
        ("position", "double"),
        ("tolerance_above", "double"),
        ("tolerance_below", "double"),
        ("weight", "double"),
    ],
    mm.LinkPadding: [("link_name", "string"), ("padding", "double")],
    mm.LinkScale: [("link_name", "string"), ("scale", "double")],
    mm.MoveItErrorCodes: [("val", "int32"), ("message", "string"), ("source", "string")],
    mm.ObjectColor: [("id", "string"), ("color", "std_msgs/ColorRGBA")],
    mm.OrientationConstraint: [
        ("header", "std_msgs/Header"),
        ("orientation", "geometry_msgs/Quaternion"),
        ("link_name", "string"),
        ("absolute_x_axis_tolerance", "double"),
        ("absolute_y_axis_tolerance", "double"),
        ("absolute_z_axis_tolerance", "double"),
        ("parameterization", "uint8"),
        ("weight", "double"),
    ],
    mm.PlanningScene: [
        ("name", "string"),
        ("robot_state", "moveit_msgs/RobotState"),
        ("robot_model_name", "string"),
        ("fixed_frame_transforms", "sequence<geometry_msgs/TransformStamped>"),
        ("allowed_collision_matrix", "moveit_msgs/AllowedCollisionMatrix"),
        ("link_padding", "sequence<moveit_msgs/LinkPadding>"),
        ("link_scale", "sequence<moveit_msgs/LinkScale>"),
        ("object_colors", "sequence<moveit_msgs/ObjectColor>"),
        ("world", "moveit_msgs/PlanningSceneWorld"),
        ("is_diff", "boolean"),
    ],
    mm.PlanningSceneComponents: [("components", "uint32")],
    mm.PlanningSceneWorld: [
        ("collision_objects", "sequence<moveit_msgs/CollisionObject>"),
        ("octomap", "octomap_msgs/OctomapWithPose"),
    ],
    mm.PositionConstraint: [
        ("header", "std_msgs/Header"),
        ("link_name", "string"),
        ("target_point_offset", "geometry_msgs/Vector3"),
        ("constraint_region", "moveit_msgs/BoundingVolume"),
        ("weight", "double"),
    ],
    mm.PositionIKRequest: [
        ("group_name", "string"),
        ("robot_state", "moveit_msgs/RobotState"),
        ("constraints", "moveit_msgs/Constraints"),
        ("avoid_collisions", "boolean"),
        ("ik_link_name", "string"),
        ("pose_stamped", "geometry_msgs/PoseStamped"),
        ("ik_link_names", "sequence<string>"),
        ("pose_stamped_vector", "sequence<geometry_msgs/PoseStamped>"),
        ("timeout", "builtin_interfaces/Duration"),
    ],
    mm.RobotState: [
        ("joint_state", "sensor_msgs/JointState"),
        ("multi_dof_joint_state", "sensor_msgs/MultiDOFJointState"),
        ("attached_collision_objects", "sequence<moveit_msgs/AttachedCollisionObject>"),
        ("is_diff", "boolean"),
    ],
    mm.VisibilityConstraint: [
        ("target_radius", "double"),
        ("target_pose", "geometry_msgs/PoseStamped"),
        ("cone_sides", "int32"),
        ("sensor_pose", "geometry_msgs/PoseStamped"),
        ("max_view_angle", "double"),
        ("max_range_angle", "double"),
        ("sensor_view_direction", "uint8"),
        ("weight", "double"),
    ],
    ms.GetPositionIK.Request: [("ik_request", "moveit_msgs/PositionIKRequest")],
    ms.GetPositionIK.Response: [("solution", "moveit_msgs/RobotState"), ("error_code", "moveit_msgs/MoveItErrorCodes")],
    ms.GetPlanningScene.Request: [("components", "moveit_msgs/PlanningSceneComponents")],
    ms.GetPlanningScene.Response: [("scene", "moveit_msgs/PlanningScene")],
    ms.ApplyPlanningScene.Request: [("scene", "moveit_msgs/PlanningScene")],
    ms.ApplyPlanningScene.Response: [("success", "boolean")],
    ObjectType: [("key", "string"), ("db", "string")],
    Octomap: [
        ("header", "std_msgs/Header"),
        ("binary", "boolean"),
        ("id", "string"),
        ("resolution", "double"),
        ("data", "sequence<int8>"),
    ],
    OctomapWithPose: [("header", "std_msgs/Header"), ("origin", "geometry_msgs/Pose"), ("octomap", "octomap_msgs/Octomap")],
}

# Constants, in upstream's order (same sources as FIELDS).
MOVEIT_ERROR_CODES = {
    "SUCCESS": 1, "UNDEFINED": 0, "FAILURE": 99999,
    "PLANNING_FAILED": -1, "INVALID_MOTION_PLAN": -2, "MOTION_PLAN_INVALIDATED_BY_ENVIRONMENT_CHANGE": -3,
    "CONTROL_FAILED": -4, "UNABLE_TO_AQUIRE_SENSOR_DATA": -5, "TIMED_OUT": -6, "PREEMPTED": -7,
    "START_STATE_IN_COLLISION": -10, "START_STATE_VIOLATES_PATH_CONSTRAINTS": -11, "START_STATE_INVALID": -26,
    "GOAL_IN_COLLISION": -12, "GOAL_VIOLATES_PATH_CONSTRAINTS": -13, "GOAL_CONSTRAINTS_VIOLATED": -14,
    "GOAL_STATE_INVALID": -27, "UNRECOGNIZED_GOAL_TYPE": -28,
    "INVALID_GROUP_NAME": -15, "INVALID_GOAL_CONSTRAINTS": -16, "INVALID_ROBOT_STATE": -17,
    "INVALID_LINK_NAME": -18, "INVALID_OBJECT_NAME": -19,
    "FRAME_TRANSFORM_FAILURE": -21, "COLLISION_CHECKING_UNAVAILABLE": -22, "ROBOT_STATE_STALE": -23,
    "SENSOR_INFO_STALE": -24, "COMMUNICATION_FAILURE": -25, "CRASH": -29, "ABORT": -30,
    "NO_IK_SOLUTION": -31,
}  # fmt: skip
CONSTANTS = {
    mm.MoveItErrorCodes: MOVEIT_ERROR_CODES,
    mm.CollisionObject: {"ADD": b"\x00", "REMOVE": b"\x01", "APPEND": b"\x02", "MOVE": b"\x03"},
    mm.OrientationConstraint: {"XYZ_EULER_ANGLES": 0, "ROTATION_VECTOR": 1},
    mm.VisibilityConstraint: {"SENSOR_Z": 0, "SENSOR_Y": 1, "SENSOR_X": 2},
    mm.PlanningSceneComponents: {
        "SCENE_SETTINGS": 1, "ROBOT_STATE": 2, "ROBOT_STATE_ATTACHED_OBJECTS": 4, "WORLD_OBJECT_NAMES": 8,
        "WORLD_OBJECT_GEOMETRY": 16, "OCTOMAP": 32, "TRANSFORMS": 64, "ALLOWED_COLLISION_MATRIX": 128,
        "LINK_PADDING_AND_SCALING": 256, "OBJECT_COLORS": 512,
    },  # fmt: skip
}

# RIHS01 type hashes of the real Jazzy packages, as published in generated code of Jazzy builds of
# moveit_msgs and of packages built against it (rosidl_generator_c `*__description.c`: the hash of
# moveit_msgs/msg/PositionIKRequest and the EXPECTED_HASH table of its references;
# moveit_task_constructor_msgs srv/GetSolution's table for the PlanningScene family;
# moveit_msgs/msg/PlanningSceneComponents' own), and for RobotState, Constraints, JointConstraint,
# MoveItErrorCodes, ObjectType, Octomap and OctomapWithPose also in a Swift ROS 2 client's Jazzy type
# hash tests. The services' hashes were not found published: they follow from the verified types and
# the field names checked above.
UPSTREAM_HASHES = {
    "moveit_msgs/msg/AllowedCollisionEntry": "eeb7cc3f1bfdb8c778aa7454ae90037c2749dab3ca0abdfe3dad2ae8723977db",
    "moveit_msgs/msg/AllowedCollisionMatrix": "ac0159eec0d99f73158c7349c9d1c01b3dc7f749d75a2ea22e74a2a1091a9b05",
    "moveit_msgs/msg/AttachedCollisionObject": "7fdfe7951a33a857f20fc42c9ed410a38d06dd0c209ac774ecea746dc487dc41",
    "moveit_msgs/msg/BoundingVolume": "00bb0df2edac637497dedf1778d8f217187c8d9d10f41dcfccc4d8578123ef13",
    "moveit_msgs/msg/CollisionObject": "74b0acd6d56be032bf4f764b2c2633f50588b5fb2bd71e97206c59052747cf7e",
    "moveit_msgs/msg/Constraints": "71718200459ae8fecdc4f2c9631215f7eba5ff686c701a32e231ba8b11b3592b",
    "moveit_msgs/msg/JointConstraint": "4996641a8e12f5b7fde07f1cec1490324e1c4035ac5fc989ce99c9600c31e30d",
    "moveit_msgs/msg/LinkPadding": "864762d9e19f758b0385427f75691374cae830495727c96405f2bad0eb20c766",
    "moveit_msgs/msg/LinkScale": "4666a0685f26365ccf4c9bfed0b14c654604fa0564be65c221d8d54fdc7a0f83",
    "moveit_msgs/msg/MoveItErrorCodes": "dcda8a9950cf6dd6ac221c2c0d2509f52f136afa0403dd19beacdf07e83e4a07",
    "moveit_msgs/msg/ObjectColor": "4f937f7b22942a9c4a6409c20255aaad1b5d9a003ae3c0edb779698be443c127",
    "moveit_msgs/msg/OrientationConstraint": "7a1917ac47886eb1fc170317952198b203bb797f07270475a7bbaf692cad2871",
    "moveit_msgs/msg/PlanningScene": "0f58540ad5eab4b9ea827d53b763c793d8cabd202b3b301fcee25afa4ce1bd80",
    "moveit_msgs/msg/PlanningSceneComponents": "76b77cb53f7a0b680d46fad6c0056d3710a74ec335dd5f361f3df62383313d69",
    "moveit_msgs/msg/PlanningSceneWorld": "e08e6a4a81ca6b6a6953ac758dadc2c949555093efea6a9a22d9accf62c2c099",
    "moveit_msgs/msg/PositionConstraint": "3758504dabfe337a1a660b29917e3405e5e858fdd6e9976edba04275396523df",
    "moveit_msgs/msg/PositionIKRequest": "200709be614f71f4d11d0bdd672785db28d27f7a10b516d9b961706a0c7f6d7d",
    "moveit_msgs/msg/RobotState": "7c516dc15713e545cb2836c5ca745fbdcfcc10de4855a41c83e6b4bf1afc3f83",
    "moveit_msgs/msg/VisibilityConstraint": "2b479935307de421623221520ee5d9ffab494af7f4b1945114fc7e4831856c75",
    "object_recognition_msgs/msg/ObjectType": "5eb3ee3976403366d7c50d7dbee8bec96b3bced1e752674a7194a35841632134",
    "octomap_msgs/msg/Octomap": "9891a19a05b70ec20aa8f45db3f8300b9ab80afff32c61c549d25087da9625b0",
    "octomap_msgs/msg/OctomapWithPose": "e65f8760aa96a2acef86b6d206175cfc78420082b6159dd3fa6ebf93f5f81979",
    # Their dependencies from common_interfaces, as the same generated tables expect them: the venv's
    # wheels must be the same distribution for the moveit hashes above to mean anything.
    "sensor_msgs/msg/JointState": "a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    "sensor_msgs/msg/MultiDOFJointState": "4d4ded702cfba7ff3ec783835c1a1425f75e53939a430ff355d1fee4b3bbc40b",
    "shape_msgs/msg/SolidPrimitive": "2802a15190aadc3f496584df4b0b4c5824d8a0b31aaef839faa75bc34dda38ac",
    "std_msgs/msg/Header": "f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01",
    "trajectory_msgs/msg/JointTrajectory": "179b33eba59d676f6d967ac71fe35e7ca2f64b2f3928f4a018cec115e213796e",
}


def type_name(cls) -> str:
    module = cls.__module__.split(".")  # e.g. moveit_msgs.msg._robot_state
    return f"{module[0]}/{module[1]}/{cls.__name__}"


def own_hashes() -> dict[str, str]:
    """Every type hash recorded in the share/<pkg>/*/*.json type descriptions of the installed packages."""
    found = {}
    for name in {n.split("/")[0] for n in UPSTREAM_HASHES}:
        module = __import__(name)
        share = Path(module.__file__).resolve().parents[4] / "share" / name  # <prefix>/lib/pythonX.Y/site-packages/<pkg>
        for path in share.glob("*/*.json"):
            for entry in json.loads(path.read_text())["type_hashes"]:
                found.setdefault(entry["type_name"], set()).add(entry["hash_string"])
    return found


@pytest.mark.parametrize("cls", list(FIELDS), ids=type_name)
def test_fields_and_types(cls):
    assert list(cls.get_fields_and_field_types().items()) == FIELDS[cls]


@pytest.mark.parametrize("cls", list(CONSTANTS), ids=type_name)
def test_constants(cls):
    meta = type(cls)
    declared = getattr(meta, f"_{meta.__name__}__constants")
    assert dict(declared) == CONSTANTS[cls]
    for name, value in CONSTANTS[cls].items():
        assert getattr(cls, name) == value and type(getattr(cls, name)) is type(value)


def test_defaults_are_upstreams():
    """Upstream declares no default values in these types: everything starts zero or empty."""
    request = mm.PositionIKRequest()
    assert request.group_name == "" and request.avoid_collisions is False and request.timeout == Duration()
    assert mm.CollisionObject().operation == b"\x00" and mm.OrientationConstraint().parameterization == 0
    assert mm.MoveItErrorCodes().val == 0 and mm.PlanningScene().is_diff is False and Octomap().resolution == 0.0


def test_type_hashes_match_the_real_jazzy_packages():
    hashes = own_hashes()
    for name, expected in UPSTREAM_HASHES.items():
        if name.split("/")[0] in ("sensor_msgs", "shape_msgs", "std_msgs", "trajectory_msgs"):
            continue  # not ours: checked below from their own share folders
        assert hashes.get(name) == {f"RIHS01_{expected}"}, name
    # Every type this subset installs is covered, services aside.
    ours = {n for n in hashes if n.split("/")[0] in ("moveit_msgs", "object_recognition_msgs", "octomap_msgs")}
    assert {n for n in ours if "/srv/" not in n} <= set(UPSTREAM_HASHES)
    assert {"moveit_msgs/srv/GetPositionIK", "moveit_msgs/srv/GetPlanningScene", "moveit_msgs/srv/ApplyPlanningScene"} <= ours


def test_common_interfaces_are_the_same_distribution():
    for name in ("sensor_msgs/msg/JointState", "sensor_msgs/msg/MultiDOFJointState", "shape_msgs/msg/SolidPrimitive",
                 "std_msgs/msg/Header", "trajectory_msgs/msg/JointTrajectory"):  # fmt: skip
        package, kind, base = name.split("/")
        module = __import__(package)
        path = Path(module.__file__).resolve().parents[4] / "share" / package / kind / f"{base}.json"
        entries = {e["type_name"]: e["hash_string"] for e in json.loads(path.read_text())["type_hashes"]}
        assert entries[name] == f"RIHS01_{UPSTREAM_HASHES[name]}", name


@pytest.fixture()
def ros_pair():
    """A server node and a client node in a private Context, spun in a daemon thread, on loopback."""
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    domain = int(os.environ.get("ROS_DOMAIN_ID") or os.getpid() % 100 + 1)
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    suffix = uuid.uuid4().hex[:8]
    server = rclpy.create_node(f"moveit_msgs_subset_server_{suffix}", context=context)
    client = rclpy.create_node(f"moveit_msgs_subset_client_{suffix}", context=context)
    executor = MultiThreadedExecutor(num_threads=2, context=context)
    executor.add_node(server)
    executor.add_node(client)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        yield server, client, suffix
    finally:
        executor.shutdown(timeout_sec=2.0)
        server.destroy_node()
        client.destroy_node()
        rclpy.try_shutdown(context=context)
        thread.join(timeout=5.0)


def call(client, srv_type, name, request):
    cli = client.create_client(srv_type, name)
    assert cli.wait_for_service(timeout_sec=20.0), f"{name} not discovered"
    future = cli.call_async(request)
    done = threading.Event()
    future.add_done_callback(lambda _: done.set())
    assert done.wait(20.0), f"{name}: no answer"
    return future.result()


@pytest.mark.node  # two rclpy nodes talking over DDS; the rest of this module is unit tests
def test_get_position_ik_and_apply_planning_scene_round_trip(ros_pair):
    server, client, suffix = ros_pair
    seen = {}

    def ik(request, response):
        seen["ik"] = request
        response.solution = request.ik_request.robot_state
        response.solution.joint_state.position = [0.1 * (i + 1) for i in range(7)]
        response.error_code.val = mm.MoveItErrorCodes.SUCCESS
        response.error_code.message = "solved"
        response.error_code.source = "test"
        return response

    def apply(request, response):
        seen["scene"] = request.scene
        response.success = True
        return response

    server.create_service(ms.GetPositionIK, f"compute_ik_{suffix}", ik)
    server.create_service(ms.ApplyPlanningScene, f"apply_planning_scene_{suffix}", apply)

    box = mm.CollisionObject(id="box", type=ObjectType(key="k", db="d"), operation=mm.CollisionObject.ADD)
    box.header.frame_id = "panda_link0"
    box.primitives = [SolidPrimitive(type=SolidPrimitive.BOX, dimensions=[0.1, 0.2, 0.3])]
    box.primitive_poses = [Pose()]
    request = ms.GetPositionIK.Request()
    ik_request = request.ik_request
    ik_request.group_name = "panda_arm"
    ik_request.avoid_collisions = True
    ik_request.ik_link_name = "panda_link8"
    ik_request.pose_stamped = PoseStamped()
    ik_request.pose_stamped.header.frame_id = "panda_link0"
    ik_request.pose_stamped.pose.position.x = 0.5
    ik_request.timeout = Duration(sec=0, nanosec=50_000_000)
    ik_request.robot_state.joint_state.name = [f"panda_joint{i}" for i in range(1, 8)]
    ik_request.robot_state.joint_state.position = [0.0] * 7
    ik_request.robot_state.attached_collision_objects = [
        mm.AttachedCollisionObject(link_name="panda_hand", object=box, touch_links=["panda_leftfinger"], weight=0.2)
    ]
    ik_request.robot_state.is_diff = True
    ik_request.constraints.joint_constraints = [
        mm.JointConstraint(joint_name="panda_joint1", position=0.0, tolerance_above=0.1, tolerance_below=0.1, weight=1.0)
    ]
    ik_request.constraints.orientation_constraints = [
        mm.OrientationConstraint(link_name="panda_link8", parameterization=mm.OrientationConstraint.ROTATION_VECTOR)
    ]

    response = call(client, ms.GetPositionIK, f"compute_ik_{suffix}", request)
    assert response.error_code.val == mm.MoveItErrorCodes.SUCCESS
    assert (response.error_code.message, response.error_code.source) == ("solved", "test")
    assert list(response.solution.joint_state.position) == pytest.approx([0.1 * (i + 1) for i in range(7)])
    assert list(response.solution.joint_state.name) == ik_request.robot_state.joint_state.name
    attached = response.solution.attached_collision_objects[0]
    assert (attached.link_name, attached.object.id, attached.object.operation) == ("panda_hand", "box", b"\x00")
    assert list(attached.object.primitives[0].dimensions) == pytest.approx([0.1, 0.2, 0.3])
    got = seen["ik"].ik_request
    assert (got.group_name, got.ik_link_name, got.avoid_collisions) == ("panda_arm", "panda_link8", True)
    assert got.timeout == Duration(sec=0, nanosec=50_000_000) and got.pose_stamped.pose.position.x == 0.5
    assert got.constraints.orientation_constraints[0].parameterization == mm.OrientationConstraint.ROTATION_VECTOR

    scene = mm.PlanningScene(is_diff=True)
    scene.world.collision_objects = [box]
    scene.world.octomap = OctomapWithPose(octomap=Octomap(binary=True, id="OcTree", resolution=0.05, data=[1, -2, 3]))
    scene.allowed_collision_matrix = mm.AllowedCollisionMatrix(
        entry_names=["box"], entry_values=[mm.AllowedCollisionEntry(enabled=[True])]
    )
    scene.link_padding = [mm.LinkPadding(link_name="panda_hand", padding=0.01)]
    scene.object_colors = [mm.ObjectColor(id="box")]
    answer = call(client, ms.ApplyPlanningScene, f"apply_planning_scene_{suffix}", ms.ApplyPlanningScene.Request(scene=scene))
    assert answer.success
    got = seen["scene"]
    assert got.is_diff and got.world.collision_objects[0].id == "box"
    assert (got.world.collision_objects[0].type.key, got.world.collision_objects[0].type.db) == ("k", "d")
    assert list(got.world.octomap.octomap.data) == [1, -2, 3] and got.world.octomap.octomap.resolution == 0.05
    assert list(got.allowed_collision_matrix.entry_values[0].enabled) == [True]
    assert got.link_padding[0].padding == 0.01
