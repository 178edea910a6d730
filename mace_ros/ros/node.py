"""`ik_server`: the rclpy node. A thin adapter from ROS interfaces to `IKService`.

IK requests go to the service's solver thread (earliest deadline first); their callbacks wait for the
answer, blocked (never polling), in one of `executor_threads` threads of an executor of their own
(the IK services are on a node of their own, `<name>_requests`), and every answer comes
by its deadline. Tune goals wait in the tuning thread's queue holding no thread and execute (one
thread, blocked) while their job runs. Scene edits have a callback group of their own: they are
taken at once however many requests wait. Parameters
are validated at launch (one line on stderr, no traceback) and on `ros2 param set`, where they are
applied when the node can change them live and refused with the reason otherwise.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import rclpy
import torch
from geometry_msgs.msg import Point, PointStamped, PoseStamped, Quaternion
from rcl_interfaces.msg import SetParametersResult
from rclpy.action import ActionServer, CancelResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import ColorRGBA
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

from mace_ros.errors import InvalidInputError, MaceError, UnknownFrameError
from mace_ros.ik.refine import RefineOptions
from mace_ros.ik.solver import SolveOptions, Status
from mace_ros.mace import Progress, TunerConfig
from mace_ros.paths import DEFAULT_POSE_PRIOR, DEFAULT_PRIOR, portable
from mace_ros.prior.checkpoint import load_prior
from mace_ros.ros.arrival import ArrivalExecutor, request_arrival
from mace_ros.ros.conversions import (
    duration_to_seconds,
    joint_state,
    rotation_from_msg,
    rotation_to_msg,
    seed_from_joint_state,
)
from mace_ros.service.ik_service import (
    Answer,
    IKService,
    SceneTuneGoal,
    ServiceConfig,
    TuneJob,
    UnreachableTargetError,
)
from mace_ros.mace.scene_tuner import Region
from mace_ros.service.scene_models import SceneTuningConfig
from mace_ros.service.query import IKQuery, InvalidQueryError
from mace_ros.service.solver_process import EngineSpec, SolverProcess, pin_threads, split_cpus
from mace_ros.world.collision import CollisionWorld
from mace_ros.world.robot import DEFAULT_ROBOT_CONFIG, RobotModel
from mace_ros.world.shapes import Obstacle, Primitive
from mace_ros_interfaces.action import Tune, TuneScene
from mace_ros.ros.planning_scene import (
    ALL_COMPONENTS,
    edits_from_attached_collision_object,
    edits_from_planning_scene,
    planning_scene_from,
    world_diff,
)
from mace_ros_interfaces.msg import IKSolutions
from mace_ros_interfaces.srv import ApplyCollisionObjects, GetPositionIKBatch, SampleIK
from moveit_msgs.msg import AttachedCollisionObject, CollisionObject, MoveItErrorCodes, PlanningScene, PlanningSceneComponents, RobotState
from moveit_msgs.srv import ApplyPlanningScene, GetPlanningScene, GetPositionIK
from sensor_msgs.msg import JointState

SOURCE = "mace_ik_server"
OTHER_THREADS = 4  # the executor of everything but the IK services (see `main`)
MAX_BATCH_GOALS = 4096  # goals in one compute_ik_batch call; more are refused (FAILURE), not queued
BATCH_GOAL_ROWS = 8  # candidate rows per goal of a batch: sixteen goals share the solver's rows at once

# name: (default, why it cannot change while the node runs; "" = it can, and is applied at once)
PARAMETERS: dict[str, tuple[Any, str]] = {
    "robot_config": ("", "the robot model, collision world and prior are built from it"),
    "base_link": ("panda_link0", "the kinematic chain is built for it"),
    "tip_link": ("panda_hand", "the kinematic chain is built for it"),
    "group_name": ("panda_arm", ""),
    "prior_checkpoint": ("", "the prior is loaded once"),
    "pose_prior_checkpoint": ("", "the pose prior is loaded once"),
    "prior_precision": ("auto", "the prior's layers are cast once"),
    "device": ("cpu", "every tensor and model lives on it"),
    "follow_move_group": (False, "the scene's topics and services are chosen at launch"),
    "executor_threads": (16, "the executor is made at launch"),
    "solver_process": (True, "the solver is started at launch"),
    "solver_cpus": ("auto", "the solver process is pinned at launch"),
    "compiled_kernels": (True, "the solver's refinement is chosen at launch"),
    "torch_threads": (2, ""),
    "position_tolerance": (0.001, ""),
    "orientation_tolerance": (0.01, ""),
    "position_only_ik": (False, ""),
    "collision_padding": (0.0, ""),
    "default_timeout": (0.1, ""),
    "max_solutions": (256, ""),
    "cache_size": (16, ""),
    "tune_queue_size": (2, ""),
    "max_batch": (32, ""),
    "goal_solutions": (8, ""),
    "static_frames": ([""], ""),
    "mace.n_samples": (256, ""),
    "mace.quantile": (0.0625, ""),
    "mace.steps_per_iteration": (4, ""),
    "mace.learning_rate": (0.0005, ""),
    "mace.pose_learning_rate": (0.0001, ""),
    "mace.default_time_budget": (3.0, ""),
    "mace.default_target_success_rate": (0.95, ""),
    "mace.score": ("refined", ""),
    "scene_tuning": (True, ""),
    "scene_model.budget": (120.0, ""),
    "scene_model.settle_time": (3.0, ""),
    "scene_model.default_budget": (10.0, ""),
}


MAX_SCENE_TUNE_S = 3600.0  # a ~/tune_scene goal's budget, at most

# What the edge answers for each part of a request that cannot be served (see `make_query`).
QUERY_ERROR_CODES = {
    "target": MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS,
    "rotation": MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS,
    "tolerance": MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS,
    "seed": MoveItErrorCodes.INVALID_ROBOT_STATE,
}


def error_code(val: int, message: str) -> MoveItErrorCodes:
    return MoveItErrorCodes(val=val, message=message, source=SOURCE)


class RequestError(Exception):
    """A request the node refuses, with the MoveIt error code to answer."""

    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class Settings:
    """Everything the parameters decide that may change while the node runs."""

    service: ServiceConfig
    static_frames: dict[str, tuple[float, float, float]]
    group_name: str
    torch_threads: int
    collision_padding: float
    position_only_ik: bool  # MoveIt's name: compute_ik ignores the orientation of its pose
    scene_tune_default_s: float  # a ~/tune_scene goal's budget when it gives none


def settings_from(p: dict[str, Any], base_link: str) -> Settings:
    """Validate a full set of parameter values; InvalidInputError names the first bad one."""
    checks = [
        (p["collision_padding"] >= 0 and math.isfinite(p["collision_padding"]), "collision_padding must be a finite distance >= 0"),
        (p["torch_threads"] >= 1, "torch_threads must be >= 1"),
        (p["executor_threads"] >= 4, "executor_threads must be >= 4 (IK requests wait in them)"),
        (p["device"] == "cpu" or p["device"].startswith("cuda"), "device must be 'cpu' or 'cuda[:N]'"),
        (p["prior_precision"] in ("auto", "float32", "bfloat16"), "prior_precision must be auto, float32 or bfloat16"),
        (bool(p["group_name"]), "group_name must not be empty"),
    ]
    for ok, message in checks:
        if not ok:
            raise InvalidInputError(message)
    tuner = TunerConfig(
        n_samples=p["mace.n_samples"], quantile=p["mace.quantile"], steps_per_iteration=p["mace.steps_per_iteration"],
        lr=p["mace.learning_rate"], time_budget_s=p["mace.default_time_budget"],
    )
    service = ServiceConfig(
        tuner=tuner,
        default_time_budget_s=p["mace.default_time_budget"],
        default_target_success_rate=p["mace.default_target_success_rate"],
        default_timeout_s=p["default_timeout"],
        max_solutions=p["max_solutions"],
        cache_size=p["cache_size"],
        solve=SolveOptions(position_tolerance=p["position_tolerance"], orientation_tolerance=p["orientation_tolerance"],
                           refine=RefineOptions(compiled=p["compiled_kernels"])),
        goal_solutions=p["goal_solutions"],
        tune_queue_size=p["tune_queue_size"],
        max_batch=p["max_batch"],
        tuning_score=p["mace.score"],
        pose_learning_rate=p["mace.pose_learning_rate"],
        scene_tuning=SceneTuningConfig(enabled=p["scene_tuning"], budget_s=p["scene_model.budget"],
                                       settle_s=p["scene_model.settle_time"]),
    )
    if not 0 < p["scene_model.default_budget"] <= MAX_SCENE_TUNE_S:
        raise InvalidInputError(f"scene_model.default_budget must be in (0, {MAX_SCENE_TUNE_S:.0f}] s")
    service.validate()
    return Settings(service, parse_frames(p["static_frames"], base_link), p["group_name"], p["torch_threads"], p["collision_padding"],
                    p["position_only_ik"], p["scene_model.default_budget"])


def parse_frames(entries: list[str], base_link: str) -> dict[str, tuple[float, float, float]]:
    frames = {"": (0.0, 0.0, 0.0), base_link: (0.0, 0.0, 0.0)}
    for entry in entries:
        if not entry.strip():
            continue
        parts = entry.split()
        if len(parts) != 4:
            raise InvalidInputError(f"static_frames entry {entry!r} must be 'name x y z'")
        try:
            xyz = tuple(float(v) for v in parts[1:])
        except ValueError:
            raise InvalidInputError(f"static_frames entry {entry!r}: x y z must be numbers") from None
        if not all(math.isfinite(v) for v in xyz):
            raise InvalidInputError(f"static_frames entry {entry!r}: x y z must be finite")
        frames[parts[0]] = xyz
    return frames


class IKServerNode(Node):
    def __init__(self, node_name: str = "mace_ik_server", **kwargs):
        super().__init__(node_name, **kwargs)
        p = self._declare_parameters()
        settings = settings_from(p, p["base_link"])
        solver_cpus, node_cpus = split_cpus(p["solver_cpus"], os.sched_getaffinity(0))
        robot_config = p["robot_config"] or str(DEFAULT_ROBOT_CONFIG)
        self.robot = RobotModel.from_config(robot_config, device=p["device"], base_link=p["base_link"], tip_link=p["tip_link"])
        prior = (load_prior(p["prior_checkpoint"] or DEFAULT_PRIOR, self.robot.spec, device=p["device"])
                 .set_precision(p["prior_precision"]).set_compiled(p["compiled_kernels"]))
        pose_prior_path = p["pose_prior_checkpoint"] or DEFAULT_POSE_PRIOR
        pose_prior = (load_prior(pose_prior_path, self.robot.spec, device=p["device"])
                      .set_precision(p["prior_precision"]).set_compiled(p["compiled_kernels"]))
        world = CollisionWorld(self.robot, padding=settings.collision_padding)
        solver = None
        if p["solver_process"]:
            # Requests are solved in a process of its own, with an interpreter lock of its own (and by
            # default a core of its own). One torch thread there: its ops are small, and idle OpenMP
            # threads spin on the core this process needs.
            solver = SolverProcess(EngineSpec(
                robot_config, p["base_link"], p["tip_link"], p["device"], str(p["prior_checkpoint"] or DEFAULT_PRIOR),
                str(pose_prior_path), p["prior_precision"], settings.collision_padding, settings.service.solve, torch_threads=1,
                cpus=solver_cpus,
            ))
            if node_cpus:
                pin_threads(node_cpus)
        self.service = IKService(world, prior, settings.service, pose_prior=pose_prior, solver_process=solver)
        self._apply(settings)
        self.rejected_messages = 0
        self._current_q: tuple[float, ...] | None = None  # the arm's joints from joint_states, for attach/detach
        self._scene_messages = 0  # PlanningScene messages applied from the topic
        self._action_jobs: dict[bytes, TuneJob | Exception] = {}  # goal id -> its job (for cancel requests) or why it was refused
        self._jobs_lock = threading.Lock()
        self._marker_cache: dict[str, tuple[Obstacle, list[Marker]]] = {}  # obstacle id -> (the obstacle, its markers)
        self._warm_up()

        reliable_latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.solutions_pub = self.create_publisher(IKSolutions, "~/solutions", reliable_latched)
        self.markers_pub = self.create_publisher(MarkerArray, "~/markers", reliable_latched)
        # Scene edits are planned against the latest scene: one mutually exclusive group serialises them.
        scene_group = MutuallyExclusiveCallbackGroup()
        scene_qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
        self.create_subscription(CollisionObject, "collision_object", self._on_collision_object, scene_qos, callback_group=scene_group)
        self.create_subscription(AttachedCollisionObject, "attached_collision_object", self._on_attached_object, scene_qos,
                                 callback_group=scene_group)
        # Standalone, planners send diffs on planning_scene (as to move_group); following a move_group,
        # its monitored_planning_scene (full scenes and diffs) is the truth, and its services are its own.
        follow = p["follow_move_group"]
        self.create_subscription(PlanningScene, "monitored_planning_scene" if follow else "planning_scene", self._on_planning_scene,
                                 scene_qos, callback_group=scene_group)
        self.create_subscription(JointState, "joint_states", self._on_joint_states, 10, callback_group=MutuallyExclusiveCallbackGroup())
        if follow:
            self._fetch_client = self.create_client(GetPlanningScene, "get_planning_scene", callback_group=scene_group)
            self._fetch_timer = self.create_timer(0.5, self._fetch_scene, callback_group=scene_group)
        else:
            # Reads take one published (immutable) scene: they never wait for, nor hold up, an edit.
            self.create_service(GetPlanningScene, "get_planning_scene", self._get_planning_scene, callback_group=ReentrantCallbackGroup())
            self.create_service(ApplyPlanningScene, "apply_planning_scene", self._apply_planning_scene, callback_group=scene_group)
        goals = MutuallyExclusiveCallbackGroup()
        self.create_subscription(PointStamped, "~/goal", self._on_goal, 10, callback_group=goals)
        self.create_subscription(PoseStamped, "~/pose_goal", self._on_pose_goal, 10, callback_group=goals)
        # The IK services live on a node of their own, spun by an executor of their own (`main`): an
        # rclpy executor rebuilds its wait set from every entity of its nodes on each wake, and with
        # this node's ~40 (parameter services, scene topics, QoS event handlers, the action) that was
        # a quarter of a core at 80 requests/s (yappi). Same names: /compute_ik, ~/sample_ik.
        self.requests_node = Node(f"{self.get_name()}_requests", namespace=self.get_namespace(), context=self.context,
                                  start_parameter_services=False)
        requests = ReentrantCallbackGroup()
        self.requests_node.create_service(GetPositionIK, "compute_ik", self._compute_ik, callback_group=requests)
        self.requests_node.create_service(SampleIK, f"{self.get_fully_qualified_name()}/sample_ik", self._sample_ik,
                                          callback_group=requests)
        self.requests_node.create_service(GetPositionIKBatch, f"{self.get_fully_qualified_name()}/compute_ik_batch",
                                          self._compute_ik_batch, callback_group=requests)
        self.create_service(ApplyCollisionObjects, "~/apply_collision_objects", self._apply_objects, callback_group=scene_group)
        self.create_service(Trigger, "~/clear_scene", self._clear, callback_group=scene_group)
        self._action = ActionServer(
            self, Tune, "~/tune", execute_callback=self._execute_tune, cancel_callback=self._cancel_tune,
            handle_accepted_callback=self._queue_tune, callback_group=ReentrantCallbackGroup(),
        )
        self._scene_action = ActionServer(
            self, TuneScene, "~/tune_scene", execute_callback=self._execute_tune_scene, cancel_callback=self._cancel_tune,
            handle_accepted_callback=self._queue_tune_scene, callback_group=ReentrantCallbackGroup(),
        )
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(lambda _: self._apply(settings_from(self._values(), self.robot.spec.base_link)))
        self.service.scene_listeners.append(lambda version: self._publish_markers())
        self._publish_markers()
        self.get_logger().info(
            f"ready: {self.robot.spec.name} {self.robot.spec.base_link}->{self.robot.spec.tip_link}, prior "
            f"{portable(p['prior_checkpoint'] or DEFAULT_PRIOR)}, pose prior {portable(pose_prior_path)} ({prior.compute_dtype}), "
            f"device {p['device']}, {'position-only' if settings.position_only_ik else 'full-pose'} compute_ik"
        )

    # ---- parameters --------------------------------------------------------------------------
    def _declare_parameters(self) -> dict[str, Any]:
        """Declare every parameter; a value of the wrong type is an InvalidInputError naming it."""
        for name, (default, _) in PARAMETERS.items():
            try:
                self.declare_parameter(name, default)
            except InvalidParameterTypeException:
                raise InvalidInputError(
                    f"parameter {name} must be of type {Parameter.Type.from_parameter_value(default).name.lower()} "
                    f"(like its default {default!r})"
                ) from None
        return self._values()

    def _values(self) -> dict[str, Any]:
        return {name: self.get_parameter(name).value for name in PARAMETERS}

    def _check_parameters(self, changes: list[Parameter]) -> SetParametersResult:
        """Run-time changes: launch-only ones refused with the reason, the rest validated together."""
        values = self._values()
        for change in changes:
            if change.name not in PARAMETERS:
                continue
            fixed = PARAMETERS[change.name][1]
            if fixed:
                return SetParametersResult(successful=False, reason=f"{change.name} is read at launch only ({fixed}); restart the node to change it")
            values[change.name] = change.value
        try:
            settings_from(values, self.robot.spec.base_link)
        except InvalidInputError as error:
            return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _apply(self, settings: Settings) -> None:
        """Make validated settings live: requests and jobs that start from now on see them."""
        # No more torch threads than CPUs this process may use (the solver process may have one of them).
        torch.set_num_threads(min(settings.torch_threads, len(os.sched_getaffinity(0))))
        self.static_frames = settings.static_frames
        self.group_name = settings.group_name
        self.position_only_ik = settings.position_only_ik
        self.scene_tune_default_s = settings.scene_tune_default_s
        if settings.collision_padding != self.service.world.padding:
            self.service.set_padding(settings.collision_padding)
        self.service.reconfigure(settings.service)

    def _warm_up(self) -> None:
        """Pay one-off costs (optimiser imports, first allocations) before the first request."""
        home = self.robot.tip_pose(torch.tensor([[0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]]))[0]
        target = home[:3, 3]
        self.service.solve(target, timeout_s=0.5)
        self.service.solve(target, timeout_s=0.5, rotation=home[:3, :3])
        from mace_ros.ik.score import TargetConditioned, tuning_score
        from mace_ros.mace import MaceTuner

        score = tuning_score(self.service.config.tuning_score, self.robot, self.service.world, target)
        MaceTuner(TunerConfig(n_samples=16, max_iterations=1)).tune(TargetConditioned(self.service.prior, target), score)

    # ---- conversions -------------------------------------------------------------------------
    def _to_base(self, frame_id: str) -> tuple[float, float, float]:
        frames = self.static_frames
        if frame_id in frames:
            return frames[frame_id]
        raise UnknownFrameError(f"unknown frame {frame_id!r}: use {self.robot.spec.base_link!r} or one of the static_frames")

    def _target(self, frame_id: str, point: Point) -> torch.Tensor:
        try:
            offset = self._to_base(frame_id)
        except UnknownFrameError as error:
            raise RequestError(MoveItErrorCodes.FRAME_TRANSFORM_FAILURE, str(error)) from None
        values = [point.x, point.y, point.z]
        if not all(math.isfinite(v) for v in values):
            raise RequestError(MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS, f"target position contains NaN or inf: {values}")
        return torch.tensor([v + o for v, o in zip(values, offset)], dtype=torch.float32)

    @staticmethod
    def _rotation(orientation: Quaternion) -> torch.Tensor:
        """The target orientation in the base frame (static frames are translations)."""
        try:
            return rotation_from_msg(orientation)
        except InvalidInputError as error:
            raise RequestError(MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS, f"target {error}") from None

    def _seed(self, state) -> torch.Tensor | None:
        try:
            return seed_from_joint_state(state, self.robot.spec.joint_names)
        except InvalidInputError as error:
            raise RequestError(MoveItErrorCodes.INVALID_ROBOT_STATE, str(error)) from None

    @staticmethod
    def _timeout(duration) -> float:
        seconds = duration_to_seconds(duration)
        if seconds < 0:
            raise RequestError(MoveItErrorCodes.FAILURE, f"negative timeout {seconds} s")
        return seconds

    @staticmethod
    def _answer_code(answer: Answer) -> MoveItErrorCodes:
        if answer.error:
            return error_code(MoveItErrorCodes.FAILURE, f"internal error: {answer.error}")
        if answer.result is None:
            return error_code(MoveItErrorCodes.TIMED_OUT, f"timed out: {answer.timed_out} (scene {answer.scene_version})")
        result = answer.result
        if result.status is Status.OVERLOADED:
            return error_code(MoveItErrorCodes.TIMED_OUT, f"timed out: {result.message} (scene {answer.scene_version})")
        if result.status is Status.TIMED_OUT:
            return error_code(MoveItErrorCodes.TIMED_OUT, f"timed out: {result.message}")
        if result.ok:
            errors = f"position error {float(result.errors[0]) * 1000:.2f} mm"
            if result.orientation_errors is not None:
                errors += f", orientation error {float(result.orientation_errors[0]):.4f} rad"
            return error_code(MoveItErrorCodes.SUCCESS, f"{result.message} from the {answer.source}, verified in scene "
                                                        f"{answer.scene_version}; best: {errors}")
        return error_code(MoveItErrorCodes.NO_IK_SOLUTION, f"no IK solution ({result.status.value}): {result.message}")

    def _solve(self, target: torch.Tensor, n: int, timeout_s: float, received: float, **fields) -> Answer:
        """Make the typed request (the one validation; a bad one is a RequestError), queue it and wait
        for its answer in this executor thread. Blocking, not awaiting: rclpy runs every pending
        coroutine again on each executor wake, which under load cost the solver as much interpreter
        time as it used itself; a blocked thread costs nothing. The scheduler answers every ticket by
        its deadline."""
        query = self._query(target, n, timeout_s, received, **fields)
        return self.service.submit_query(query).wait(query.budget.timeout_s + 10.0)

    def _query(self, target: torch.Tensor, n: int, timeout_s: float, received: float, **fields) -> IKQuery:
        """The typed request, the one validation; a bad one is a RequestError with the part's MoveIt code."""
        try:
            return self.service.query(target, n, timeout_s, received=received, **fields)
        except InvalidQueryError as error:
            raise RequestError(QUERY_ERROR_CODES.get(error.part, MoveItErrorCodes.FAILURE), str(error)) from None

    # ---- services ----------------------------------------------------------------------------
    def _position_ik(self, ik) -> dict[str, Any]:
        """A PositionIKRequest as the query's fields (target, rotation, seed, avoid_collisions), or a RequestError."""
        if ik.group_name not in ("", self.group_name):
            raise RequestError(MoveItErrorCodes.INVALID_GROUP_NAME, f"unknown group {ik.group_name!r}; this server solves {self.group_name!r}")
        tip = self.robot.spec.tip_link
        links = [ik.ik_link_name] + list(ik.ik_link_names)
        bad = [name for name in links if name not in ("", tip)]
        if bad:
            raise RequestError(MoveItErrorCodes.INVALID_LINK_NAME, f"unknown IK link {bad[0]!r}; this server solves for {tip!r}")
        if len(ik.pose_stamped_vector) > 1 or len(ik.ik_link_names) > 1:
            raise RequestError(MoveItErrorCodes.INVALID_LINK_NAME, "only one IK link (the tip) is supported")
        pose = ik.pose_stamped_vector[0] if ik.pose_stamped_vector else ik.pose_stamped
        target = self._target(pose.header.frame_id, pose.pose.position)
        rotation = None if self.position_only_ik else self._rotation(pose.pose.orientation)
        c = ik.constraints
        if c.joint_constraints or c.position_constraints or c.orientation_constraints or c.visibility_constraints:
            raise RequestError(MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS, "ik_request.constraints are not supported: this server "
                               "solves the pose within position_tolerance and orientation_tolerance (leave constraints empty)")
        if ik.robot_state.attached_collision_objects:
            raise RequestError(MoveItErrorCodes.INVALID_ROBOT_STATE, "robot_state.attached_collision_objects are not taken per "
                               "request: attach objects through planning_scene, attached_collision_object or apply_planning_scene")
        return {"target": target, "rotation": rotation, "seed_q": self._seed(ik.robot_state.joint_state),
                "avoid_collisions": ik.avoid_collisions, "use_tuned": True}

    def _compute_ik(self, request: GetPositionIK.Request, response: GetPositionIK.Response) -> GetPositionIK.Response:
        received = request_arrival()
        ik = request.ik_request
        try:
            fields = self._position_ik(ik)
            answer = self._solve(fields.pop("target"), 1, self._timeout(ik.timeout), received, **fields)
            response.error_code = self._answer_code(answer)
            if answer.ok:
                response.solution.joint_state = joint_state(self.robot.spec.joint_names, answer.result.solutions[0], self.get_clock().now().to_msg())
        except RequestError as error:
            response.error_code = error_code(error.code, str(error))
        except MaceError as error:
            response.error_code = error_code(MoveItErrorCodes.FAILURE, str(error))
        return response

    def _compute_ik_batch(self, request: GetPositionIKBatch.Request, response: GetPositionIKBatch.Response) -> GetPositionIKBatch.Response:
        """Every goal as compute_ik takes it, queued together under one budget (the solver shares its
        sampling and refinement passes among them); each gets its own answer or error code."""
        received = request_arrival()
        goals = request.ik_requests
        codes: list[MoveItErrorCodes | None] = [None] * len(goals)
        waiting: list[tuple[int, IKQuery, Any]] = []  # (goal, query, its ticket)
        try:
            timeout = self._timeout(request.timeout)
            if len(goals) > MAX_BATCH_GOALS:
                raise RequestError(MoveItErrorCodes.FAILURE, f"{len(goals)} goals in one batch; at most {MAX_BATCH_GOALS}")
        except RequestError as error:
            codes = [error_code(error.code, str(error))] * len(goals)
        else:
            for i, ik in enumerate(goals):
                try:
                    fields = self._position_ik(ik)
                    query = self._query(fields.pop("target"), 1, timeout, received, rows=BATCH_GOAL_ROWS, **fields)
                    waiting.append((i, query, self.service.submit_query(query)))
                except RequestError as error:
                    codes[i] = error_code(error.code, str(error))
                except MaceError as error:
                    codes[i] = error_code(MoveItErrorCodes.FAILURE, str(error))
        solutions = [RobotState() for _ in goals]
        position_errors, orientation_errors = [math.nan] * len(goals), [math.nan] * len(goals)
        stamp, names = self.get_clock().now().to_msg(), self.robot.spec.joint_names
        versions = []
        for i, query, ticket in waiting:
            answer = ticket.wait(query.budget.timeout_s + 10.0)
            codes[i] = self._answer_code(answer)
            if answer.ok:
                result = answer.result
                solutions[i].joint_state = joint_state(names, result.solutions[0], stamp)
                position_errors[i] = float(result.errors[0])
                if result.orientation_errors is not None:
                    orientation_errors[i] = float(result.orientation_errors[0])
                versions.append(answer.scene_version)
        response.solutions, response.error_codes = solutions, codes
        response.position_errors, response.orientation_errors = position_errors, orientation_errors
        response.scene_version = max(versions, default=self.service.scene_version)
        return response

    def _sample_ik(self, request: SampleIK.Request, response: SampleIK.Response) -> SampleIK.Response:
        received = request_arrival()
        try:
            n = request.num_solutions
            target = self._target(request.target.header.frame_id, request.target.point)
            rotation = self._rotation(request.orientation) if request.full_pose else None
            seed = self._seed(request.seed.joint_state)
            answer = self._solve(target, n, self._timeout(request.timeout), received, avoid_collisions=request.avoid_collisions,
                                 use_tuned=request.use_tuned, seed_q=seed, raw_check=16, rotation=rotation)
            response.scene_version = answer.scene_version
            code = self._answer_code(answer)
            if answer.result is not None:
                result = answer.result
                stamp = self.get_clock().now().to_msg()
                response.solutions = [joint_state(self.robot.spec.joint_names, q, stamp) for q in result.solutions]
                response.position_errors = [float(e) for e in result.errors]
                if result.orientation_errors is not None:
                    response.orientation_errors = [float(e) for e in result.orientation_errors]
                s = result.stats
                code.message += (f" [sampled {s.get('sampled', 0)}, raw answers {s.get('raw_answers', 0)}/"
                                 f"{s.get('raw_checked', 0)}, converged {s.get('converged', 0)}, checked {s.get('checked', 0)}, "
                                 f"verified {s.get('verified', 0)}]")
            response.error_code = code
        except RequestError as error:
            response.error_code = error_code(error.code, str(error))
        except MaceError as error:
            response.error_code = error_code(MoveItErrorCodes.FAILURE, str(error))
        return response

    def _scene_edits(self, scene: PlanningScene) -> list:
        """A PlanningScene (full or diff) as one batch of edits, with MoveIt's semantics (planning_scene.py)."""
        return edits_from_planning_scene(scene, self.service.world.scene, self.robot, frame_to_base=self._to_base,
                                         current_q=self._current_q, padding=self.service.world.padding)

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
            self.get_logger().debug(f"apply_planning_scene: scene version {version}")
        except MaceError as error:
            response.success = False
            self.get_logger().warning(f"apply_planning_scene refused, nothing applied: {error}")
        return response

    def _get_planning_scene(self, request: GetPlanningScene.Request, response: GetPlanningScene.Response):
        response.scene = planning_scene_from(self.service.world.scene, self.robot, request.components, q=self._current_q,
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
            self.get_logger().warning(f"rejected {topic} message #{self.rejected_messages}: {error}")
            return False

    def _on_collision_object(self, msg: CollisionObject) -> None:
        self._apply_message(f"collision_object ({msg.id!r})", lambda: self._scene_edits(world_diff([msg])))

    def _on_attached_object(self, msg: AttachedCollisionObject) -> None:
        self._apply_message(f"attached_collision_object ({msg.object.id!r})", lambda: edits_from_attached_collision_object(
            msg, self.service.world.scene, self.robot, q=self._current_q, frame_to_base=self._to_base))

    def _on_planning_scene(self, msg: PlanningScene) -> None:
        if self._apply_message("planning scene", lambda: self._scene_edits(msg)):
            self._scene_messages += 1

    def _on_joint_states(self, msg: JointState) -> None:
        values = dict(zip(msg.name, msg.position))
        q = [values.get(name) for name in self.robot.spec.joint_names]
        if all(v is not None and math.isfinite(v) for v in q):
            self._current_q = tuple(float(v) for v in q)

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
            self.get_logger().info(f"took move_group's scene: {len(scene.world.collision_objects)} world objects, "
                                   f"{len(scene.robot_state.attached_collision_objects)} attached")

    # ---- tuning ------------------------------------------------------------------------------
    def _on_goal(self, msg: PointStamped) -> None:
        self._submit_goal("~/goal", lambda: (self._target(msg.header.frame_id, msg.point), None))

    def _on_pose_goal(self, msg: PoseStamped) -> None:
        self._submit_goal("~/pose_goal", lambda: (self._target(msg.header.frame_id, msg.pose.position),
                                                  self._rotation(msg.pose.orientation)))

    def _submit_goal(self, topic: str, parse) -> None:
        try:
            target, rotation = parse()
            self.service.submit_goal(target, on_done=self._publish_goal_solutions, rotation=rotation)
        except (RequestError, MaceError) as error:
            self.rejected_messages += 1
            self.get_logger().warning(f"rejected {topic} #{self.rejected_messages}: {error}")

    def _publish_goal_solutions(self, job: TuneJob) -> None:
        """Runs in the tuning thread when a goal job ends; it may block there on the solve."""
        if job.result is None or job.cancelled or not job.result.cached:
            return  # superseded, or the scene changed meanwhile: the re-tune will publish
        answer = self.service.solve(job.target, self.service.config.goal_solutions, self.service.config.default_timeout_s * 5,
                                    rotation=job.rotation)
        if answer.result is None or answer.scene_version != job.scene_version:
            return
        msg = IKSolutions()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.header.frame_id = self.robot.spec.base_link
        msg.target = Point(x=float(job.target[0]), y=float(job.target[1]), z=float(job.target[2]))
        msg.solutions = [joint_state(self.robot.spec.joint_names, q) for q in answer.result.solutions]
        msg.position_errors = [float(e) for e in answer.result.errors]
        if job.rotation is not None:
            msg.full_pose, msg.orientation = True, rotation_to_msg(job.rotation)
            msg.orientation_errors = [float(e) for e in answer.result.orientation_errors]
        msg.success_rate = float(job.result.success_rate)
        msg.scene_version = answer.scene_version
        self.solutions_pub.publish(msg)
        self._publish_markers(answer.result.solutions)

    def _tune_request(self, goal: Tune.Goal) -> tuple[torch.Tensor, torch.Tensor | None, TunerConfig]:
        target = self._target(goal.target.header.frame_id, goal.target.point)
        rotation = self._rotation(goal.orientation) if goal.full_pose else None
        budget = duration_to_seconds(goal.time_budget)
        try:
            config = self.service.tuner_config(budget, goal.max_iterations, goal.target_success_rate)
        except InvalidInputError as error:
            raise RequestError(MoveItErrorCodes.FAILURE, str(error)) from None
        return target, rotation, config

    def _feedback(self, goal_handle):
        """The job's progress callback: it holds the goal handle only, never the job."""

        def publish(p: Progress) -> None:
            goal_handle.publish_feedback(
                Tune.Feedback(iteration=p.iteration, success_rate=p.success_rate, elite_threshold=p.elite_threshold,
                              best_position_error=p.best_error if math.isfinite(p.best_error) else -1.0)
            )

        return publish

    def _cancel_tune(self, goal_handle) -> CancelResponse:
        with self._jobs_lock:
            job = self._action_jobs.get(bytes(goal_handle.goal_id.uuid))
        if isinstance(job, TuneJob):
            self.service.cancel(job)
        return CancelResponse.ACCEPT

    def _queue_tune(self, goal_handle) -> None:
        def make(on_start) -> TuneJob:
            target, rotation, config = self._tune_request(goal_handle.request)
            return TuneJob(target, config, "action", rotation=rotation, on_progress=self._feedback(goal_handle), on_start=on_start)

        self._queue_job(goal_handle, make)

    def _queue_tune_scene(self, goal_handle) -> None:
        def make(on_start) -> TuneJob:
            return TuneJob(None, None, "action", scene=self._scene_tune_request(goal_handle.request),
                           on_progress=self._scene_feedback(goal_handle), on_start=on_start)

        self._queue_job(goal_handle, make)

    def _queue_job(self, goal_handle, make_job) -> None:
        """An accepted goal waits in the service's tune queue holding no executor thread: it starts
        executing (EXECUTING, one thread while its job runs) when the tuning thread starts its job, or
        once the job is over if it never ran (cancelled while queued). A refused goal executes at once.

        Not an awaiting coroutine: rclpy's MultiThreadedExecutor runs those again on every wake and
        keeps each run in a list it scans on every wake (1,600 entries after 3 s under load, a third
        of the node's CPU)."""
        key = bytes(goal_handle.goal_id.uuid)
        started = threading.Lock()

        def execute_once(_: TuneJob | None = None) -> None:
            if started.acquire(blocking=False):
                goal_handle.execute()

        try:
            job = make_job(execute_once)
            with self._jobs_lock:
                self._action_jobs[key] = job
            self.service.submit(job)
        except Exception as error:  # refused (bad goal, full queue, shutting down) or a bug: the goal still gets its result
            if not isinstance(error, (RequestError, MaceError)):
                self.get_logger().error(f"tune goal failed before it was queued: {type(error).__name__}: {error}")
            with self._jobs_lock:
                self._action_jobs[key] = error
            execute_once()
            return
        job.add_done_callback(execute_once)

    def _execute_tune(self, goal_handle) -> Tune.Result:
        return self._execute_job(goal_handle, Tune.Result(), self._tune_figures, self._tune_result)

    def _execute_tune_scene(self, goal_handle) -> TuneScene.Result:
        return self._execute_job(goal_handle, TuneScene.Result(), self._scene_tune_figures, self._scene_tune_result)

    def _execute_job(self, goal_handle, result, figures, finish):
        """Every goal ends with a result that says what happened (a refusal included): `figures(summary, result)`
        fills in what the job measured, `finish` says how a job that ran to its end ended."""
        key = bytes(goal_handle.goal_id.uuid)
        with self._jobs_lock:
            job = self._action_jobs[key]
            if isinstance(job, Exception):
                del self._action_jobs[key]
        if isinstance(job, Exception):
            code = getattr(job, "code", MoveItErrorCodes.NO_IK_SOLUTION if isinstance(job, UnreachableTargetError) else MoveItErrorCodes.FAILURE)
            self.get_logger().warning(f"refused tune goal: {job}")
            goal_handle.abort()
            result.error_code = error_code(code, str(job))
            return result
        try:
            if goal_handle.is_cancel_requested:  # a cancel that came before the job was registered
                self.service.cancel(job)
            job.wait()
        finally:
            with self._jobs_lock:
                self._action_jobs.pop(key, None)
        if job.result is not None:
            figures(job.result, result)
        if job.error:
            goal_handle.abort()
            result.error_code = error_code(MoveItErrorCodes.FAILURE, f"tuning failed: {job.error}")
            return result
        if job.cancel_requested:
            return self._cancelled(goal_handle, result)
        return finish(goal_handle, job, result)

    @staticmethod
    def _tune_figures(summary, result: Tune.Result) -> None:
        result.success_rate, result.mean_score = summary.success_rate, summary.mean_score
        result.iterations, result.elapsed_s = summary.iterations, summary.elapsed_s

    @staticmethod
    def _scene_tune_figures(outcome, result: TuneScene.Result) -> None:
        result.success_before, result.success_after = outcome.success_before, outcome.success_after
        result.iterations, result.elapsed_s, result.scene_version = outcome.iterations, outcome.elapsed_s, outcome.scene_version

    def _tune_result(self, goal_handle, job: TuneJob, result: Tune.Result) -> Tune.Result:
        summary = job.result
        cached = ("posterior cached" if summary.cached else
                  "posterior not cached: the scene changed while tuning (send the goal again to tune for the new scene)")
        if summary.reached_target:
            result.error_code = error_code(MoveItErrorCodes.SUCCESS, f"target success rate reached after {summary.iterations} iterations; {cached}")
        else:
            result.error_code = error_code(MoveItErrorCodes.TIMED_OUT, f"budget spent after {summary.iterations} iterations; {cached}")
        goal_handle.succeed()
        return result

    @staticmethod
    def _cancelled(goal_handle, result):
        # The action server marks the goal CANCELING just after our cancel callback returns;
        # the job may finish first. Wait for that transition (microseconds) before reporting.
        until = time.monotonic() + 1.0
        while not goal_handle.is_cancel_requested and time.monotonic() < until:
            time.sleep(0.001)
        if goal_handle.is_cancel_requested:
            goal_handle.canceled()
        else:
            goal_handle.abort()
        result.error_code = error_code(MoveItErrorCodes.PREEMPTED, "tuning cancelled")
        return result

    def _scene_tune_request(self, goal: TuneScene.Goal) -> SceneTuneGoal:
        low, high = (tuple(float(v) for v in (p.x, p.y, p.z)) for p in (goal.region_min, goal.region_max))
        budget = duration_to_seconds(goal.time_budget) or self.scene_tune_default_s
        if not 0 < budget <= MAX_SCENE_TUNE_S:
            raise RequestError(MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS, f"time_budget must be in (0, {MAX_SCENE_TUNE_S:.0f}] s, got {budget}")
        if goal.full_pose and self.service.pose_prior is None:
            raise RequestError(MoveItErrorCodes.FAILURE, "full_pose: this node has no pose prior to tune")
        try:
            region = None if low == high else Region(low, high)
        except InvalidInputError as error:
            raise RequestError(MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS, str(error)) from None
        return SceneTuneGoal(region, goal.full_pose, budget)

    def _scene_feedback(self, goal_handle):
        def publish(p) -> None:
            goal_handle.publish_feedback(TuneScene.Feedback(iteration=p.iteration, success_rate=p.success_rate, elapsed_s=p.elapsed_s))

        return publish

    def _scene_tune_result(self, goal_handle, job: TuneJob, result: TuneScene.Result) -> TuneScene.Result:
        outcome = job.result
        if outcome.iterations == 0:
            why = "the scene has no obstacles: nothing to tune for" if not self.service.world.scene.obstacles else \
                "the scene changed before an iteration ended (send the goal again)"
            goal_handle.abort()
            result.error_code = error_code(MoveItErrorCodes.FAILURE, why)
            return result
        served = ("the scene model serves this scene's requests" if outcome.published else
                  "the scene model does not serve: it validated below the prior, or the scene changed")
        result.error_code = error_code(MoveItErrorCodes.SUCCESS, f"{outcome.iterations} iterations in {outcome.elapsed_s:.1f} s: "
                                       f"valid raw samples {outcome.success_before:.2f} -> {outcome.success_after:.2f}; {served}")
        goal_handle.succeed()
        return result

    # ---- visualisation -----------------------------------------------------------------------
    def _publish_markers(self, solutions: torch.Tensor | None = None) -> None:
        markers = MarkerArray()
        markers.markers.append(Marker(action=Marker.DELETEALL))
        # Each obstacle's markers are made once (obstacles never change; an edit makes a new one):
        # rclpy's message constructors cost a scene edit more than the edit itself.
        known, cache = self._marker_cache, {}
        for obstacle in self.service.world.obstacles().values():
            entry = known.get(obstacle.id)
            if entry is None or entry[0] is not obstacle:
                entry = (obstacle, self._obstacle_markers(obstacle))
            cache[obstacle.id] = entry
            markers.markers.extend(entry[1])
        self._marker_cache = cache
        frame = self.robot.spec.base_link
        if solutions is not None and len(solutions):
            tips = Marker(ns="solutions", id=0, type=Marker.SPHERE_LIST, action=Marker.ADD, color=ColorRGBA(g=0.9, a=1.0))
            tips.header.frame_id = frame
            tips.scale.x = tips.scale.y = tips.scale.z = 0.02
            tips.points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in self.robot.tip_position(solutions).tolist()]
            markers.markers.append(tips)
        self.markers_pub.publish(markers)

    def _obstacle_markers(self, obstacle: Obstacle) -> list[Marker]:
        out = []
        for j, (shape, pose) in enumerate(obstacle.shapes_in_base()):
            m = Marker(ns=obstacle.id, id=j, action=Marker.ADD, color=ColorRGBA(r=0.3, g=0.4, b=0.9, a=0.6))
            m.header.frame_id = self.robot.spec.base_link
            m.pose.position.x, m.pose.position.y, m.pose.position.z = pose.position
            m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w = pose.orientation
            if isinstance(shape, Primitive) and shape.kind != "cone":
                d = shape.dimensions
                m.type = {"box": Marker.CUBE, "sphere": Marker.SPHERE, "cylinder": Marker.CYLINDER}[shape.kind]
                m.scale.x, m.scale.y, m.scale.z = (
                    d if shape.kind == "box" else (2 * d[0],) * 3 if shape.kind == "sphere" else (2 * d[1], 2 * d[1], d[0])
                )
            else:
                m.type, m.scale.x, m.scale.y, m.scale.z = Marker.SPHERE, 0.05, 0.05, 0.05
            out.append(m)
        return out

    def destroy_node(self) -> None:
        self.service.shutdown()
        self.requests_node.destroy_node()
        super().destroy_node()


