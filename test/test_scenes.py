import pytest

from bench.scenes import SCENE_NAMES, UR5_SCENES, load_scene, region_contains
from mace_ros.paths import config_path
from mace_ros.world.collision import CollisionWorld
from mace_ros.world.robot import RobotModel


@pytest.fixture(scope="module")
def exact_world(robot):
    """Zero padding: the goals are certified on the real meshes, some with millimetres to spare."""
    w = CollisionWorld(robot, padding=0.0)
    yield w
    w.close()


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_every_scene_target_has_a_verified_witness(name, exact_world, robot):
    scene = load_scene(name)
    assert len(scene.targets) >= 10
    scene.install(exact_world)
    assert set(exact_world.obstacles()) == {o.id for o in scene.obstacles}
    tips = robot.tip_position(scene.witnesses)
    assert (tips - scene.targets).norm(dim=1).max() < 1e-4
    assert region_contains(scene, scene.targets.numpy()).all()
    assert robot.within_limits(scene.witnesses, tol=1e-6).all()
    assert exact_world.verify(scene.witnesses).all()


@pytest.mark.parametrize("name", UR5_SCENES)
def test_the_second_arms_scene_targets_have_witnesses_its_own_model_verifies(name):
    """The UR5's goals were certified by the oracle; the node's own model of the UR5 agrees with it."""
    scene = load_scene(name)
    assert scene.robot == "ur5" and len(scene.targets) >= 30
    robot = RobotModel.from_config(config_path("ur5.yaml"))
    world = CollisionWorld(robot, padding=0.0)
    try:
        scene.install(world)
        assert (robot.tip_position(scene.witnesses) - scene.targets).norm(dim=1).max() < 1e-4
        assert robot.within_limits(scene.witnesses, tol=1e-6).all()
        assert region_contains(scene, scene.targets.numpy()).all()
        assert world.verify(scene.witnesses).all()
    finally:
        world.close()
