"""A MoveIt-style client against `ik_server`: only moveit_msgs (and common_interfaces) on the wire.

`MoveItStyleClient` imports nothing from mace_ros: it is what a planner written against MoveIt sends
(pymoveit2's compute_ik, a planning-scene diff with a box and an object held by the hand,
get/apply_planning_scene). Every answer is judged by the independent oracle (Pinocchio + Coal) in the
scene the test sent, held object included.
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
from geometry_msgs.msg import Pose, PoseStamped
from moveit_msgs.msg import (
    AllowedCollisionEntry,
    AttachedCollisionObject,
    CollisionObject,
    JointConstraint,
    MoveItErrorCodes,
    PlanningScene,
    PlanningSceneComponents,
)
from moveit_msgs.srv import ApplyPlanningScene, GetPlanningScene, GetPositionIK
from rclpy.qos import QoSProfile, ReliabilityPolicy
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import JointState
from shape_msgs.msg import SolidPrimitive

from mace_ros.world.robot import RobotSpec
from bench.oracle import Oracle
from bench.server import ServerProcess
from mace_ros.ros.client import SpinningNode
from mace_ros.world.shapes import AttachedObject, Obstacle, Primitive
from mace_ros.world.shapes import Pose as CorePose

pytestmark = [pytest.mark.node, pytest.mark.timeout(300)]
JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
HOME = list(RobotSpec.from_yaml().ready)  # the SRDF's ready pose
DOWN = (1.0, 0.0, 0.0, 0.0)  # panda_hand pointing down (x, y, z, w)
FINGERS = ["panda_leftfinger", "panda_rightfinger"]
TABLE = dict(id="table", size=(0.6, 0.8, 0.2), position=(0.55, 0.0, 0.1))  # top at z = 0.2
ROD = dict(id="rod", size=(0.03, 0.03, 0.2), position=(0.0, 0.0, 0.15))  # in panda_hand's frame: 5-25 cm past the flange
# Hand pointing down with its origin 15 cm above the table top: the fingers (10 cm) clear it, a held rod does not.
OVER_TABLE = (0.5, 0.1, 0.35)


class MoveItStyleClient(SpinningNode):
    """The calls a MoveIt-based system makes, with moveit_msgs types only."""

    def __init__(self):
        super().__init__("moveit_style_client")
        self.ik = self.node.create_client(GetPositionIK, "/compute_ik")
        self.get_scene = self.node.create_client(GetPlanningScene, "/get_planning_scene")
        self.apply_scene = self.node.create_client(ApplyPlanningScene, "/apply_planning_scene")
        self.scene_pub = self.node.create_publisher(PlanningScene, "/planning_scene", QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        for client in (self.ik, self.get_scene, self.apply_scene):
            assert client.wait_for_service(timeout_sec=90)
        wait_for(lambda: self.scene_pub.get_subscription_count() > 0, timeout=30, what="the node subscribed to /planning_scene")

    def compute_ik(self, position, orientation=DOWN, timeout_s: float = 0.5, seed=HOME) -> GetPositionIK.Response:
        """As pymoveit2's MoveIt2.compute_ik builds it."""
        request = GetPositionIK.Request()
        request.ik_request.group_name = "panda_arm"
        request.ik_request.robot_state.joint_state = JointState(name=JOINTS, position=[float(v) for v in seed])
        request.ik_request.avoid_collisions = True
        request.ik_request.pose_stamped = pose_stamped(position, orientation)
        request.ik_request.timeout.nanosec = int(timeout_s * 1e9)
        return self.call(self.ik, request)

    def scene(self, components: int) -> PlanningScene:
        return self.call(self.get_scene, GetPlanningScene.Request(components=PlanningSceneComponents(components=components))).scene

    def apply(self, scene: PlanningScene) -> bool:
        return self.call(self.apply_scene, ApplyPlanningScene.Request(scene=scene)).success



def wait_for(predicate, timeout: float = 10.0, what: str = "condition") -> None:
    """Poll `predicate` until it holds (a condition wait, not a latency bound: the timeout is generous)."""
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"{what} not reached in {timeout} s"
        time.sleep(0.02)