def _spin_until_shutdown(executor: MultiThreadedExecutor) -> None:
    """Spin until the context shuts down (SIGINT). A shutdown that lands while the executor builds its
    wait set surfaces as RCLError ("the given context is not valid") instead of
    ExternalShutdownException: that is the same end, not a failure (it printed a traceback on stop)."""
    try:
        executor.spin()
    except ExternalShutdownException:
        pass
    except _rclpy.RCLError:
        if executor.context.ok():
            raise


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args)
    try:
        node = IKServerNode()
    except (MaceError, OSError) as error:  # bad parameters or files: one line, no traceback
        print(f"ik_server: {error}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    # The solver thread computes while executor threads take requests and send answers: with the
    # default 5 ms switch interval each hand-over of the interpreter lock can cost an answer 5 ms.
    sys.setswitchinterval(0.001)
    # IK requests wait for their answers in threads of their own executor; everything else (scene
    # edits, parameters, tune goals, one thread blocked while a tune runs) shares a small one.
    requests = ArrivalExecutor(num_threads=node.get_parameter("executor_threads").value)
    requests.add_node(node.requests_node)
    executor = MultiThreadedExecutor(num_threads=OTHER_THREADS)
    executor.add_node(node)
    serving = threading.Thread(target=_spin_until_shutdown, args=(requests,), name="mace-ik-requests", daemon=True)
    serving.start()
    try:
        _spin_until_shutdown(executor)
    except KeyboardInterrupt:
        pass
    finally:
        requests.shutdown()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
