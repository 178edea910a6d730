"""Property tests for the geometry every obstacle placement goes through, and the world's lifecycle.

Rotations are checked against scipy on random turns and on the degenerate ones that broke the old
hand-written conversion: turns near 180 degrees about tilted axes.
"""

from __future__ import annotations

import gc

import numpy as np
import pybullet as pb
import pytest
import torch
from scipy.spatial.transform import Rotation

from mace_ros.world.collision import CollisionWorld
from mace_ros.world.shapes import Obstacle, Pose, Primitive, box

RNG = np.random.default_rng(0)


def near_half_turns(n: int) -> np.ndarray:
    """Unit quaternions (x, y, z, w) of turns within 1e-6..1e-2 rad of 180 degrees about random axes."""
    axes = RNG.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.pi - 10.0 ** RNG.uniform(-6, -2, size=n) * RNG.choice([-1, 1], size=n)
    return Rotation.from_rotvec(axes * angles[:, None]).as_quat()


ROTATIONS = np.vstack([Rotation.random(200, random_state=1).as_quat(), near_half_turns(200),
                       [[0.6, -0.8, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]])


def same_rotation(a: np.ndarray, b: np.ndarray) -> bool:
    return np.allclose(Rotation.from_quat(a).as_matrix(), Rotation.from_quat(b).as_matrix(), atol=1e-9)


def test_matrix_round_trip_over_random_and_half_turns():
    for quat in ROTATIONS:
        pose = Pose((0.1, -0.2, 0.3), tuple(quat))
        back = Pose.from_matrix(pose.matrix())
        assert same_rotation(back.orientation, quat), quat
        np.testing.assert_allclose(back.matrix(), pose.matrix(), atol=1e-12)


def test_the_reported_half_turn_comes_back_unchanged():
    back = Pose.from_matrix(Pose(orientation=(0.6, -0.8, 0.0, 0.0)).matrix())
    assert same_rotation(back.orientation, np.array([0.6, -0.8, 0.0, 0.0]))


def test_compose_matches_scipy():
    for a, b in zip(ROTATIONS[::2], ROTATIONS[1::2]):
        pa, pb_ = Pose((0.1, 0.0, 0.2), tuple(a)), Pose((0.0, 0.3, -0.1), tuple(b))
        composed = pa.compose(pb_)
        expected = Rotation.from_quat(a) * Rotation.from_quat(b)
        assert same_rotation(composed.orientation, expected.as_quat())
        np.testing.assert_allclose(composed.position, Rotation.from_quat(a).apply(pb_.position) + pa.position, atol=1e-12)


def test_non_unit_quaternions_are_normalised_and_zero_refused():
    assert np.isclose(np.linalg.norm(Pose(orientation=(0, 0, 2.0, 0)).orientation), 1.0)
    with pytest.raises(ValueError):
        Pose(orientation=(0, 0, 0, 0))


@pytest.mark.parametrize("quat", [tuple(q) for q in ROTATIONS[195:205]] + [(0.6, -0.8, 0.0, 0.0)])
def test_rotated_obstacles_are_placed_right_in_every_checker(robot, quat):
    """A long thin box under a (near half) turn: PyBullet, FCL and the distance field all hold it
    where scipy says its long axis points."""
    world = CollisionWorld(robot)
    try:
        centre = np.array([0.6, 0.3, 0.5])
        world.add(Obstacle("bar", Pose(tuple(centre), quat), (Primitive("box", (0.4, 0.02, 0.02)),)))
        tip = centre + Rotation.from_quat(quat).apply([0.19, 0.0, 0.0])
        off_axis = centre + Rotation.from_quat(quat).apply([0.0, 0.19, 0.0])
        scene = world.scene
        assert scene.obstacle_containing(tuple(tip)) == "bar"
        assert scene.obstacle_containing(tuple(off_axis)) is None
        distance = scene.field.distance(torch.tensor(np.stack([tip, off_axis]), dtype=torch.float32))
        assert distance[0] < 0 < distance[1]
        fcl_rotation = scene.exact.parts[0].obj.getRotation()
        assert np.allclose(fcl_rotation, Rotation.from_quat(quat).as_matrix(), atol=1e-6)
        [(_, pb_quat)] = world.pybullet_poses("bar")
        assert np.allclose(Rotation.from_quat(pb_quat).as_matrix(), Rotation.from_quat(quat).as_matrix(), atol=1e-5)
    finally:
        world.close()


def test_closing_a_world_then_collecting_it_leaves_other_worlds_connected(robot, home):
    first = CollisionWorld(robot, exact=False)
    first.close()
    second = CollisionWorld(robot, exact=False)  # PyBullet reuses the closed client's id
    del first
    gc.collect()
    try:
        assert not second.collides(home).item()
    finally:
        second.close()


def test_scene_churn_reuses_pybullet_shapes_and_bodies(robot):
    world = CollisionWorld(robot, exact=False)
    try:
        world.add(box("a", (0.1, 0.1, 0.1), (0.5, 0.0, 0.3)))
        world.add(box("b", (0.2, 0.1, 0.1), (0.5, 0.3, 0.3)))
        before = world.pybullet_counts()
        for i in range(300):
            world.move("a", Pose((0.5, 0.0, 0.3 + 0.001 * (i % 10))))
            world.remove("b")
            world.add(box("b", (0.2, 0.1, 0.1), (0.5, 0.3, 0.3 + 0.001 * (i % 7))))
            assert world.pybullet_counts() == before  # each edit synced into the screen reuses its shapes and bodies
        assert world.version == 2 + 3 * 300
    finally:
        world.close()


def test_a_solve_keeps_the_scene_it_started_with(robot, home):
    world = CollisionWorld(robot)
    try:
        pinned = world.scene
        world.add(box("b", (0.1, 0.1, 0.1), (0.307, 0.0, 0.59)))
        assert world.verify(home, scene=pinned)[0] and not world.verify(home)[0]
        assert pinned.version == 0 and world.scene.version == 1
    finally:
        world.close()


def test_a_world_that_only_serves_never_connects_pybullet(robot, home):
    """The solver's checks (exact, sphere field) need no PyBullet: only `collides` connects it."""
    probe = pb.connect(pb.DIRECT)
    pb.disconnect(probe)  # PyBullet hands out the lowest free client id: `probe` until someone connects
    world = CollisionWorld(robot)
    try:
        world.add(box("a", (0.1, 0.1, 0.1), (0.5, 0.0, 0.3)))
        assert world.verify(home).all() and world.scene.field is not None
        unused = pb.connect(pb.DIRECT)
        pb.disconnect(unused)
        assert unused == probe
        assert not world.collides(home).item()
        taken = pb.connect(pb.DIRECT)
        pb.disconnect(taken)
        assert taken != probe
    finally:
        world.close()


def _fit_shapes() -> list:
    """Random boxes and cylinders, and degenerate ones: a plate 1 mm thick, a needle, a part smaller than
    one spacing, an open box (no closed surface) and a flat square (no volume)."""
    import trimesh
    shapes = [trimesh.creation.box(extents=RNG.uniform(0.01, 0.3, size=3)) for _ in range(6)]
    shapes += [trimesh.creation.cylinder(radius=RNG.uniform(0.01, 0.08), height=RNG.uniform(0.02, 0.3)) for _ in range(4)]
    open_box = trimesh.creation.box(extents=(0.1, 0.06, 0.04))
    open_box.update_faces(np.arange(len(open_box.faces)) > 1)
    flat = trimesh.Trimesh([[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0], [0, 0.1, 0]], [[0, 1, 2], [0, 2, 3]], process=False)
    return shapes + [trimesh.creation.box(extents=(0.2, 0.15, 0.001)), trimesh.creation.cylinder(radius=0.002, height=0.3),
                     trimesh.creation.box(extents=(0.01, 0.01, 0.01)), open_box, flat]


def _protrusion(mesh, spheres: np.ndarray) -> float:
    """How far the farthest point of any sphere lies outside the part (0: all inside)."""
    import trimesh

    from mace_ros.world.spheres import winding_numbers
    directions, worst = trimesh.creation.icosphere(subdivisions=2).vertices, 0.0
    for sphere in spheres:
        points = sphere[:3] + sphere[3] * directions
        outside = points[winding_numbers(mesh, points) < 0.5]
        if len(outside):
            worst = max(worst, float(trimesh.proximity.closest_point(mesh, outside)[1].max()))
    return worst


@pytest.mark.parametrize("index", range(15))
def test_fitted_spheres_reach_most_of_a_part_and_little_beyond_it(index):
    """The sphere model guides refinement, so it hugs the part: the spheres reach COVERAGE of surface points
    drawn afresh, and none reaches farther beyond the part than the tolerance it was fitted with."""
    import trimesh

    from mace_ros.world.spheres import COVERAGE, SPHERE_TOLERANCE, _solid, fit_spheres
    mesh = _fit_shapes()[index]
    spheres, tolerance = fit_spheres(mesh)
    solid = _solid(mesh)  # an open or flat part is fitted as a closed one around it
    points, _ = trimesh.sample.sample_surface(solid, 4000, seed=index + 100)
    gap = np.linalg.norm(points[:, None, :] - spheres[None, :, :3], axis=2) - spheres[None, :, 3]
    assert np.isfinite(spheres).all() and (spheres[:, 3] > 0).all()
    assert tolerance >= SPHERE_TOLERANCE
    assert (gap.min(axis=1) <= 1e-3).mean() >= COVERAGE - 0.02
    assert _protrusion(solid, spheres) <= tolerance + 1e-3


def test_the_pandas_spheres_reach_at_most_the_tolerance_beyond_its_links():
    """Every link of the Panda (its base aside) gets spheres within SPHERE_TOLERANCE of it, not the
    escalated tolerance of a part too thin for its spheres: refinement then reads a valid configuration
    a few centimetres from a wall as clear."""
    import trimesh

    from mace_ros.world.robot import RobotModel
    from mace_ros.world.spheres import SPHERE_TOLERANCE, _collision_mesh, fit_spheres
    robot = RobotModel.from_config()
    urdf_dir = robot.spec.urdf_path.parent
    for link in robot.urdf.robot.links:
        meshes = [m for m in (_collision_mesh(c, urdf_dir) for c in link.collisions) if m is not None]
        if not meshes or link.name == robot.spec.base_link:
            continue
        mesh = trimesh.util.concatenate(meshes)
        spheres, tolerance = fit_spheres(mesh)
        assert tolerance == SPHERE_TOLERANCE, link.name
        assert _protrusion(mesh, spheres) <= SPHERE_TOLERANCE + 1e-3, link.name


def test_winding_numbers_tell_inside_from_outside_where_shells_overlap():
    """Two overlapping boxes as one mesh (as a link's several collision shapes are concatenated): a ray's
    parity reads their overlap as outside; the winding number counts it twice inside."""
    import trimesh

    from mace_ros.world.spheres import winding_numbers
    a = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    b = trimesh.creation.box(extents=(0.1, 0.1, 0.1), transform=trimesh.transformations.translation_matrix((0.05, 0, 0)))
    mesh = trimesh.util.concatenate([a, b])
    w = winding_numbers(mesh, np.array([[-0.04, 0, 0], [0.025, 0, 0], [0.09, 0, 0], [0.2, 0, 0], [0, 0.2, 0]]))
    assert np.allclose(w, [1, 2, 1, 0, 0], atol=1e-6)


def test_a_held_object_is_fitted_once_while_the_world_around_it_changes(robot, monkeypatch):
    """Every edit of a world that holds an object publishes a new scene; the held object's spheres are
    the same (fitted once per link and object), and a different object, or the same on another link, is
    fitted anew."""
    from mace_ros.world import spheres as sphere_module
    from mace_ros.world.shapes import AttachedObject
    fits = []
    fit = sphere_module.fit_spheres
    monkeypatch.setattr(sphere_module, "fit_spheres", lambda *a, **k: fits.append(1) or fit(*a, **k))
    model = sphere_module.RobotSpheres(robot)
    fits.clear()
    carton = AttachedObject("panda_hand", Obstacle("carton", Pose((0.0, 0.0, 0.17)), (Primitive("box", (0.08, 0.12, 0.1)),)))
    first, again = model.holding([carton]), model.holding([carton])
    assert len(fits) == 1
    assert torch.equal(first.groups[-1][2], again.groups[-1][2]) and first.count == again.count == model.count + len(first.groups[-1][2])
    bigger = AttachedObject("panda_hand", Obstacle("carton", Pose((0.0, 0.0, 0.17)), (Primitive("box", (0.08, 0.12, 0.2)),)))
    other_link = AttachedObject("panda_link7", carton.obstacle)
    model.holding([bigger])
    assert len(fits) == 2
    model.holding([other_link])
    assert len(fits) == 3
