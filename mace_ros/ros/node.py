"""`ik_server`: the rclpy node. A thin adapter from ROS interfaces to `IKService`.

Each service has its own callback group and the node spins on a MultiThreadedExecutor, so requests
are answered while a tuning job runs in the service's worker thread.
"""

from __future__ import annotations

import math
import sys

import rclpy
import torch
from geometry_msgs.msg import Point, PointStamped
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import ColorRGBA
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

from mace_ros.errors import InvalidInputError, MaceError, UnknownFrameError, UnknownObjectError
from mace_ros.ik.solver import SolveOptions, SolveResult
from mace_ros.mace import Progress, TunerConfig
from mace_ros.paths import DEFAULT_PRIOR
from mace_ros.prior.checkpoint import load_prior
from mace_ros.ros.conversions import duration_to_seconds, edit_from_msg, joint_state, seed_from_joint_state
from mace_ros.service.ik_service import IKService, ServiceConfig, TuneJob
from mace_ros.world.collision import CollisionWorld
from mace_ros.world.robot import DEFAULT_ROBOT_CONFIG, RobotModel
from mace_ros.world.shapes import Primitive
from mace_ros_interfaces.action import Tune
from mace_ros_interfaces.msg import CollisionObject, IKSolutions, MoveItErrorCodes
from mace_ros_interfaces.srv import ApplyCollisionObjects, GetPositionIK, SampleIK

SOURCE = "mace_ik_server"


def error_code(val: int, message: str) -> MoveItErrorCodes:
    return MoveItErrorCodes(val=val, message=message, source=SOURCE)


class RequestError(Exception):
    """A request the node refuses, with the MoveIt error code to answer."""

    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