def pose_stamped(position, orientation, frame: str = "panda_link0") -> PoseStamped:
    msg = PoseStamped()
    msg.header.frame_id = frame
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = map(float, position)
    msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z, msg.pose.orientation.w = map(float, orientation)
    return msg


def box(id: str, size, position, frame: str = "panda_link0", operation: bytes = CollisionObject.ADD) -> CollisionObject:
    msg = CollisionObject(id=id, operation=operation)
    msg.header.frame_id = frame
    msg.pose.orientation.w = 1.0
    msg.primitives = [SolidPrimitive(type=SolidPrimitive.BOX, dimensions=list(size))]
    primitive_pose = Pose()
    primitive_pose.orientation.w = 1.0
    msg.primitive_poses = [primitive_pose]
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = map(float, position)
    return msg


def diff(world=(), attached=(), joints=None) -> PlanningScene:
    scene = PlanningScene(is_diff=True)
    scene.robot_state.is_diff = True
    scene.world.collision_objects = list(world)
    scene.robot_state.attached_collision_objects = list(attached)
    if joints is not None:
        scene.robot_state.joint_state = JointState(name=JOINTS, position=[float(v) for v in joints])
    return scene


def held_rod(operation: bytes = CollisionObject.ADD) -> AttachedCollisionObject:
    attached = AttachedCollisionObject(link_name="panda_hand", touch_links=FINGERS)
    attached.object = box(ROD["id"], ROD["size"], ROD["position"], frame="panda_hand", operation=operation)
    return attached


def core_box(spec: dict) -> Obstacle:
    return Obstacle(spec["id"], CorePose(spec["position"]), (Primitive("box", spec["size"]),))


def answer_q(response) -> np.ndarray:
    js = response.solution.joint_state
    assert list(js.name) == JOINTS
    return np.array(js.position)


@pytest.fixture(scope="module")
def server():
    proc = ServerProcess(["--ros-args", "-p", "default_timeout:=0.3"])
    client = MoveItStyleClient()
    yield proc, client
    client.close()
    proc.stop()


@pytest.fixture()
def client(server):
    proc, client = server
    full = PlanningScene(is_diff=False)  # an empty full scene: no world objects, nothing held
    full.robot_state.joint_state = JointState(name=JOINTS, position=HOME)
    assert client.apply(full)
    yield client
    assert proc.alive(), "the node died"


def test_compute_ik_is_moveit_msgs_get_position_ik(client):
    r = client.compute_ik(OVER_TABLE)
    assert r.error_code.val == MoveItErrorCodes.SUCCESS, r.error_code.message
    assert Oracle().valid_pose_one(answer_q(r), OVER_TABLE, DOWN)
    assert r.error_code.source == "mace_ik_server"


