import pytest

from mace_ros.bench.scenes import SCENE_NAMES, load_scene, region_contains


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_every_scene_target_has_a_verified_witness(name, world, robot):
    scene = load_scene(name)
    assert len(scene.targets) >= 10
    scene.install(world)
    assert set(world.obstacles()) == {o.id for o in scene.obstacles}
    tips = robot.tip_position(scene.witnesses)
    assert (tips - scene.targets).norm(dim=1).max() < 1e-4
    assert region_contains(scene, scene.targets.numpy()).all()
    assert robot.within_limits(scene.witnesses).all()
    assert not world.collides(scene.witnesses).any()
    assert world.verify(scene.witnesses).all()
