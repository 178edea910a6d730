"""Building the engine (robot, priors, collision world, solver process, service) from typed
launch parameters: the node calls it once, tests and benches call it without ROS."""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from mace_ros.errors import InvalidInputError
from mace_ros.paths import MODELS_DIR, portable
from mace_ros.prior.checkpoint import load_prior
from mace_ros.service.ik_service import IKService, ServiceConfig
from mace_ros.service.solver_pool import SolverPool
from mace_ros.service.solver_process import EngineSpec, pin_threads, split_cpus
from mace_ros.world.collision import CollisionWorld
from mace_ros.world.description import robot_config_from_description
from mace_ros.world.robot import DEFAULT_ROBOT_CONFIG, RobotModel


@dataclass(frozen=True)
class EngineParameters:
    """What is read once at launch. Empty strings take the shipped robot's and priors' own values."""

    robot_config: str = ""  # config/<robot>.yaml; "": the Panda, unless a description is given
    robot_description: str = ""  # URDF text (MoveIt's parameter); wins over robot_config
    robot_description_semantic: str = ""  # SRDF text: the group's chain, disabled pairs, named poses
    description_search_path: tuple[str, ...] = ()  # folders holding the packages `package://` URIs name
    base_link: str = ""  # "": the robot config's (or the SRDF group's)
    tip_link: str = ""
    group_name: str = ""  # the SRDF group whose chain is served ("": its first chain)
    device: str = "cpu"  # or cuda[:N]
    prior_checkpoint: str = ""  # "": the shipped position prior of the robot (models/<robot>_prior.pt)
    pose_prior_checkpoint: str = ""  # "": the shipped full-pose prior of the robot, if there is one
    prior_precision: str = "auto"
    compiled_kernels: bool = True  # numba kernels for refinement and sampling on the CPU
    solver_process: bool = True  # solve in a process of its own (its own interpreter lock and core)
    solver_cpus: str = "auto"  # see `split_cpus`
    solver_processes: int = 2  # the first on the solver CPUs, the others on the node's: they take the overflow under load

    def robot_path(self) -> str:
        """The robot config to load: the given one, or one written for the given description."""
        if self.robot_description.strip():
            return str(robot_config_from_description(self.robot_description, self.robot_description_semantic, self.base_link,
                                                     self.tip_link, self.group_name, self.description_search_path))
        return self.robot_config or str(DEFAULT_ROBOT_CONFIG)

    def prior_path(self, robot_name: str) -> str:
        return self.prior_checkpoint or str(MODELS_DIR / f"{robot_name}_prior.pt")

    def pose_prior_path(self, robot_name: str) -> str | None:
        """The pose prior, or None when none is given and none ships for this robot (full-pose
        requests are then drawn from the position prior)."""
        if self.pose_prior_checkpoint:
            return self.pose_prior_checkpoint
        shipped = MODELS_DIR / f"{robot_name}_pose_prior.pt"
        return str(shipped) if shipped.is_file() else None

    def describe(self, robot: RobotModel) -> str:
        """One line for the log: what serves."""
        name, pose = robot.spec.name, self.pose_prior_path(robot.spec.name)
        return (f"{name} {robot.spec.base_link}->{robot.spec.tip_link}, prior {portable(self.prior_path(name))}, "
                f"pose prior {portable(pose) if pose else 'none'}, device {self.device}")


def build_service(engine: EngineParameters, config: ServiceConfig, padding: float) -> IKService:
    """The service and everything it serves with. With `solver_process`, the solver runs in a child
    process (by default on a core of its own) and this process's threads keep the other cores."""
    robot_path = engine.robot_path()
    robot = RobotModel.from_config(robot_path, device=engine.device, base_link=engine.base_link or None,
                                   tip_link=engine.tip_link or None)
    prior_path, pose_prior_path = engine.prior_path(robot.spec.name), engine.pose_prior_path(robot.spec.name)
    if not Path(prior_path).is_file():
        raise InvalidInputError(f"no prior for {robot.spec.name}: {prior_path} does not exist; train one (docs/training.md) "
                                f"and give it as prior_checkpoint")
    priors = [load_prior(path, robot.spec, device=engine.device).set_precision(engine.prior_precision).set_compiled(engine.compiled_kernels)
              if path else None for path in (prior_path, pose_prior_path)]
    world = CollisionWorld(robot, padding=padding)
    solver = None
    if engine.solver_process:
        solver_cpus, node_cpus = split_cpus(engine.solver_cpus, os.sched_getaffinity(0))
        # One CPU only: a second process would only switch with the first on it.
        processes = engine.solver_processes if len(os.sched_getaffinity(0)) > 1 else 1
        # One torch thread in each child: its ops are small, and idle OpenMP threads spin on the core it needs.
        spec = EngineSpec(robot_path, robot.spec.base_link, robot.spec.tip_link, engine.device, prior_path, pose_prior_path,
                          engine.prior_precision, padding, config.solve, torch_threads=1, cpus=solver_cpus)
        solver = SolverPool([spec] + [replace(spec, cpus=node_cpus)] * (processes - 1))
        if node_cpus:
            pin_threads(node_cpus)
    return IKService(world, priors[0], config, pose_prior=priors[1], solver_process=solver)


def warm_up(service: IKService) -> None:
    """Pay one-off costs (first allocations, the tuner's imports) before the first request."""
    from mace_ros.ik.score import tuning_score
    from mace_ros.prior.conditioned import TargetConditioned
    from mace_ros.mace import MaceTuner, TunerConfig

    robot = service.robot
    ready = robot.tip_pose(torch.tensor([robot.spec.ready]))[0]
    target = ready[:3, 3]
    service.solve(target, timeout_s=0.5)
    service.solve(target, timeout_s=0.5, rotation=ready[:3, :3])
    score = tuning_score(service.config.tuning_score, robot, service.world, target)
    MaceTuner(TunerConfig(n_samples=16, max_iterations=1)).tune(TargetConditioned(service.prior, target), score)
