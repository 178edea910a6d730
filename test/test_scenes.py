import pytest

from bench.scenes import SCENE_NAMES, load_scene, region_contains
from mace_ros.world.collision import CollisionWorld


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
