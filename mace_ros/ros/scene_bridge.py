"""The planning scene over ROS: MoveIt's scene topics and services into the service's edits, and the
published scene back out. Edits run in one mutually exclusive callback group (each is planned against
the latest scene), taken at once however many IK requests wait."""

from __future__ import annotations

import math
from collections.abc import Callable

from moveit_msgs.msg import AttachedCollisionObject, CollisionObject, PlanningScene, PlanningSceneComponents
from moveit_msgs.srv import ApplyPlanningScene, GetPlanningScene
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from mace_ros.errors import MaceError
from mace_ros.ros.planning_scene import (
    ALL_COMPONENTS,
    edits_from_attached_collision_object,
    edits_from_planning_scene,
    planning_scene_from,
    world_diff,
)
from mace_ros.service.ik_service import IKService
from mace_ros_interfaces.srv import ApplyCollisionObjects

FrameToBase = Callable[[str], tuple[float, float, float]]


class SceneBridge:
    """Standalone, planners send diffs on `planning_scene` (as to move_group) and this node serves
    get/apply_planning_scene; following a move_group (`follow`), its `monitored_planning_scene` is the
    truth and its services are its own (the scene is fetched from it once at start)."""

    def __init__(self, node: Node, service: IKService, frame_to_base: FrameToBase, follow: bool):
        self.node, self.service, self.robot, self.frame_to_base = node, service, service.robot, frame_to_base
        self.rejected_messages = 0
        self.current_q: tuple[float, ...] | None = None  # the arm's joints from joint_states, for attach/detach
        self._scene_messages = 0  # PlanningScene messages applied from the topic
        edits = MutuallyExclusiveCallbackGroup()
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
        node.create_subscription(CollisionObject, "collision_object", self._on_collision_object, qos, callback_group=edits)
        node.create_subscription(AttachedCollisionObject, "attached_collision_object", self._on_attached_object, qos, callback_group=edits)
        node.create_subscription(PlanningScene, "monitored_planning_scene" if follow else "planning_scene", self._on_planning_scene,
                                 qos, callback_group=edits)
        node.create_subscription(JointState, "joint_states", self._on_joint_states, 10, callback_group=MutuallyExclusiveCallbackGroup())
        if follow:
            self._fetch_client = node.create_client(GetPlanningScene, "get_planning_scene", callback_group=edits)
            self._fetch_timer = node.create_timer(0.5, self._fetch_scene, callback_group=edits)
        else:
            # Reads take one published (immutable) scene: they never wait for, nor hold up, an edit.
            node.create_service(GetPlanningScene, "get_planning_scene", self._get_planning_scene, callback_group=ReentrantCallbackGroup())
            node.create_service(ApplyPlanningScene, "apply_planning_scene", self._apply_planning_scene, callback_group=edits)
        node.create_service(ApplyCollisionObjects, "~/apply_collision_objects", self._apply_objects, callback_group=edits)
        node.create_service(Trigger, "~/clear_scene", self._clear, callback_group=edits)

    def _scene_edits(self, scene: PlanningScene) -> list:
        """A PlanningScene (full or diff) as one batch of edits, with MoveIt's semantics (planning_scene.py)."""
        return edits_from_planning_scene(scene, self.service.world.scene, self.robot, frame_to_base=self.frame_to_base,
                                         current_q=self.current_q, padding=self.service.world.padding)

    def _apply_objects(self, request: ApplyCollisionObjects.Request, response: ApplyCollisionObjects.Response):
        try:
            version = self.service.apply(self._scene_edits(world_diff(request.objects)))
            response.success, response.message = True, f"applied {len(request.objects)} objects"
        except MaceError as error:
            version = self.service.scene_version
            response.success, response.message = False, f"nothing applied: {error}"
        response.scene_version = version
        return response

    def _apply_planning_scene(self, request: ApplyPlanningScene.Request, response: ApplyPlanningScene.Response):
        """MoveIt's apply_planning_scene: the diff (or full scene) is in effect for every request after the answer."""
        try:
            version = self.service.apply(self._scene_edits(request.scene))
            response.success = True
            self.node.get_logger().debug(f"apply_planning_scene: scene version {version}")
        except MaceError as error:
            response.success = False
            self.node.get_logger().warning(f"apply_planning_scene refused, nothing applied: {error}")
        return response

    def _get_planning_scene(self, request: GetPlanningScene.Request, response: GetPlanningScene.Response):
        response.scene = planning_scene_from(self.service.world.scene, self.robot, request.components, q=self.current_q,
                                             padding=self.service.world.padding)
        return response

    def _clear(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        version = self.service.clear()
        response.success, response.message = True, f"scene cleared (version {version})"
        return response

    def _apply_message(self, topic: str, build) -> bool:
        """Apply what a topic message asks for, or log why not (nothing changes then)."""
        try:
            self.service.apply(build())
            return True
        except MaceError as error:
            self.rejected_messages += 1
            self.node.get_logger().warning(f"rejected {topic} message #{self.rejected_messages}: {error}")
            return False

    def _on_collision_object(self, msg: CollisionObject) -> None:
        self._apply_message(f"collision_object ({msg.id!r})", lambda: self._scene_edits(world_diff([msg])))

    def _on_attached_object(self, msg: AttachedCollisionObject) -> None:
        self._apply_message(f"attached_collision_object ({msg.object.id!r})", lambda: edits_from_attached_collision_object(
            msg, self.service.world.scene, self.robot, q=self.current_q, frame_to_base=self.frame_to_base))

    def _on_planning_scene(self, msg: PlanningScene) -> None:
        if self._apply_message("planning scene", lambda: self._scene_edits(msg)):
            self._scene_messages += 1

    def _on_joint_states(self, msg: JointState) -> None:
        values = dict(zip(msg.name, msg.position))
        q = [values.get(name) for name in self.robot.spec.joint_names]
        if all(v is not None and math.isfinite(v) for v in q):
            self.current_q = tuple(float(v) for v in q)

    def _fetch_scene(self) -> None:
        """Following a move_group: take its current scene once it offers get_planning_scene (unless its
        monitored_planning_scene has already said more)."""
        if self._scene_messages:
            self._fetch_timer.cancel()
            return
        if not self._fetch_client.service_is_ready():
            return
        self._fetch_timer.cancel()
        request = GetPlanningScene.Request(components=PlanningSceneComponents(components=ALL_COMPONENTS))
        self._fetch_client.call_async(request).add_done_callback(self._fetched)

    def _fetched(self, future) -> None:
        if self._scene_messages or future.result() is None:
            return
        scene = future.result().scene
        scene.is_diff = False
        if self._apply_message("get_planning_scene answer", lambda: self._scene_edits(scene)):
            self.node.get_logger().info(f"took move_group's scene: {len(scene.world.collision_objects)} world objects, "
                                        f"{len(scene.robot_state.attached_collision_objects)} attached")
