"""`ik_server`: the rclpy node, an adapter from ROS interfaces to `IKService`.

It declares the parameters (`parameters.py`), builds the engine from them (`service/engine.py`),
and wires the IK services here, the planning scene (`scene_bridge.py`), tuning (`tune_bridge.py`)
and markers (`markers.py`). IK requests wait for their answers blocked in threads of an executor of
their own (never polling), and every answer comes by its deadline. Parameters are validated at launch
(one line on stderr, no traceback) and on `ros2 param set`, where they are applied when the node can
change them live and refused with the reason otherwise.
"""

from __future__ import annotations

import gc
import math
import os
import sys
import time
from typing import Any

import rclpy
import torch
from moveit_msgs.msg import MoveItErrorCodes, RobotState
from moveit_msgs.srv import GetPositionIK
from rcl_interfaces.msg import SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

from mace_ros.errors import InvalidInputError, MaceError
from mace_ros.ik.budget import ReplyCost
from mace_ros.ros.conversions import joint_state
from mace_ros.ros.markers import SceneMarkers
from mace_ros.ros.parameters import PARAMETERS, Settings, launch_settings, settings_from
from mace_ros.ros.requests import RequestError, RequestReader, answer_code, error_code
from mace_ros.ros.scene_bridge import SceneBridge
from mace_ros.ros.service_loop import Reply, ServiceLoop, unspun_node
from mace_ros.ros.tune_bridge import TuneBridge
from mace_ros.service.engine import build_service, warm_up
from mace_ros.service.ik_service import Answer
from mace_ros.service.query import IKQuery, InvalidQueryError
from mace_ros_interfaces.srv import GetPositionIKBatch, SampleIK

DESCRIPTION_TOPIC = "/robot_description"
# With no description parameter at all, how long after the node's start to look for a publisher
# before serving the shipped robot: discovery on loopback can wait for the peer's next periodic
# announcement (Fast DDS: every 3 s). With an SRDF given, the node waits for the URDF instead
# (`robot_description_timeout`), as move_group does: a slow machine must not get the wrong robot.
DESCRIPTION_DISCOVERY_S = 3.5
DESCRIPTION_LOG_EVERY_S = 5.0
OTHER_THREADS = 4  # the executor of everything but the IK services (see `main`)
MAX_BATCH_GOALS = 4096  # goals in one compute_ik_batch call; more are refused (FAILURE), not queued
# Candidate rows per goal of a batch (draws: twice that): 1,000 full-pose goals 0.60-0.70 s against
# 0.77-0.84 s with 8, 300 shelf goals 0.25 against 0.30 s, all valid.
BATCH_GOAL_ROWS = 4
SAMPLE_RAW_CHECKS = 16  # sample_ik's first draws followed unscreened: how many become answers measures the model