class IKServerNode(Node):
    def __init__(self, node_name: str = "mace_ik_server", **kwargs):
        super().__init__(node_name, **kwargs)
        self._declare_parameters()
        p = self._params()
        torch.set_num_threads(max(1, int(p["torch_threads"])))
        robot_config = p["robot_config"] or str(DEFAULT_ROBOT_CONFIG)
        self.robot = RobotModel.from_config(robot_config, device=p["device"], base_link=p["base_link"], tip_link=p["tip_link"])
        prior = load_prior(p["prior_checkpoint"] or DEFAULT_PRIOR, self.robot.spec, device=p["device"]).set_precision(p["prior_precision"])
        world = CollisionWorld(self.robot, padding=p["collision_padding"])
        tuner = TunerConfig(
            n_samples=p["mace.n_samples"], quantile=p["mace.quantile"], steps_per_iteration=p["mace.steps_per_iteration"],
            lr=p["mace.learning_rate"], time_budget_s=p["mace.default_time_budget"],
        )
        self.config = ServiceConfig(
            tuner=tuner,
            default_time_budget_s=p["mace.default_time_budget"],
            default_target_success_rate=p["mace.default_target_success_rate"],
            default_timeout_s=p["default_timeout"],
            max_solutions=p["max_solutions"],
            cache_size=p["cache_size"],
            solve=SolveOptions(position_tolerance=p["position_tolerance"]),
            goal_solutions=p["goal_solutions"],
        )
        self.group_name = p["group_name"]
        self.static_frames = self._parse_frames(p["static_frames"])
        self.service = IKService(world, prior, self.config)
        self.rejected_messages = 0
        self._warm_up()

        reliable_latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.solutions_pub = self.create_publisher(IKSolutions, "~/solutions", reliable_latched)
        self.markers_pub = self.create_publisher(MarkerArray, "~/markers", reliable_latched)
        scene_group = MutuallyExclusiveCallbackGroup()
        self.create_subscription(
            CollisionObject, "collision_object", self._on_collision_object,
            QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE),
            callback_group=scene_group,
        )
        self.create_subscription(PointStamped, "~/goal", self._on_goal, 10, callback_group=MutuallyExclusiveCallbackGroup())
        self.create_service(GetPositionIK, "compute_ik", self._compute_ik, callback_group=ReentrantCallbackGroup())
        self.create_service(SampleIK, "~/sample_ik", self._sample_ik, callback_group=ReentrantCallbackGroup())
        self.create_service(ApplyCollisionObjects, "~/apply_collision_objects", self._apply, callback_group=scene_group)
        self.create_service(Trigger, "~/clear_scene", self._clear, callback_group=scene_group)
        self._action = ActionServer(
            self, Tune, "~/tune", execute_callback=self._execute_tune, goal_callback=self._accept_tune,
            cancel_callback=lambda _: CancelResponse.ACCEPT, callback_group=ReentrantCallbackGroup(),
        )
        self.service.scene_listeners.append(lambda version: self._publish_markers())
        self._publish_markers()
        self.get_logger().info(
            f"ready: {self.robot.spec.name} {self.robot.spec.base_link}->{self.robot.spec.tip_link}, prior "
            f"{p['prior_checkpoint'] or DEFAULT_PRIOR} ({prior.compute_dtype}), device {p['device']}"
        )

    # ---- parameters --------------------------------------------------------------------------
    def _declare_parameters(self) -> None:
        defaults = {
            "robot_config": "", "base_link": "panda_link0", "tip_link": "panda_hand", "group_name": "panda_arm",
            "prior_checkpoint": "", "prior_precision": "auto", "device": "cpu", "torch_threads": 2, "position_tolerance": 0.001,
            "collision_padding": 0.01, "default_timeout": 0.1, "max_solutions": 256, "cache_size": 16,
            "static_frames": [""], "mace.n_samples": 256, "mace.quantile": 0.0625, "mace.steps_per_iteration": 4,
            "mace.learning_rate": 0.0005, "mace.default_time_budget": 3.0, "mace.default_target_success_rate": 0.95,
            "goal_solutions": 8,
        }
        for name, value in defaults.items():
            self.declare_parameter(name, value)

    def _params(self) -> dict:
        p = {name: self.get_parameter(name).value for name in self._parameters}
        checks = [
            (p["position_tolerance"] > 0, "position_tolerance must be > 0"),
            (p["collision_padding"] >= 0, "collision_padding must be >= 0"),
            (p["default_timeout"] > 0, "default_timeout must be > 0"),
            (1 <= p["max_solutions"] <= 100_000, "max_solutions must be in [1, 100000]"),
            (p["cache_size"] >= 1, "cache_size must be >= 1"),
            (p["mace.default_time_budget"] > 0, "mace.default_time_budget must be > 0"),
            (0 <= p["mace.default_target_success_rate"] <= 1, "mace.default_target_success_rate must be in [0, 1]"),
            (p["device"] == "cpu" or p["device"].startswith("cuda"), "device must be 'cpu' or 'cuda[:N]'"),
            (p["prior_precision"] in ("auto", "float32", "bfloat16"), "prior_precision must be auto, float32 or bfloat16"),
        ]
        for ok, message in checks:
            if not ok:
                raise InvalidInputError(f"parameter error: {message}")
        return p

    def _parse_frames(self, entries: list[str]) -> dict[str, tuple[float, float, float]]:
        frames = {"": (0.0, 0.0, 0.0), self.robot.spec.base_link: (0.0, 0.0, 0.0)}
        for entry in entries:
            if not entry.strip():
                continue
            parts = entry.split()
            if len(parts) != 4:
                raise InvalidInputError(f"static_frames entry {entry!r} must be 'name x y z'")
            frames[parts[0]] = tuple(float(v) for v in parts[1:])
        return frames

    def _warm_up(self) -> None:
        """Pay one-off costs (optimiser imports, first allocations) before the first request."""
        target = self.robot.tip_position(torch.tensor([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]))[0]
        self.service.solve(target, timeout_s=0.5)
        from mace_ros.ik.score import IKScore, TargetConditioned
        from mace_ros.mace import MaceTuner

        MaceTuner(TunerConfig(n_samples=16, max_iterations=1)).tune(TargetConditioned(self.service.prior, target), IKScore(self.robot, self.service.world, target))

    # ---- conversions -------------------------------------------------------------------------
    def _to_base(self, frame_id: str) -> tuple[float, float, float]:
        if frame_id in self.static_frames:
            return self.static_frames[frame_id]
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

    def _solve_code(self, result: SolveResult, source: str) -> MoveItErrorCodes:
        if result.ok:
            return error_code(MoveItErrorCodes.SUCCESS, f"{result.message} from the {source}")
        return error_code(MoveItErrorCodes.NO_IK_SOLUTION, f"no IK solution ({result.status.value}): {result.message}")

    # ---- services ----------------------------------------------------------------------------
    def _compute_ik(self, request: GetPositionIK.Request, response: GetPositionIK.Response) -> GetPositionIK.Response:
        ik = request.ik_request
        try:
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
            seed = self._seed(ik.robot_state.joint_state)
            result, source = self.service.solve(
                target, 1, self._timeout(ik.timeout), avoid_collisions=ik.avoid_collisions, use_tuned=True, seed_q=seed
            )
            response.error_code = self._solve_code(result, source)
            if result.ok:
                response.solution.joint_state = joint_state(self.robot.spec.joint_names, result.solutions[0], self.get_clock().now().to_msg())
        except RequestError as error:
            response.error_code = error_code(error.code, str(error))
        except MaceError as error:
            response.error_code = error_code(MoveItErrorCodes.FAILURE, str(error))
        return response

    def _sample_ik(self, request: SampleIK.Request, response: SampleIK.Response) -> SampleIK.Response:
        try:
            n = request.num_solutions
            if n < 1 or n > self.config.max_solutions:
                raise RequestError(MoveItErrorCodes.FAILURE, f"num_solutions must be in [1, {self.config.max_solutions}] (max_solutions), got {n}")
            target = self._target(request.target.header.frame_id, request.target.point)
            seed = self._seed(request.seed.joint_state)
            result, source = self.service.solve(
                target, n, self._timeout(request.timeout), avoid_collisions=request.avoid_collisions,
                use_tuned=request.use_tuned, seed_q=seed, raw_check=16,
            )
            stamp = self.get_clock().now().to_msg()
            response.solutions = [joint_state(self.robot.spec.joint_names, q, stamp) for q in result.solutions]
            response.position_errors = [float(e) for e in result.errors]
            code = self._solve_code(result, source)
            s = result.stats
            code.message += (f" [sampled {s.get('sampled', 0)}, raw collision-free {s.get('raw_collision_free', 0)}/"
                             f"{s.get('raw_checked', 0)}, converged {s.get('converged', 0)}, checked {s.get('checked', 0)}, "
                             f"collision-free {s.get('collision_free', 0)}]")
            response.error_code = code
        except RequestError as error:
            response.error_code = error_code(error.code, str(error))
        except MaceError as error:
            response.error_code = error_code(MoveItErrorCodes.FAILURE, str(error))
        return response

    def _edits(self, objects) -> list:
        return [edit_from_msg(o, self._to_base) for o in objects]

    def _apply(self, request: ApplyCollisionObjects.Request, response: ApplyCollisionObjects.Response):
        try:
            version = self.service.apply(self._edits(request.objects))
            response.success, response.message = True, f"applied {len(request.objects)} objects"
        except (InvalidInputError, UnknownObjectError) as error:
            version = self.service.scene_version
            response.success, response.message = False, f"nothing applied: {error}"
        response.scene_version = version
        return response

    def _clear(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        version = self.service.clear()
        response.success, response.message = True, f"scene cleared (version {version})"
        return response

    def _on_collision_object(self, msg: CollisionObject) -> None:
        try:
            self.service.apply(self._edits([msg]))
        except (InvalidInputError, UnknownObjectError) as error:
            self.rejected_messages += 1
            self.get_logger().warning(f"rejected collision_object #{self.rejected_messages} ({msg.id!r}): {error}")

    # ---- tuning ------------------------------------------------------------------------------
    def _on_goal(self, msg: PointStamped) -> None:
        try:
            target = self._target(msg.header.frame_id, msg.point)
            self.service.submit_goal(target, on_done=self._publish_goal_solutions)
        except (RequestError, MaceError) as error:
            self.rejected_messages += 1
            self.get_logger().warning(f"rejected ~/goal #{self.rejected_messages}: {error}")

    def _publish_goal_solutions(self, job: TuneJob) -> None:
        if job.result is None or job.cancelled or job.scene_version != self.service.scene_version:
            return  # superseded, or the scene changed meanwhile: the re-tune will publish
        result, _ = self.service.solve(job.target, self.config.goal_solutions, self.config.default_timeout_s * 5)
        msg = IKSolutions()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.header.frame_id = self.robot.spec.base_link
        msg.target = Point(x=float(job.target[0]), y=float(job.target[1]), z=float(job.target[2]))
        msg.solutions = [joint_state(self.robot.spec.joint_names, q) for q in result.solutions]
        msg.position_errors = [float(e) for e in result.errors]
        msg.success_rate = float(job.result.success_rate)
        msg.scene_version = job.scene_version
        self.solutions_pub.publish(msg)
        self._publish_markers(result.solutions)

    def _tune_request(self, goal: Tune.Goal) -> tuple[torch.Tensor, TunerConfig]:
        target = self._target(goal.target.header.frame_id, goal.target.point)
        budget = duration_to_seconds(goal.time_budget)
        try:
            config = self.service.tuner_config(budget, goal.max_iterations, goal.target_success_rate)
        except InvalidInputError as error:
            raise RequestError(MoveItErrorCodes.FAILURE, str(error)) from None
        return target, config

    def _accept_tune(self, goal: Tune.Goal) -> GoalResponse:
        try:
            self._tune_request(goal)
        except RequestError as error:
            self.get_logger().warning(f"rejected tune goal: {error}")
            return GoalResponse.REJECT
        return GoalResponse.ACCEPT

    def _execute_tune(self, goal_handle) -> Tune.Result:
        result = Tune.Result()
        try:
            target, config = self._tune_request(goal_handle.request)
        except RequestError as error:
            goal_handle.abort()
            result.error_code = error_code(error.code, str(error))
            return result

        def progress(p: Progress) -> None:
            if goal_handle.is_cancel_requested:
                job.cancel()
                return
            goal_handle.publish_feedback(
                Tune.Feedback(iteration=p.iteration, success_rate=p.success_rate, elite_threshold=p.elite_threshold,
                              best_position_error=p.best_error if math.isfinite(p.best_error) else -1.0)
            )

        job = TuneJob(target, config, "action", on_progress=progress)
        self.service.submit(job)
        while not job.wait(0.05):
            if goal_handle.is_cancel_requested:
                job.cancel()
        tuned = job.result
        if job.error:
            goal_handle.abort()
            result.error_code = error_code(MoveItErrorCodes.FAILURE, job.error)
            return result
        if goal_handle.is_cancel_requested or job.cancel_requested:
            goal_handle.canceled()
            result.error_code = error_code(MoveItErrorCodes.PREEMPTED, "tuning cancelled")
            if tuned is not None:
                result.iterations, result.elapsed_s = tuned.iterations, tuned.elapsed_s
            return result
        result.success_rate, result.mean_score = tuned.success_rate, tuned.mean_score
        result.iterations, result.elapsed_s = tuned.iterations, tuned.elapsed_s
        if tuned.reached_target:
            result.error_code = error_code(MoveItErrorCodes.SUCCESS, f"target success rate reached after {tuned.iterations} iterations")
        else:
            result.error_code = error_code(MoveItErrorCodes.TIMED_OUT, f"budget spent after {tuned.iterations} iterations; posterior cached")
        goal_handle.succeed()
        return result

    # ---- visualisation -----------------------------------------------------------------------
    def _publish_markers(self, solutions: torch.Tensor | None = None) -> None:
        markers = MarkerArray()
        clear = Marker(action=Marker.DELETEALL)
        markers.markers.append(clear)
        frame = self.robot.spec.base_link
        for k, obstacle in enumerate(self.service.world.obstacles().values()):
            for j, (shape, pose) in enumerate(obstacle.shapes_in_base()):
                m = Marker(ns=obstacle.id, id=j, action=Marker.ADD, color=ColorRGBA(r=0.3, g=0.4, b=0.9, a=0.6))
                m.header.frame_id = frame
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
                markers.markers.append(m)
        if solutions is not None and len(solutions):
            tips = Marker(ns="solutions", id=0, type=Marker.SPHERE_LIST, action=Marker.ADD, color=ColorRGBA(g=0.9, a=1.0))
            tips.header.frame_id = frame
            tips.scale.x = tips.scale.y = tips.scale.z = 0.02
            tips.points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in self.robot.tip_position(solutions).tolist()]
            markers.markers.append(tips)
        self.markers_pub.publish(markers)

    def destroy_node(self) -> None:
        self.service.shutdown()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args)
    try:
        node = IKServerNode()
    except MaceError as error:
        print(f"ik_server: {error}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    executor = MultiThreadedExecutor(num_threads=6)
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
