"""Tuning over ROS: the `~/tune` and `~/tune_scene` actions, and the `~/goal` / `~/pose_goal` topics
whose tuned answers are published on `~/solutions`.

An accepted goal waits in the service's tune queue holding no executor thread; it starts executing
(one thread, blocked on its job) when the tuning thread starts its job, or once the job is over if it
never ran. Every goal ends with a result that says what happened, a refusal included.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import torch
from geometry_msgs.msg import Point, PointStamped, PoseStamped
from moveit_msgs.msg import MoveItErrorCodes
from rclpy.action import ActionServer, CancelResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from mace_ros.errors import InvalidInputError, MaceError
from mace_ros.mace import Progress, TunerConfig
from mace_ros.mace.scene_tuner import Region
from mace_ros.ros.conversions import duration_to_seconds, joint_state, rotation_to_msg
from mace_ros.ros.markers import SceneMarkers
from mace_ros.ros.parameters import MAX_SCENE_TUNE_S
from mace_ros.ros.requests import RequestError, RequestReader, error_code
from mace_ros.service.ik_service import IKService, UnreachableTargetError
from mace_ros.service.tune_queue import SceneTuneGoal, TuneJob
from mace_ros_interfaces.action import Tune, TuneScene
from mace_ros_interfaces.msg import IKSolutions


class TuneBridge:
    def __init__(self, node: Node, service: IKService, reader: Callable[[], RequestReader], scene_budget_s: Callable[[], float],
                 markers: SceneMarkers):
        """`reader()`: the request reader in force; `scene_budget_s()`: a ~/tune_scene goal's budget when it gives none."""
        self.node, self.service, self.reader, self.scene_budget_s, self.markers = node, service, reader, scene_budget_s, markers
        self.rejected_goals = 0
        self._jobs: dict[bytes, TuneJob | Exception] = {}  # goal id -> its job (for cancel requests) or why it was refused
        self._jobs_lock = threading.Lock()
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.solutions_pub = node.create_publisher(IKSolutions, "~/solutions", latched)
        goals = MutuallyExclusiveCallbackGroup()
        node.create_subscription(PointStamped, "~/goal", self._on_goal, 10, callback_group=goals)
        node.create_subscription(PoseStamped, "~/pose_goal", self._on_pose_goal, 10, callback_group=goals)
        self._tune = ActionServer(node, Tune, "~/tune", execute_callback=self._execute_tune, cancel_callback=self._cancel,
                                  handle_accepted_callback=self._queue_tune, callback_group=ReentrantCallbackGroup())
        self._tune_scene = ActionServer(node, TuneScene, "~/tune_scene", execute_callback=self._execute_tune_scene,
                                        cancel_callback=self._cancel, handle_accepted_callback=self._queue_tune_scene,
                                        callback_group=ReentrantCallbackGroup())

    # ---- ~/goal and ~/pose_goal: tune, then publish the tuned answers ----------------------------
    def _on_goal(self, msg: PointStamped) -> None:
        self._submit_goal("~/goal", lambda: (self.reader().target(msg.header.frame_id, msg.point), None))

    def _on_pose_goal(self, msg: PoseStamped) -> None:
        reader = self.reader()
        self._submit_goal("~/pose_goal", lambda: (reader.target(msg.header.frame_id, msg.pose.position),
                                                  reader.rotation(msg.pose.orientation)))

    def _submit_goal(self, topic: str, parse) -> None:
        try:
            target, rotation = parse()
            self.service.submit_goal(target, on_done=self._publish_goal_solutions, rotation=rotation)
        except (RequestError, MaceError) as error:
            self.rejected_goals += 1
            self.node.get_logger().warning(f"rejected {topic} #{self.rejected_goals}: {error}")

    def _publish_goal_solutions(self, job: TuneJob) -> None:
        """Runs in the tuning thread when a goal job ends; it may block there on the solve."""
        if job.result is None or job.cancelled or not job.result.cached:
            return  # superseded, or the scene changed meanwhile: the re-tune will publish
        config = self.service.config
        answer = self.service.solve(job.target, config.goal_solutions, config.default_timeout_s * 5, rotation=job.rotation)
        if answer.result is None or answer.scene_version != job.scene_version:
            return
        robot = self.service.robot.spec
        msg = IKSolutions()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        msg.header.frame_id = robot.base_link
        msg.target = Point(x=float(job.target[0]), y=float(job.target[1]), z=float(job.target[2]))
        msg.solutions = [joint_state(robot.joint_names, q) for q in answer.result.solutions]
        msg.position_errors = [float(e) for e in answer.result.errors]
        if job.rotation is not None:
            msg.full_pose, msg.orientation = True, rotation_to_msg(job.rotation)
            msg.orientation_errors = [float(e) for e in answer.result.orientation_errors]
        msg.success_rate = float(job.result.success_rate)
        msg.scene_version = answer.scene_version
        self.solutions_pub.publish(msg)
        self.markers.publish(list(self.service.world.obstacles().values()), answer.result.solutions)

    # ---- the actions' goals as jobs --------------------------------------------------------------
    def _tune_request(self, goal: Tune.Goal) -> tuple[torch.Tensor, torch.Tensor | None, TunerConfig]:
        reader = self.reader()
        target = reader.target(goal.target.header.frame_id, goal.target.point)
        rotation = reader.rotation(goal.orientation) if goal.full_pose else None
        try:
            config = self.service.tuner_config(duration_to_seconds(goal.time_budget), goal.max_iterations, goal.target_success_rate)
        except InvalidInputError as error:
            raise RequestError(MoveItErrorCodes.FAILURE, str(error)) from None
        return target, rotation, config

    def _scene_tune_request(self, goal: TuneScene.Goal) -> SceneTuneGoal:
        low, high = (tuple(float(v) for v in (p.x, p.y, p.z)) for p in (goal.region_min, goal.region_max))
        budget = duration_to_seconds(goal.time_budget) or self.scene_budget_s()
        if not 0 < budget <= MAX_SCENE_TUNE_S:
            raise RequestError(MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS, f"time_budget must be in (0, {MAX_SCENE_TUNE_S:.0f}] s, got {budget}")
        if goal.full_pose and self.service.pose_prior is None:
            raise RequestError(MoveItErrorCodes.FAILURE, "full_pose: this node has no pose prior to tune")
        try:
            region = None if low == high else Region(low, high)
        except InvalidInputError as error:
            raise RequestError(MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS, str(error)) from None
        return SceneTuneGoal(region, goal.full_pose, budget)

    def _queue_tune(self, goal_handle) -> None:
        def publish(p: Progress) -> None:
            goal_handle.publish_feedback(Tune.Feedback(
                iteration=p.iteration, success_rate=p.success_rate, elite_threshold=p.elite_threshold,
                best_position_error=p.best_error if math.isfinite(p.best_error) else -1.0))

        def make(on_start) -> TuneJob:
            target, rotation, config = self._tune_request(goal_handle.request)
            return TuneJob(target, config, "action", rotation=rotation, on_progress=publish, on_start=on_start)

        self._queue(goal_handle, make)

    def _queue_tune_scene(self, goal_handle) -> None:
        def publish(p) -> None:
            goal_handle.publish_feedback(TuneScene.Feedback(iteration=p.iteration, success_rate=p.success_rate, elapsed_s=p.elapsed_s))

        def make(on_start) -> TuneJob:
            return TuneJob(None, None, "action", scene=self._scene_tune_request(goal_handle.request), on_progress=publish,
                           on_start=on_start)

        self._queue(goal_handle, make)

    def _queue(self, goal_handle, make_job) -> None:
        """Queue the goal's job; the goal executes once its job starts (or ends without running).

        Not an awaiting coroutine: rclpy's MultiThreadedExecutor runs those again on every wake and
        keeps each run in a list it scans on every wake (a third of the node's CPU under load)."""
        key = bytes(goal_handle.goal_id.uuid)
        started = threading.Lock()

        def execute_once(_: TuneJob | None = None) -> None:
            if started.acquire(blocking=False):
                goal_handle.execute()

        try:
            job = make_job(execute_once)
            with self._jobs_lock:
                self._jobs[key] = job
            self.service.submit(job)
        except Exception as error:  # refused (bad goal, full queue, shutting down) or a bug: the goal still gets its result
            if not isinstance(error, (RequestError, MaceError)):
                self.node.get_logger().error(f"tune goal failed before it was queued: {type(error).__name__}: {error}")
            with self._jobs_lock:
                self._jobs[key] = error
            execute_once()
            return
        job.add_done_callback(execute_once)

    def _cancel(self, goal_handle) -> CancelResponse:
        with self._jobs_lock:
            job = self._jobs.get(bytes(goal_handle.goal_id.uuid))
        if isinstance(job, TuneJob):
            self.service.cancel(job)
        return CancelResponse.ACCEPT

    # ---- results ---------------------------------------------------------------------------------
    def _execute_tune(self, goal_handle) -> Tune.Result:
        return self._execute(goal_handle, Tune.Result(), self._tune_figures, self._tune_result)

    def _execute_tune_scene(self, goal_handle) -> TuneScene.Result:
        return self._execute(goal_handle, TuneScene.Result(), self._scene_tune_figures, self._scene_tune_result)

    def _execute(self, goal_handle, result, figures, finish):
        """Wait for the goal's job; `figures(result, job)` fills in what it measured, `finish(goal_handle,
        job, result)` says how a job that ran to its end ended."""
        key = bytes(goal_handle.goal_id.uuid)
        with self._jobs_lock:
            job = self._jobs[key]
            if isinstance(job, Exception):
                del self._jobs[key]
        if isinstance(job, Exception):
            code = getattr(job, "code", MoveItErrorCodes.NO_IK_SOLUTION if isinstance(job, UnreachableTargetError) else MoveItErrorCodes.FAILURE)
            self.node.get_logger().warning(f"refused tune goal: {job}")
            goal_handle.abort()
            result.error_code = error_code(code, str(job))
            return result
        try:
            if goal_handle.is_cancel_requested:  # a cancel that came before the job was registered
                self.service.cancel(job)
            job.wait()
        finally:
            with self._jobs_lock:
                self._jobs.pop(key, None)
        figures(result, job)
        if job.error:
            goal_handle.abort()
            result.error_code = error_code(MoveItErrorCodes.FAILURE, f"tuning failed: {job.error}")
            return result
        if job.cancel_requested:
            return self._cancelled(goal_handle, result)
        return finish(goal_handle, job, result)

    @staticmethod
    def _tune_figures(result: Tune.Result, job: TuneJob) -> None:
        if job.result is not None:
            summary = job.result
            result.success_rate, result.mean_score = summary.success_rate, summary.mean_score
            result.iterations, result.elapsed_s = summary.iterations, summary.elapsed_s

    @staticmethod
    def _scene_tune_figures(result: TuneScene.Result, job: TuneJob) -> None:
        if job.result is not None:
            outcome = job.result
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

    def _scene_tune_result(self, goal_handle, job: TuneJob, result: TuneScene.Result) -> TuneScene.Result:
        outcome = job.result
        if outcome.iterations == 0:
            why = "the scene has no obstacles: nothing to tune for" if not self.service.world.scene.obstacles else \
                "the scene changed before an iteration ended (send the goal again)"
            goal_handle.abort()
            result.error_code = error_code(MoveItErrorCodes.FAILURE, why)
            return result
        judged = ("on the validation targets" if outcome.judged_on == "validation" else
                  "on its fresh tuning draws beside the prior's, the validation targets being too rarely solved")
        if outcome.published:
            served = f"the scene model serves this scene's requests (it beat the prior {judged})"
        elif outcome.serving:
            served = (f"this run's model does not serve (it did not beat the prior by two standard errors {judged}); "
                      "an earlier run's scene model still serves this scene's requests")
        else:
            served = (f"the scene model does not serve: it did not beat the prior by two standard errors {judged}, "
                      "or the scene changed")
        result.error_code = error_code(MoveItErrorCodes.SUCCESS, f"{outcome.iterations} iterations in {outcome.elapsed_s:.1f} s: "
                                       f"valid raw samples {outcome.success_before:.2f} -> {outcome.success_after:.2f}; {served}")
        goal_handle.succeed()
        return result

    @staticmethod
    def _cancelled(goal_handle, result):
        """PREEMPTED, with what the job measured before it stopped."""
        # The action server marks the goal CANCELING just after our cancel callback returns; the job
        # may finish first. rclpy offers no hook for that transition: wait for it (microseconds).
        until = time.monotonic() + 1.0
        while not goal_handle.is_cancel_requested and time.monotonic() < until:
            time.sleep(0.001)
        if goal_handle.is_cancel_requested:
            goal_handle.canceled()
        else:
            goal_handle.abort()
        result.error_code = error_code(MoveItErrorCodes.PREEMPTED, "tuning cancelled")
        return result