class IKServerNode(Node):
    def __init__(self, node_name: str = "mace_ik_server", **kwargs):
        super().__init__(node_name, **kwargs)
        self._started = time.monotonic()
        p = self._declare_parameters()
        if not (p["robot_description"].strip() or p["robot_config"]):
            p["robot_description"] = self._published_description(required=bool(p["robot_description_semantic"].strip()),
                                                                  timeout_s=p["robot_description_timeout"])
        engine = launch_settings(p)
        settings = settings_from(p, p["base_link"])
        self.service = build_service(engine, settings.service, settings.collision_padding)
        self.robot = self.service.robot
        self._batch_reply = ReplyCost()  # a compute_ik_batch reply's building, per goal: its reserve grows with its goals
        self._apply(settings)
        warm_up(self.service)

        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.markers = SceneMarkers(self.create_publisher(MarkerArray, "~/markers", latched), self.robot)
        self.scene = SceneBridge(self, self.service, lambda frame: self.reader.to_base(frame), p["follow_move_group"])
        self.tuning = TuneBridge(self, self.service, lambda: self.reader, lambda: self.scene_tune_default_s, self.markers)
        # The IK services live on a node of their own that no executor spins: one thread takes their
        # requests and sends their answers (`ServiceLoop`); a compute_ik request holds no thread while it
        # is solved. Same names: /compute_ik, ~/sample_ik, ~/compute_ik_batch.
        self.requests_node = unspun_node(f"{self.get_name()}_requests", self.context, namespace=self.get_namespace())
        self.requests = ServiceLoop(self.requests_node, blocking_threads=p["executor_threads"])
        here = self.get_fully_qualified_name()
        self.requests.serve(GetPositionIK, "compute_ik", self._compute_ik)
        self.requests.serve_blocking(SampleIK, f"{here}/sample_ik", self._sample_ik)
        self.requests.serve_blocking(GetPositionIKBatch, f"{here}/compute_ik_batch", self._compute_ik_batch)
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(lambda _: self._apply(settings_from(self._values(), self.robot.spec.base_link)))
        self.service.scene_listeners.append(lambda version: self._publish_markers())
        self._publish_markers()
        self.requests.start()
        self.get_logger().info(f"ready: {engine.describe(self.robot)} ({self.service.prior.compute_dtype}), "
                               f"{'position-only' if settings.position_only_ik else 'full-pose'} compute_ik")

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

    def _published_description(self, required: bool, timeout_s: float) -> str:
        """robot_state_publisher's latched /robot_description. `required` (an SRDF was given): wait
        for it up to `timeout_s`, else fail naming the topic; not required: "" (the shipped robot)
        when no publisher shows up within DESCRIPTION_DISCOVERY_S. Read once, before anything else
        of the node exists."""
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise InvalidInputError("robot_description_timeout must be a finite number of seconds > 0")
        received: list[str] = []
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        subscription = self.create_subscription(String, DESCRIPTION_TOPIC, lambda msg: received.append(msg.data), latched)
        executor = SingleThreadedExecutor(context=self.context)
        executor.add_node(self)
        until = self._started + (timeout_s if required else DESCRIPTION_DISCOVERY_S)
        publisher_seen = False
        next_log = self._started + DESCRIPTION_LOG_EVERY_S
        try:
            while not received and time.monotonic() < until:
                if not (required or publisher_seen) and self.count_publishers(DESCRIPTION_TOPIC):
                    publisher_seen = True  # something publishes it: wait for its latched message
                    until = max(until, time.monotonic() + timeout_s)
                if time.monotonic() > next_log:
                    self.get_logger().info(f"waiting for {DESCRIPTION_TOPIC} ({until - time.monotonic():.0f} s left)")
                    next_log += DESCRIPTION_LOG_EVERY_S
                executor.spin_once(timeout_sec=0.1)
        finally:
            executor.remove_node(self)
            self.destroy_subscription(subscription)
        if received:
            self.get_logger().info(f"robot from {DESCRIPTION_TOPIC} ({len(received[0])} characters)")
            return received[0]
        if required:
            raise InvalidInputError(f"robot_description_semantic is set but nothing published {DESCRIPTION_TOPIC} "
                                    f"in {timeout_s:.0f} s (start robot_state_publisher, or pass robot_description)")
        if publisher_seen:
            raise InvalidInputError(f"{DESCRIPTION_TOPIC} has a publisher but sent nothing in {timeout_s:.0f} s")
        return ""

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
        spec = self.robot.spec
        frames = {**settings.static_frames, spec.base_link: (0.0, 0.0, 0.0)}
        self.reader = RequestReader(spec, frames, settings.group_name or spec.group_name, settings.position_only_ik)
        self.scene_tune_default_s = settings.scene_tune_default_s
        if settings.collision_padding != self.service.world.padding:
            self.service.set_padding(settings.collision_padding)
        self.service.reconfigure(settings.service)

    # ---- IK services -------------------------------------------------------------------------
    def _query(self, target: torch.Tensor, n: int, timeout_s: float, received: float, **fields) -> IKQuery:
        """The typed request (the one validation); a bad one is a RequestError with the part's MoveIt code."""
        try:
            return self.service.query(target, n, timeout_s, received=received, **fields)
        except InvalidQueryError as error:
            raise RequestError.from_query(error) from None

    def _solve(self, query: IKQuery) -> Answer:
        """Queue the request and wait for its answer in this (blocking pool's) thread. The scheduler
        answers every ticket by its deadline."""
        return self.service.submit_query(query).wait(query.budget.timeout_s + 10.0)

    def _compute_ik(self, request: GetPositionIK.Request, received: float, reply: Reply) -> None:
        """Read and queue the request, and return: its answer is replied when the solver gives it."""
        ik = request.ik_request
        try:
            reader = self.reader
            fields = reader.position_ik(ik)
            ticket = self.service.submit_query(self._query(fields.pop("target"), 1, reader.timeout(ik.timeout), received, **fields))
        except RequestError as error:
            code = error.as_code()
        except MaceError as error:
            code = error_code(MoveItErrorCodes.FAILURE, str(error))
        else:
            ticket.add_done_callback(lambda answer: reply(lambda: self._ik_response(answer)))
            return
        reply(lambda: GetPositionIK.Response(error_code=code))

    def _ik_response(self, answer: Answer) -> GetPositionIK.Response:
        response = GetPositionIK.Response(error_code=answer_code(answer))
        if answer.ok:
            response.solution.joint_state = joint_state(self.robot.spec.joint_names, answer.result.solutions[0],
                                                        self.get_clock().now().to_msg())
        return response

    def _compute_ik_batch(self, request: GetPositionIKBatch.Request, received: float) -> GetPositionIKBatch.Response:
        """Every goal as compute_ik takes it, queued together under one budget (the solver shares its
        sampling and refinement passes among them); each gets its own answer or error code."""
        response, goals, reader = GetPositionIKBatch.Response(), request.ik_requests, self.reader
        codes: list[MoveItErrorCodes | None] = [None] * len(goals)
        queries: list[tuple[int, IKQuery]] = []  # (goal, its query)
        waiting: list[tuple[int, IKQuery, Any]] = []  # (goal, query, its ticket)
        try:
            timeout = reader.timeout(request.timeout)
            if len(goals) > MAX_BATCH_GOALS:
                raise RequestError(MoveItErrorCodes.FAILURE, f"{len(goals)} goals in one batch; at most {MAX_BATCH_GOALS}")
        except RequestError as error:
            codes = [error.as_code()] * len(goals)
        else:
            reserve = self._batch_reply.reserve_s(len(goals), self.service.config.reply_reserve_s)
            for i, fields in enumerate(reader.position_iks(goals)):
                if isinstance(fields, RequestError):
                    codes[i] = fields.as_code()
                    continue
                try:
                    queries.append((i, self._query(fields.pop("target"), 1, timeout, received, rows=BATCH_GOAL_ROWS,
                                                   reply_reserve_s=reserve, **fields)))
                except RequestError as error:
                    codes[i] = error.as_code()
                except MaceError as error:
                    codes[i] = error_code(MoveItErrorCodes.FAILURE, str(error))
            tickets = self.service.submit_queries([query for _, query in queries])  # queued together: the solver takes them at once
            waiting = [(i, query, ticket) for (i, query), ticket in zip(queries, tickets)]
        solutions: list[RobotState | None] = [None] * len(goals)
        position_errors, orientation_errors = [math.nan] * len(goals), [math.nan] * len(goals)
        stamp, names = self.get_clock().now().to_msg(), self.robot.spec.joint_names
        versions = []
        answers = [(i, ticket.wait(query.budget.timeout_s + 10.0)) for i, query, ticket in waiting]
        building = time.monotonic()  # from the last answer on, this reply is the edge's to build
        for i, answer in answers:
            codes[i] = answer_code(answer)
            if answer.ok:
                result = answer.result
                solutions[i] = RobotState(joint_state=joint_state(names, result.solutions[0], stamp))
                position_errors[i] = float(result.errors[0])
                if result.orientation_errors is not None:
                    orientation_errors[i] = float(result.orientation_errors[0])
                versions.append(answer.scene_version)
        response.solutions = [solution or RobotState() for solution in solutions]
        response.error_codes = codes
        response.position_errors, response.orientation_errors = position_errors, orientation_errors
        response.scene_version = max(versions, default=self.service.scene_version)
        self._batch_reply.observe(len(goals), time.monotonic() - building)
        return response

    def _sample_ik(self, request: SampleIK.Request, received: float) -> SampleIK.Response:
        response, reader = SampleIK.Response(), self.reader
        try:
            target = reader.target(request.target.header.frame_id, request.target.point)
            rotation = reader.rotation(request.orientation) if request.full_pose else None
            query = self._query(target, request.num_solutions, reader.timeout(request.timeout), received,
                                avoid_collisions=request.avoid_collisions, use_tuned=request.use_tuned,
                                seed_q=reader.seed(request.seed.joint_state), raw_check=SAMPLE_RAW_CHECKS, rotation=rotation)
            answer = self._solve(query)
            response.scene_version = answer.scene_version
            code = answer_code(answer)
            if answer.result is not None:
                result = answer.result
                stamp = self.get_clock().now().to_msg()
                response.solutions = [joint_state(self.robot.spec.joint_names, q, stamp) for q in result.solutions]
                response.position_errors = [float(e) for e in result.errors]
                if result.orientation_errors is not None:
                    response.orientation_errors = [float(e) for e in result.orientation_errors]
                code.message += f" [{result.stats.summary()}]"
            response.error_code = code
        except RequestError as error:
            response.error_code = error.as_code()
        except MaceError as error:
            response.error_code = error_code(MoveItErrorCodes.FAILURE, str(error))
        return response

    def _publish_markers(self) -> None:
        self.markers.publish(list(self.service.world.obstacles().values()))

    def destroy_node(self) -> None:
        self.requests.stop()
        self.service.shutdown()
        self.requests_node.destroy_node()
        super().destroy_node()


def _spin_until_shutdown(executor: MultiThreadedExecutor) -> None:
    """Spin until the context shuts down (SIGINT). A shutdown that lands while the executor builds its
    wait set surfaces as RCLError ("the given context is not valid") instead of
    ExternalShutdownException: that is the same end, not a failure."""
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
    # Start-up leaves ~480,000 objects (torch, the descriptions, the meshes, ROS types) that live as
    # long as the node; a full collection walked them all: 200-225 ms pauses, one every few batches of
    # 1,000 goals. Frozen, that collection takes ~8 ms.
    gc.freeze()
    # The solver thread computes while other threads take requests and send answers: with the
    # default 5 ms switch interval each hand-over of the interpreter lock can cost an answer 5 ms.
    sys.setswitchinterval(0.001)
    # The IK requests have a thread of their own (`ServiceLoop`, started by the node); everything else
    # (scene edits, parameters, tune goals, one thread blocked while a tune runs) shares a small executor.
    executor = MultiThreadedExecutor(num_threads=OTHER_THREADS)
    executor.add_node(node)
    try:
        _spin_until_shutdown(executor)
    except KeyboardInterrupt:
        pass
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
