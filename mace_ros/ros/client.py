"""A small synchronous client of `ik_server`, for scripts, benchmarks, tests and `mace-ros call`.

It owns a private rclpy Context and spins its node in a background thread, so several clients can
live in one process and none touches the global context.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence

import rclpy
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import Point, PointStamped, Pose, Quaternion
from rclpy.context import Context
from rclpy.exceptions import InvalidHandle
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from shape_msgs.msg import SolidPrimitive
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from mace_ros.ros.action_client import LockedActionClient
from mace_ros.ros.response_loop import ResponseLoop
from mace_ros_interfaces.action import Tune, TuneScene
from mace_ros_interfaces.msg import IKSolutions
from mace_ros_interfaces.srv import ApplyCollisionObjects, GetPositionIKBatch, SampleIK
from moveit_msgs.msg import CollisionObject, PlanningScene, PlanningSceneComponents, PositionIKRequest
from moveit_msgs.srv import ApplyPlanningScene, GetPlanningScene, GetPositionIK


def _quaternion(xyzw: Sequence[float]) -> Quaternion:
    return Quaternion(x=float(xyzw[0]), y=float(xyzw[1]), z=float(xyzw[2]), w=float(xyzw[3]))


def duration(seconds: float) -> Duration:
    sec = int(seconds // 1)
    return Duration(sec=sec, nanosec=int(round((seconds - sec) * 1e9)))


def box_object(object_id: str, size: Sequence[float], position: Sequence[float], operation: bytes = CollisionObject.ADD,
               frame_id: str = "") -> CollisionObject:
    """A CollisionObject holding one box (full sizes) at `position`."""
    msg = CollisionObject(id=object_id, operation=operation)
    msg.header.frame_id = frame_id
    msg.pose.position = Point(x=float(position[0]), y=float(position[1]), z=float(position[2]))
    msg.pose.orientation.w = 1.0
    if operation in (CollisionObject.ADD, CollisionObject.APPEND):
        msg.primitives = [SolidPrimitive(type=SolidPrimitive.BOX, dimensions=[float(v) for v in size])]
        pose = Pose()
        pose.orientation.w = 1.0
        msg.primitive_poses = [pose]
    return msg


class SpinningNode:
    """A node in a context of its own, spun in the background, for callers that block on its
    service calls from their own threads (benchmarks, tests, scripts)."""

    def __init__(self, name: str):
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = Node(name, context=self.context)
        self.executor = MultiThreadedExecutor(num_threads=2, context=self.context)
        self.executor.add_node(self.node)
        self._closing = threading.Event()
        self._spin = threading.Thread(target=self._spin_until_closed, daemon=True)
        self._spin.start()

    def _spin_until_closed(self) -> None:
        """`executor.spin()`, except that an entity destroyed from another thread while the executor
        built its wait set (rclpy raises InvalidHandle there: ros2/rclpy#1142, #1206, #1355) costs that
        one wait, not the thread: the thread's death had left every later call of this node unanswered."""
        while not self._closing.is_set() and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.2)
            except InvalidHandle:
                continue

    def call(self, client, request, timeout: float = 30.0):
        future = client.call_async(request)
        done = threading.Event()
        future.add_done_callback(lambda _: done.set())
        if not done.wait(timeout):
            client.remove_pending_request(future)
            raise TimeoutError(f"no answer from {client.srv_name} in {timeout} s")
        return future.result()

    def close(self) -> None:
        self._closing.set()
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self._spin.join(timeout=5)


