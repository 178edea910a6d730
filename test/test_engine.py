"""The engine built from typed launch parameters, without ROS (what the node does at launch)."""

from __future__ import annotations

import pytest
import torch

from bench.oracle import Oracle
from mace_ros.errors import InvalidInputError
from mace_ros.ros.parameters import PARAMETERS, launch_settings, settings_from
from mace_ros.service.engine import EngineParameters, build_service, warm_up

pytestmark = pytest.mark.unit


def test_the_default_parameters_build_a_service_that_answers_with_verified_solutions():
    values = {name: default for name, (default, _) in PARAMETERS.items()}
    engine = launch_settings({**values, "solver_process": False})
    settings = settings_from(values, "")
    service = build_service(engine, settings.service, settings.collision_padding)
    try:
        assert service.robot.spec.name == "panda" and service.pose_prior is not None
        warm_up(service)
        ready = service.robot.tip_pose(torch.tensor([service.robot.spec.ready]))[0]
        answer = service.solve(ready[:3, 3] + torch.tensor([0.1, 0.1, -0.1]), timeout_s=5.0, rotation=ready[:3, :3])
        assert answer.ok, answer.result.message
        assert Oracle([]).valid(answer.result.solutions[0].double().numpy(), (ready[:3, 3] + torch.tensor([0.1, 0.1, -0.1])).tolist())
    finally:
        service.shutdown()


def test_a_chain_the_robot_does_not_have_is_refused_with_its_name():
    with pytest.raises(InvalidInputError, match="panda_link99"):
        build_service(EngineParameters(tip_link="panda_link99", solver_process=False), settings_from(
            {name: default for name, (default, _) in PARAMETERS.items()}, "").service, 0.0)