def test_planning_scene_diff_with_a_box_and_a_held_object(client):
    """The held rod makes the pose over the table impossible; detached, the pose is possible again and
    the rod lies in the world where the hand left it."""
    client.scene_pub.publish(diff(world=[box(**TABLE)]))
    oracle_table = Oracle([core_box(TABLE)])
    wait_for(lambda: "table" in [o.id for o in client.scene(PlanningSceneComponents.WORLD_OBJECT_NAMES).world.collision_objects],
             what="the planning_scene diff applied")
    r = client.compute_ik(OVER_TABLE)
    assert r.error_code.val == MoveItErrorCodes.SUCCESS, r.error_code.message
    assert oracle_table.valid_pose_one(answer_q(r), OVER_TABLE, DOWN)

    client.scene_pub.publish(diff(attached=[held_rod()]))
    wait_for(lambda: client.scene(PlanningSceneComponents.ROBOT_STATE_ATTACHED_OBJECTS).robot_state.attached_collision_objects,
             what="the attached object applied")
    held = client.scene(PlanningSceneComponents.ROBOT_STATE_ATTACHED_OBJECTS).robot_state.attached_collision_objects
    assert [(a.object.id, a.link_name, sorted(a.touch_links)) for a in held] == [("rod", "panda_hand", FINGERS)]
    r = client.compute_ik(OVER_TABLE, timeout_s=0.5)
    assert r.error_code.val == MoveItErrorCodes.NO_IK_SOLUTION, r.error_code.message  # the rod would be in the table
    # Elsewhere, answers keep the rod out of the table too.
    oracle_held = Oracle([core_box(TABLE)], attached=[AttachedObject("panda_hand", core_box(ROD), frozenset(FINGERS))])
    high = (0.5, 0.1, 0.5)
    r = client.compute_ik(high, timeout_s=0.5)
    assert r.error_code.val == MoveItErrorCodes.SUCCESS, r.error_code.message
    assert oracle_held.valid_pose_one(answer_q(r), high, DOWN)

    # Detach at HOME: the rod goes back to the world where the hand holds it there.
    assert client.apply(diff(attached=[held_rod(CollisionObject.REMOVE)], joints=HOME))
    scene = client.scene(PlanningSceneComponents.WORLD_OBJECT_GEOMETRY | PlanningSceneComponents.ROBOT_STATE_ATTACHED_OBJECTS)
    assert not scene.robot_state.attached_collision_objects
    rod = next(o for o in scene.world.collision_objects if o.id == "rod")
    hand = Oracle().tip_pose(HOME)
    expected = hand[:3, :3] @ np.array(ROD["position"]) + hand[:3, 3]
    placed = np.array([rod.pose.position.x, rod.pose.position.y, rod.pose.position.z])
    shape = np.array([rod.primitive_poses[0].position.x, rod.primitive_poses[0].position.y, rod.primitive_poses[0].position.z])
    # The primitive's centre in the base frame, whatever split between object pose and primitive pose.
    o = rod.pose.orientation
    centre = placed + Rotation.from_quat([o.x, o.y, o.z, o.w]).apply(shape)
    assert centre == pytest.approx(expected, abs=1e-4)
    r = client.compute_ik(OVER_TABLE)
    assert r.error_code.val == MoveItErrorCodes.SUCCESS, r.error_code.message


def test_apply_planning_scene_is_in_effect_for_the_next_request(client):
    inside = (0.5, 0.1, 0.4)
    assert client.apply(diff(world=[box("crate", (0.2, 0.2, 0.2), inside)]))
    r = client.compute_ik(inside)
    assert r.error_code.val == MoveItErrorCodes.NO_IK_SOLUTION and "inside obstacle 'crate'" in r.error_code.message
    assert client.apply(diff(world=[box("crate", (0.2, 0.2, 0.2), inside, operation=CollisionObject.REMOVE)]))
    assert client.compute_ik(inside).error_code.val == MoveItErrorCodes.SUCCESS


@pytest.mark.parametrize("bad", ["unknown link", "remove unknown", "nan pose", "octomap", "lets the hand touch the table"])
def test_bad_scene_input_changes_nothing(client, bad):
    assert client.apply(diff(world=[box(**TABLE)]))
    before = client.scene(PlanningSceneComponents.WORLD_OBJECT_GEOMETRY | PlanningSceneComponents.ROBOT_STATE_ATTACHED_OBJECTS)
    crate = box("crate", (0.1, 0.1, 0.1), (-0.4, 0.4, 0.3))  # a good object beside the bad one: it must not land either
    if bad == "unknown link":
        rod = held_rod()
        rod.link_name = "panda_tail"
        msg = diff(world=[crate], attached=[rod], joints=HOME)
    elif bad == "remove unknown":
        msg = diff(world=[crate, box("ghost", (0.1, 0.1, 0.1), (0.0, 0.0, 0.0), operation=CollisionObject.REMOVE)])
    elif bad == "nan pose":
        broken = box("broken", (0.1, 0.1, 0.1), (float("nan"), 0.0, 0.5))
        msg = diff(world=[crate, broken])
    elif bad == "octomap":
        msg = diff(world=[crate])
        msg.world.octomap.octomap.data = [1, 2, 3]
        msg.world.octomap.octomap.id = "OcTree"
    else:
        msg = diff(world=[crate])
        msg.allowed_collision_matrix.entry_names = ["panda_hand", "table"]
        msg.allowed_collision_matrix.entry_values = [AllowedCollisionEntry(enabled=[False, True]), AllowedCollisionEntry(enabled=[True, False])]
    assert not client.apply(msg)  # MoveIt's answer: success false
    client.scene_pub.publish(msg)  # and over the topic: logged, nothing applied
    # A good diff after it on the same topic (reliable, in order): once the sentinel is in the scene,
    # the bad message was handled before it, and it left nothing behind.
    client.scene_pub.publish(diff(world=[box("sentinel", (0.05, 0.05, 0.05), (-0.6, 0.6, 1.0))]))
    wait_for(lambda: "sentinel" in [o.id for o in client.scene(PlanningSceneComponents.WORLD_OBJECT_NAMES).world.collision_objects])
    after = client.scene(PlanningSceneComponents.WORLD_OBJECT_GEOMETRY | PlanningSceneComponents.ROBOT_STATE_ATTACHED_OBJECTS)
    assert [o.id for o in before.world.collision_objects] == ["table"]
    assert sorted(o.id for o in after.world.collision_objects) == ["sentinel", "table"]
    assert not after.robot_state.attached_collision_objects
    assert client.compute_ik(OVER_TABLE).error_code.val == MoveItErrorCodes.SUCCESS