def compute_ik_request(position: Sequence[float], timeout: float = 0.0, frame_id: str = "",
                       orientation: Sequence[float] = (0.0, 0.0, 0.0, 1.0), **fields) -> GetPositionIK.Request:
    """A GetPositionIK request for a pose (quaternion x, y, z, w), as `IKClient.compute_ik` and load
    generators send it; `fields`: group_name, avoid_collisions, ik_link_name, timeout_msg, seed (names, values)."""
    request = GetPositionIK.Request()
    ik = request.ik_request
    ik.group_name = fields.pop("group_name", "")
    ik.avoid_collisions = fields.pop("avoid_collisions", True)
    ik.ik_link_name = fields.pop("ik_link_name", "")
    ik.pose_stamped.header.frame_id = frame_id
    ik.pose_stamped.pose.position = Point(x=float(position[0]), y=float(position[1]), z=float(position[2]))
    ik.pose_stamped.pose.orientation = _quaternion(orientation)
    ik.timeout = fields.pop("timeout_msg", duration(timeout))
    seed = fields.pop("seed", None)
    if seed is not None:
        ik.robot_state.joint_state.name, ik.robot_state.joint_state.position = list(seed[0]), [float(v) for v in seed[1]]
    assert not fields, f"unknown fields {fields}"
    return request


def batch_request(positions: Sequence[Sequence[float]], timeout: float = 0.0, frame_id: str = "",
                  orientations: Sequence[Sequence[float]] | None = None, avoid_collisions: bool = True) -> GetPositionIKBatch.Request:
    """A `~/compute_ik_batch` request: one PositionIKRequest per position (quaternion x, y, z, w from
    `orientations`; identity without), one budget for all."""
    request = GetPositionIKBatch.Request(timeout=duration(timeout))
    for k, position in enumerate(positions):
        ik = PositionIKRequest(avoid_collisions=avoid_collisions)
        ik.pose_stamped.header.frame_id = frame_id
        ik.pose_stamped.pose.position = Point(x=float(position[0]), y=float(position[1]), z=float(position[2]))
        ik.pose_stamped.pose.orientation = _quaternion(orientations[k] if orientations is not None else (0.0, 0.0, 0.0, 1.0))
        request.ik_requests.append(ik)
    return request


