"""Building the engine (robot, priors, collision world, solver process, service) from typed
launch parameters: the node calls it once, tests and benches call it without ROS."""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

from mace_ros.paths import DEFAULT_POSE_PRIOR, DEFAULT_PRIOR, portable
from mace_ros.prior.checkpoint import load_prior
from mace_ros.service.ik_service import IKService, ServiceConfig
from mace_ros.service.solver_process import EngineSpec, SolverProcess, pin_threads, split_cpus
from mace_ros.world.collision import CollisionWorld
from mace_ros.world.robot import DEFAULT_ROBOT_CONFIG, RobotModel


@dataclass(frozen=True)
class EngineParameters:
    """What is read once at launch. Empty strings take the shipped robot's and priors' own values."""

    robot_config: str = ""  # config/<robot>.yaml; "": the Panda
    base_link: str = ""  # "": the robot config's
    tip_link: str = ""
    device: str = "cpu"  # or cuda[:N]
    prior_checkpoint: str = ""  # "": the shipped position prior
    pose_prior_checkpoint: str = ""  # "": the shipped full-pose prior
    prior_precision: str = "auto"
    compiled_kernels: bool = True  # numba kernels for refinement and sampling on the CPU
    solver_process: bool = True  # solve in a process of its own (its own interpreter lock and core)
    solver_cpus: str = "auto"  # see `split_cpus`

    @property
    def robot_path(self) -> str:
        return self.robot_config or str(DEFAULT_ROBOT_CONFIG)

    @property
    def prior_path(self) -> str:
        return str(self.prior_checkpoint or DEFAULT_PRIOR)

    @property
    def pose_prior_path(self) -> str:
        return str(self.pose_prior_checkpoint or DEFAULT_POSE_PRIOR)

    def describe(self, robot: RobotModel) -> str:
        """One line for the log: what serves."""
        return (f"{robot.spec.name} {robot.spec.base_link}->{robot.spec.tip_link}, prior {portable(self.prior_path)}, "
                f"pose prior {portable(self.pose_prior_path)}, device {self.device}")


def build_service(engine: EngineParameters, config: ServiceConfig, padding: float) -> IKService:
    """The service and everything it serves with. With `solver_process`, the solver runs in a child
    process (by default on a core of its own) and this process's threads keep the other cores."""
    robot = RobotModel.from_config(engine.robot_path, device=engine.device, base_link=engine.base_link or None,
                                   tip_link=engine.tip_link or None)
    priors = [load_prior(path, robot.spec, device=engine.device).set_precision(engine.prior_precision).set_compiled(engine.compiled_kernels)
              for path in (engine.prior_path, engine.pose_prior_path)]
    world = CollisionWorld(robot, padding=padding)
    solver = None
    if engine.solver_process:
        solver_cpus, node_cpus = split_cpus(engine.solver_cpus, os.sched_getaffinity(0))
        # One torch thread in the child: its ops are small, and idle OpenMP threads spin on the core it needs.
        solver = SolverProcess(EngineSpec(
            engine.robot_path, robot.spec.base_link, robot.spec.tip_link, engine.device, engine.prior_path, engine.pose_prior_path,
            engine.prior_precision, padding, config.solve, torch_threads=1, cpus=solver_cpus,
        ))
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
