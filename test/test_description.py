"""A robot from its description text (robot_description / robot_description_semantic), as a ROS system
publishes it: the chain, limits, pairs and reach read from the URDF and SRDF; bad descriptions refused."""

from __future__ import annotations

import shutil

import pytest
import torch

from mace_ros.errors import CheckpointMismatchError, InvalidInputError
from mace_ros.paths import DEFAULT_PRIOR
from mace_ros.prior.checkpoint import load_prior
from mace_ros.service.engine import EngineParameters, build_service
from mace_ros.service.ik_service import ServiceConfig
from mace_ros.world.description import robot_config_from_description
from mace_ros.world.robot import RobotModel, RobotSpec, example_robot_data_share

pytestmark = pytest.mark.unit

ROBOTS = example_robot_data_share() / "example-robot-data" / "robots"
PANDA_URDF = (ROBOTS / "panda_description/urdf/panda.urdf").read_text()
PANDA_SRDF = (ROBOTS / "panda_description/srdf/panda.srdf").read_text()
UR5_URDF = (ROBOTS / "ur_description/urdf/ur5_robot.urdf").read_text()
UR5_SRDF = (ROBOTS / "ur_description/srdf/ur5.srdf").read_text()


def test_the_pandas_description_gives_the_shipped_robot_and_its_prior_loads(tmp_path):
    spec = RobotSpec.from_yaml(robot_config_from_description(PANDA_URDF, PANDA_SRDF, tip_link="panda_hand", cache_dir=tmp_path))
    shipped = RobotSpec.from_yaml()
    assert (spec.name, spec.base_link, spec.tip_link) == ("panda", "panda_link0", "panda_hand")  # base from the SRDF group "arm"
    assert spec.joint_names == shipped.joint_names
    assert torch.allclose(torch.tensor(spec.lower), torch.tensor(shipped.lower), atol=1e-4)
    assert torch.allclose(torch.tensor(spec.upper), torch.tensor(shipped.upper), atol=1e-4)
    assert set(spec.self_collision_pairs) == set(shipped.self_collision_pairs)
    assert spec.ready == pytest.approx(shipped.ready)  # the SRDF's "default" state covers the arm's joints
    assert spec.reach_radius >= 0.858  # the farthest tip of 5 M random configurations (config/panda.yaml)
    load_prior(DEFAULT_PRIOR, spec)  # same robot, chain and limits: the shipped prior serves it


def test_the_reach_bound_holds_for_random_configurations(tmp_path):
    """Property: no configuration's tip lies outside the bound the description gives."""
    for urdf, srdf, tip in ((PANDA_URDF, PANDA_SRDF, "panda_hand"), (UR5_URDF, UR5_SRDF, "tool0")):
        config = robot_config_from_description(urdf, srdf, base_link="" if tip == "panda_hand" else "base_link", tip_link=tip,
                                               cache_dir=tmp_path)
        robot = RobotModel.from_config(config)
        lower, upper = robot.lower, robot.upper
        q = lower + (upper - lower) * torch.rand(20_000, robot.dof, generator=torch.Generator().manual_seed(0))
        centre = torch.tensor(robot.spec.reach_center)
        assert (robot.tip_position(q) - centre).norm(dim=1).max() <= robot.spec.reach_radius


def test_a_six_joint_arm_without_srdf_groups_takes_its_chain_from_base_and_tip(tmp_path):
    spec = RobotSpec.from_yaml(robot_config_from_description(UR5_URDF, UR5_SRDF, base_link="base_link", tip_link="tool0",
                                                             group_name="manipulator", cache_dir=tmp_path))
    assert spec.name == "ur5" and spec.dof == 6 and spec.group_name == "manipulator"
    assert spec.joint_names[0] == "shoulder_pan_joint" and spec.joint_names[-1] == "wrist_3_joint"
    assert spec.upper[2] == pytest.approx(3.14159265359) and spec.upper[0] == pytest.approx(6.28318530718)
    assert ("base_link", "shoulder_link") not in spec.self_collision_pairs  # disabled in the SRDF
    assert ("shoulder_link", "forearm_link") in spec.self_collision_pairs
    assert spec.ready == (0.0,) * 6  # no named pose: the middle of the limits


def test_package_uris_resolve_through_the_search_path(tmp_path):
    package = tmp_path / "my_robot_description"
    shutil.copytree(ROBOTS / "ur_description" / "meshes", package / "meshes")
    urdf = UR5_URDF.replace("package://example-robot-data/robots/ur_description/", "package://my_robot_description/")
    with pytest.raises(InvalidInputError, match="my_robot_description"):
        robot_config_from_description(urdf, UR5_SRDF, "base_link", "tool0", cache_dir=tmp_path / "cache")
    config = robot_config_from_description(urdf, UR5_SRDF, "base_link", "tool0", search_path=[str(tmp_path)], cache_dir=tmp_path / "cache")
    assert str(package) in RobotSpec.from_yaml(config).urdf_path.read_text()


@pytest.mark.parametrize("urdf, srdf, base, tip, message", [
    ("<robot", "", "a", "b", "not valid XML"),
    (PANDA_URDF, "", "", "", "base_link and tip_link"),
    (PANDA_URDF, PANDA_SRDF, "", "panda_link99", "no link 'panda_link99'"),
    (PANDA_URDF, "", "panda_hand", "panda_link0", "does not descend"),
    (PANDA_URDF, "", "panda_link0", "panda_leftfinger", "prismatic"),
    (PANDA_URDF.replace("package://example-robot-data", "package://nowhere"), PANDA_SRDF, "", "panda_hand", "package 'nowhere'"),
])
def test_a_description_that_cannot_be_served_is_refused_with_the_reason(tmp_path, urdf, srdf, base, tip, message):
    with pytest.raises(InvalidInputError, match=message):
        robot_config_from_description(urdf, srdf, base, tip, cache_dir=tmp_path)


def test_the_engine_refuses_a_prior_trained_for_another_robot_naming_both():
    engine = EngineParameters(robot_description=UR5_URDF, robot_description_semantic=UR5_SRDF, base_link="base_link",
                              tip_link="tool0", prior_checkpoint=str(DEFAULT_PRIOR), solver_process=False)
    with pytest.raises(CheckpointMismatchError, match="robot: checkpoint 'panda', robot 'ur5'"):
        build_service(engine, ServiceConfig(), 0.0)
