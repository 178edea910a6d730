"""The node's parameters: their schema, and their validation into typed values.

Pure Python (no rclpy): the node declares `PARAMETERS` and hands their values here, and tests build
the same values without ROS. `launch_settings` is what is read once at launch (the engine is built
from it); `settings_from` is what may change while the node runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from mace_ros.errors import InvalidInputError
from mace_ros.ik.refine import RefineOptions
from mace_ros.ik.solver import SolveOptions
from mace_ros.mace import TunerConfig
from mace_ros.service.engine import EngineParameters
from mace_ros.service.ik_service import ServiceConfig
from mace_ros.service.scene_models import SceneTuningConfig

MAX_SCENE_TUNE_S = 3600.0  # a ~/tune_scene goal's budget, at most

# name: (default, why it cannot change while the node runs; "" = it can, and is applied at once)
PARAMETERS: dict[str, tuple[Any, str]] = {
    "robot_config": ("", "the robot model, collision world and prior are built from it"),
    "robot_description": ("", "the robot model, collision world and prior are built from it"),
    "robot_description_semantic": ("", "the robot model, collision world and prior are built from it"),
    "robot_description_timeout": (60.0, "the robot is read once, at launch"),
    "description_search_path": ([""], "meshes are resolved at launch"),
    "base_link": ("", "the kinematic chain is built for it"),
    "tip_link": ("", "the kinematic chain is built for it"),
    "group_name": ("", ""),
    "prior_checkpoint": ("", "the prior is loaded once"),
    "pose_prior_checkpoint": ("", "the pose prior is loaded once"),
    "prior_precision": ("auto", "the prior's layers are cast once"),
    "device": ("cpu", "every tensor and model lives on it"),
    "follow_move_group": (False, "the scene's topics and services are chosen at launch"),
    "executor_threads": (16, "the threads are made at launch"),
    "solver_process": (True, "the solver is started at launch"),
    "solver_cpus": ("auto", "the solver process is pinned at launch"),
    "solver_processes": (2, "the solver processes are started at launch"),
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


@dataclass(frozen=True)
class Settings:
    """Everything the parameters decide that may change while the node runs."""

    service: ServiceConfig
    static_frames: dict[str, tuple[float, float, float]]  # frame -> its offset in the base frame
    group_name: str  # "" until the robot is known: then the robot's group
    torch_threads: int
    collision_padding: float
    position_only_ik: bool  # MoveIt's name: compute_ik ignores the orientation of its pose
    scene_tune_default_s: float  # a ~/tune_scene goal's budget when it gives none


def launch_settings(p: dict[str, Any]) -> EngineParameters:
    """What the engine is built from, read once at launch; InvalidInputError names the first bad value."""
    checks = [
        (p["executor_threads"] >= 4, "executor_threads must be >= 4 (batch and sample requests wait in them)"),
        (p["device"] == "cpu" or p["device"].startswith("cuda"), "device must be 'cpu' or 'cuda[:N]'"),
        (p["prior_precision"] in ("auto", "float32", "bfloat16"), "prior_precision must be auto, float32 or bfloat16"),
        (1 <= p["solver_processes"] <= 8, "solver_processes must be between 1 and 8"),
    ]
    for ok, message in checks:
        if not ok:
            raise InvalidInputError(message)
    return EngineParameters(
        robot_config=p["robot_config"], robot_description=p["robot_description"],
        robot_description_semantic=p["robot_description_semantic"],
        description_search_path=tuple(entry for entry in p["description_search_path"] if entry.strip()),
        base_link=p["base_link"], tip_link=p["tip_link"], group_name=p["group_name"], device=p["device"],
        prior_checkpoint=p["prior_checkpoint"], pose_prior_checkpoint=p["pose_prior_checkpoint"],
        prior_precision=p["prior_precision"], compiled_kernels=p["compiled_kernels"], solver_process=p["solver_process"],
        solver_cpus=p["solver_cpus"], solver_processes=p["solver_processes"],
    )


def settings_from(p: dict[str, Any], base_link: str) -> Settings:
    """Validate a full set of parameter values; InvalidInputError names the first bad one."""
    checks = [
        (p["collision_padding"] >= 0 and math.isfinite(p["collision_padding"]), "collision_padding must be a finite distance >= 0"),
        (p["torch_threads"] >= 1, "torch_threads must be >= 1"),
        (0 < p["scene_model.default_budget"] <= MAX_SCENE_TUNE_S, f"scene_model.default_budget must be in (0, {MAX_SCENE_TUNE_S:.0f}] s"),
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
    service.validate()
    return Settings(service, parse_frames(p["static_frames"], base_link), p["group_name"], p["torch_threads"], p["collision_padding"],
                    p["position_only_ik"], p["scene_model.default_budget"])


def parse_frames(entries: list[str], base_link: str) -> dict[str, tuple[float, float, float]]:
    """`static_frames` entries ('name x y z': a frame translated from the base) as a lookup, the base included."""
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