def test_unsupported_request_parts_are_refused_not_ignored(client):
    request = GetPositionIK.Request()
    request.ik_request.group_name = "panda_arm"
    request.ik_request.pose_stamped = pose_stamped(OVER_TABLE, DOWN)
    request.ik_request.robot_state.attached_collision_objects = [held_rod()]
    r = client.call(client.ik, request)
    assert r.error_code.val == MoveItErrorCodes.INVALID_ROBOT_STATE and "attached" in r.error_code.message
    request.ik_request.robot_state.attached_collision_objects = []
    request.ik_request.constraints.joint_constraints = [JointConstraint(joint_name="panda_joint1", position=0.0, tolerance_above=0.1,
                                                                        tolerance_below=0.1, weight=1.0)]
    r = client.call(client.ik, request)
    assert r.error_code.val == MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS and "constraints" in r.error_code.message


class FakeMoveGroup(SpinningNode):
    """What the node sees of a move_group: get_planning_scene and monitored_planning_scene."""

    def __init__(self, world: list[CollisionObject]):
        super().__init__("move_group")
        self.world = world
        self.node.create_service(GetPlanningScene, "/get_planning_scene", self._get)
        self.monitored = self.node.create_publisher(PlanningScene, "/monitored_planning_scene", QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))

    def _get(self, request, response):
        response.scene.is_diff = False
        response.scene.world.collision_objects = list(self.world)
        return response


def test_following_a_move_group():
    """follow_move_group: the start-up scene comes from move_group's get_planning_scene, later changes from
    its monitored_planning_scene, and the node offers no planning-scene services of its own."""
    inside = (0.5, 0.1, 0.4)
    # A domain of its own (ServerProcess sets this process's too): the module's server is up, with the same node name.
    domain = (int(os.environ.get("ROS_DOMAIN_ID", "0")) + 49) % 100 + 1
    proc = ServerProcess(["--ros-args", "-p", "follow_move_group:=true"], domain_id=domain)
    move_group = FakeMoveGroup([box("crate", (0.2, 0.2, 0.2), inside)])
    try:
        planner = SpinningNode("planner")
        ik = planner.node.create_client(GetPositionIK, "/compute_ik")
        assert ik.wait_for_service(timeout_sec=90)
        request = GetPositionIK.Request()
        request.ik_request.group_name = "panda_arm"
        request.ik_request.avoid_collisions = True
        request.ik_request.pose_stamped = pose_stamped(inside, DOWN)
        request.ik_request.timeout.nanosec = 300_000_000

        def ask():
            return planner.call(ik, request, timeout=10).error_code

        wait_for(lambda: "inside obstacle 'crate'" in ask().message, timeout=30, what="move_group's scene fetched")
        services = dict(planner.node.get_service_names_and_types_by_node("mace_ik_server", "/"))
        assert "/get_planning_scene" not in services and "/apply_planning_scene" not in services
        remove = PlanningScene(is_diff=True)
        remove.world.collision_objects = [box("crate", (0.2, 0.2, 0.2), inside, operation=CollisionObject.REMOVE)]
        move_group.monitored.publish(remove)
        wait_for(lambda: ask().val == MoveItErrorCodes.SUCCESS, timeout=30, what="monitored_planning_scene followed")
        planner.close()
    finally:
        log = proc.stop()
        move_group.close()
    assert "took move_group's scene" in log