class IKClient(SpinningNode):
    """The node's services and actions as blocking calls. A `frame_id` of "" is the robot's base
    frame and an empty group name is the server's group, so nothing here names a robot."""

    def __init__(self, server: str = "mace_ik_server", timeout: float = 30.0):
        super().__init__("mace_ik_client")
        self.server = server
        prefix = f"/{server}"
        # The IK calls' responses are taken by a thread of their own, not this node's executor (`ResponseLoop`).
        self.ik_responses = ResponseLoop(self.context, "mace_ik_client_requests")
        self.compute_ik_client = self.ik_responses.create_client(GetPositionIK, "/compute_ik")
        self.sample_ik_client = self.ik_responses.create_client(SampleIK, f"{prefix}/sample_ik")
        self.batch_client = self.ik_responses.create_client(GetPositionIKBatch, f"{prefix}/compute_ik_batch")
        self.ik_responses.start()
        self.apply_client = self.node.create_client(ApplyCollisionObjects, f"{prefix}/apply_collision_objects")
        self.clear_client = self.node.create_client(Trigger, f"{prefix}/clear_scene")
        self.tune_client = LockedActionClient(self.node, Tune, f"{prefix}/tune")
        self.tune_scene_client = LockedActionClient(self.node, TuneScene, f"{prefix}/tune_scene")
        self.get_scene_client = self.node.create_client(GetPlanningScene, "/get_planning_scene")
        self.apply_scene_client = self.node.create_client(ApplyPlanningScene, "/apply_planning_scene")
        self.scene_pub = self.node.create_publisher(PlanningScene, "/planning_scene", QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.collision_pub = self.node.create_publisher(CollisionObject, "/collision_object", QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        self.goal_pub = self.node.create_publisher(PointStamped, f"{prefix}/goal", 10)
        self.solutions: list[IKSolutions] = []
        self.node.create_subscription(IKSolutions, f"{prefix}/solutions", self.solutions.append, latched)
        self.wait_ready(timeout)

    def close(self) -> None:
        self.ik_responses.stop()
        super().close()

    def wait_ready(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        for client in (self.compute_ik_client, self.sample_ik_client, self.batch_client, self.apply_client, self.clear_client):
            if not client.wait_for_service(timeout_sec=max(0.1, deadline - time.monotonic())):
                raise TimeoutError(f"service {client.srv_name} not available after {timeout} s")
        if not self.tune_client.wait_for_server(timeout_sec=max(0.1, deadline - time.monotonic())):
            raise TimeoutError("tune action server not available")

    # ---- convenience wrappers ----------------------------------------------------------------
    def compute_ik(self, position: Sequence[float], timeout: float = 0.0, frame_id: str = "",
                   orientation: Sequence[float] = (0.0, 0.0, 0.0, 1.0), **fields) -> GetPositionIK.Response:
        """MoveIt's compute_ik for a pose: `orientation` is a quaternion (x, y, z, w); a server with
        `position_only_ik` ignores it."""
        return self.call(self.compute_ik_client, compute_ik_request(position, timeout, frame_id, orientation, **fields))

    def compute_ik_batch(self, positions: Sequence[Sequence[float]], timeout: float = 0.0, frame_id: str = "",
                         orientations: Sequence[Sequence[float]] | None = None, avoid_collisions: bool = True,
                         call_timeout: float = 60.0) -> GetPositionIKBatch.Response:
        """`~/compute_ik_batch`: one PositionIKRequest per position (with its quaternion x, y, z, w from
        `orientations`; identity without), one budget for all."""
        return self.call_batch(batch_request(positions, timeout, frame_id, orientations, avoid_collisions), call_timeout)

    def call_batch(self, request: GetPositionIKBatch.Request, call_timeout: float = 60.0) -> GetPositionIKBatch.Response:
        """`~/compute_ik_batch` with a request built beforehand (`batch_request`): the call alone."""
        return self.call(self.batch_client, request, timeout=call_timeout)

    def sample_ik(self, position: Sequence[float], num_solutions: int = 8, timeout: float = 0.0, use_tuned: bool = True,
                  avoid_collisions: bool = True, frame_id: str = "",
                  orientation: Sequence[float] | None = None) -> SampleIK.Response:
        """Many answers for a position or, with `orientation` (x, y, z, w), for the full pose."""
        request = SampleIK.Request(num_solutions=num_solutions, avoid_collisions=avoid_collisions, use_tuned=use_tuned,
                                   timeout=duration(timeout), full_pose=orientation is not None)
        if orientation is not None:
            request.orientation = _quaternion(orientation)
        request.target.header.frame_id = frame_id
        request.target.point = Point(x=float(position[0]), y=float(position[1]), z=float(position[2]))
        return self.call(self.sample_ik_client, request)

    def apply(self, objects: Sequence[CollisionObject]) -> ApplyCollisionObjects.Response:
        return self.call(self.apply_client, ApplyCollisionObjects.Request(objects=list(objects)))

    def apply_planning_scene(self, scene: PlanningScene) -> bool:
        return self.call(self.apply_scene_client, ApplyPlanningScene.Request(scene=scene)).success

    def planning_scene(self, components: int) -> PlanningScene:
        request = GetPlanningScene.Request(components=PlanningSceneComponents(components=components))
        return self.call(self.get_scene_client, request).scene

    def watch_markers(self, callback) -> None:
        """`callback(MarkerArray)` for each of the server's `~/markers` (published on every scene change)."""
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.node.create_subscription(MarkerArray, f"/{self.server}/markers", callback, latched)

    def clear(self) -> Trigger.Response:
        return self.call(self.clear_client, Trigger.Request())

    def scene_version(self) -> int:
        """An empty apply changes nothing and returns the current version."""
        return self.apply([]).scene_version

    def send_tune(self, position: Sequence[float], time_budget: float = 0.0, max_iterations: int = 0, target_success_rate: float = 0.0,
                  feedback: list | None = None, frame_id: str = "", timeout: float = 30.0,
                  orientation: Sequence[float] | None = None):
        """Send a tune goal (for the full pose with `orientation`) and return its goal handle once the
        server has accepted or rejected it."""
        goal = Tune.Goal(max_iterations=max_iterations, time_budget=duration(time_budget), target_success_rate=target_success_rate,
                         full_pose=orientation is not None)
        if orientation is not None:
            goal.orientation = _quaternion(orientation)
        goal.target.header.frame_id = frame_id
        goal.target.point = Point(x=float(position[0]), y=float(position[1]), z=float(position[2]))
        sent = self.tune_client.send_goal_async(goal, feedback_callback=(lambda m: feedback.append(m.feedback)) if feedback is not None else None)
        return self.wait(sent, timeout)

    def tune(self, position: Sequence[float], time_budget: float = 0.0, max_iterations: int = 0, target_success_rate: float = 0.0,
             feedback: list | None = None, cancel_after: float | None = None, frame_id: str = "", timeout: float = 120.0,
             orientation: Sequence[float] | None = None):
        """Send a tune goal and wait: returns (accepted, status, result)."""
        handle = self.send_tune(position, time_budget, max_iterations, target_success_rate, feedback, frame_id, timeout, orientation)
        return self._outcome(handle, cancel_after, timeout)

    def _outcome(self, handle, cancel_after: float | None, timeout: float):
        """(accepted, status, result) of a sent goal, cancelled `cancel_after` s after it was accepted."""
        if not handle.accepted:
            return False, None, None
        if cancel_after is not None:
            time.sleep(cancel_after)
            self.wait(handle.cancel_goal_async(), timeout)
        outcome = self.wait(handle.get_result_async(), timeout)
        return True, outcome.status, outcome.result

    def tune_scene(self, region_min: Sequence[float] = (0.0, 0.0, 0.0), region_max: Sequence[float] = (0.0, 0.0, 0.0),
                   time_budget: float = 0.0, full_pose: bool = False, feedback: list | None = None, cancel_after: float | None = None,
                   timeout: float = 600.0):
        """Send a ~/tune_scene goal (min == max: the default region) and wait: returns (accepted, status, result)."""
        goal = TuneScene.Goal(full_pose=full_pose, time_budget=duration(time_budget))
        goal.region_min = Point(x=float(region_min[0]), y=float(region_min[1]), z=float(region_min[2]))
        goal.region_max = Point(x=float(region_max[0]), y=float(region_max[1]), z=float(region_max[2]))
        if not self.tune_scene_client.wait_for_server(timeout_sec=10.0):
            raise TimeoutError("tune_scene action server not available")
        sent = self.tune_scene_client.send_goal_async(
            goal, feedback_callback=(lambda m: feedback.append(m.feedback)) if feedback is not None else None)
        return self._outcome(self.wait(sent, timeout), cancel_after, timeout)

    @staticmethod
    def wait(future, timeout: float):
        done = threading.Event()
        future.add_done_callback(lambda _: done.set())
        if not done.wait(timeout):
            raise TimeoutError("no answer in time")
        return future.result()


def scene_objects(obstacles) -> list[CollisionObject]:
    """Core obstacles (boxes, spheres, cylinders, cones) as ADD CollisionObjects, one per obstacle."""
    kinds = {"box": SolidPrimitive.BOX, "sphere": SolidPrimitive.SPHERE, "cylinder": SolidPrimitive.CYLINDER, "cone": SolidPrimitive.CONE}
    messages = []
    for obstacle in obstacles:
        msg = CollisionObject(id=obstacle.id, operation=CollisionObject.ADD)
        msg.header.frame_id = ""
        msg.pose = _pose(obstacle.pose)
        msg.primitives = [SolidPrimitive(type=kinds[p.kind], dimensions=list(p.dimensions)) for p in obstacle.primitives]
        msg.primitive_poses = [_pose(p.pose) for p in obstacle.primitives]
        messages.append(msg)
    return messages


def _pose(pose) -> Pose:
    msg = Pose()
    msg.position = Point(x=pose.position[0], y=pose.position[1], z=pose.position[2])
    msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = pose.orientation
    return msg
