"""The bench's independent judge: it must agree with the node's exact check and kinematics, and the
goals it certified must be valid by it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from bench.certify import CertifyConfig, WalkConfig, certify, region_distance, walk_into_region
from bench.oracle import Oracle
from bench.scenes import HARD_SCENES, SCENE_NAMES, load_scene, region_contains, walk_goals
from mace_ros.world.collision import CollisionWorld
from mace_ros.world.shapes import Obstacle, Pose, Primitive

# Every primitive kind, rotated and not, around the space the arm sweeps in front of it.
CLUTTER = [
    Obstacle("plate", Pose((0.45, 0.0, 0.3), (0.0, 0.2588, 0.0, 0.9659)), (Primitive("box", (0.02, 0.6, 0.4)),)),
    Obstacle("balls", Pose((0.3, 0.3, 0.5)), (Primitive("sphere", (0.08,)), Primitive("sphere", (0.05,), Pose((0.0, -0.6, -0.2))))),
    Obstacle("posts", Pose((0.0, 0.0, 0.0)), (
        Primitive("cylinder", (0.6, 0.04), Pose((-0.35, 0.3, 0.3))),
        Primitive("cylinder", (0.05, 0.2), Pose((0.35, -0.35, 0.7), (0.3827, 0.0, 0.0, 0.9239))),
    )),
    Obstacle("cone", Pose((-0.3, -0.35, 0.4), (0.0, 0.7071, 0.0, 0.7071)), (Primitive("cone", (0.3, 0.1)),)),
    Obstacle("floor_block", Pose((0.2, -0.5, 0.1)), (Primitive("box", (0.3, 0.2, 0.2)),)),
]


@pytest.fixture(scope="module")
def exact_world(robot):
    w = CollisionWorld(robot, padding=0.0)
    yield w
    w.close()


def test_oracle_and_the_node_exact_check_agree_in_clutter(robot, exact_world):
    exact_world.clear()
    for obstacle in CLUTTER:
        exact_world.add(obstacle)
    oracle = Oracle(CLUTTER)
    q = robot.uniform(400, torch.Generator().manual_seed(3))
    ours = ~np.asarray(exact_world.verify(q), dtype=bool)
    theirs = oracle.collides(q.double().numpy())
    assert 0.2 < theirs.mean() < 0.8  # the sample exercises both outcomes
    disagree = np.flatnonzero(ours != theirs)
    # The node meshes cones with 24 facets, Coal models them exactly: a sliver of < 1 mm may differ.
    assert len(disagree) <= 4, [(i, ours[i], oracle.colliding_pairs(q[i].double().numpy())) for i in disagree[:5]]


def test_oracle_forward_kinematics_matches_the_robot_model(robot):
    q = robot.uniform(200, torch.Generator().manual_seed(1)).double()
    ours = robot.tip_position(q.float()).double().numpy()
    theirs = Oracle().fk(q.numpy())
    assert np.abs(ours - theirs).max() < 1e-5


def test_oracle_validity_checks_limits_tolerance_and_collisions():
    scene = load_scene("side_box")
    oracle = Oracle(scene.obstacles)
    q, goal = scene.witnesses[0].double().numpy(), scene.targets[0].double().numpy()
    assert oracle.valid_one(q, goal)
    assert not oracle.valid_one(q, goal + np.array([0.0, 0.0, 2e-3]))
    outside = q.copy()
    outside[3] = oracle.upper[3] + 1e-3
    assert not oracle.valid_one(outside, oracle.fk(outside))
    blocker = Obstacle("blocker", Pose(tuple(goal)), (Primitive("sphere", (0.05,)),))
    assert not Oracle([blocker]).valid_one(q, goal)  # the hand sits in it


@pytest.mark.parametrize("name", ["wall", "side_box", "slot"])
def test_certified_witnesses_are_oracle_valid(name):
    scene = load_scene(name)
    oracle = Oracle(scene.obstacles)
    goals, witnesses = scene.targets.double().numpy(), scene.witnesses.double().numpy()
    assert all(oracle.valid_one(w, g, tol=1e-4) for w, g in zip(witnesses, goals))


def test_certifier_finds_a_witness_and_gives_up_on_the_unreachable():
    oracle = Oracle()
    rng = np.random.default_rng(0)
    goal = np.array([0.5, 0.1, 0.4])
    found = certify(oracle, goal, rng)
    assert found.witness is not None and oracle.valid_one(found.witness, goal, tol=1e-4)
    far = certify(oracle, np.array([2.0, 0.0, 0.4]), rng, CertifyConfig(max_restarts=20))
    assert far.witness is None and far.restarts == 20


def test_every_scene_loads_with_enough_certified_goals_in_its_regions():
    for name in SCENE_NAMES:
        scene = load_scene(name)
        assert len(scene.targets) >= 30 and len(scene.witnesses) == len(scene.targets), name
        assert scene.drawn is not None and scene.drawn >= len(scene.targets), name
        assert region_contains(scene, scene.targets.numpy()).all(), name
    shelf = load_scene("shelf3")
    goals = shelf.targets.numpy()
    levels = [np.all((goals >= np.array(lo) - 1e-4) & (goals <= np.array(hi) + 1e-4), axis=1).sum() for lo, hi in shelf.regions]
    assert len(levels) == 3 and min(levels) >= 5
    assert set(HARD_SCENES) <= set(SCENE_NAMES)


@pytest.mark.parametrize("name", ["ur5_free", "ur5_shelf"])
def test_the_second_arms_witnesses_are_valid_for_its_oracle(name):
    scene = load_scene(name)
    oracle = scene.oracle()
    assert oracle.robot.tip_frame == "tool0" and len(oracle.lower) == 6
    assert all(oracle.valid_one(w, g, tol=1e-4) for w, g in zip(scene.witnesses.double().numpy(), scene.targets.double().numpy()))


SMALL_WALK = WalkConfig(population=40, mix_steps=10, stall_levels=4)


def test_the_walk_ends_at_valid_configurations_inside_the_region():
    """Witnesses first, in a scene with an obstacle over the region's approach: every configuration it
    returns is oracle-valid for its own tip, and the tips lie in the box."""
    lid = Obstacle("lid", Pose((0.5, 0.0, 0.62)), (Primitive("box", (0.3, 0.4, 0.02)),))
    oracle = Oracle([lid])
    low, high = np.array([0.45, -0.1, 0.45]), np.array([0.55, 0.1, 0.55])
    ends = walk_into_region(oracle, low, high, np.random.default_rng(1), SMALL_WALK)
    assert ends is not None and ends.shape == (40, 7)
    tips = oracle.fk(ends)
    assert np.all(region_distance(tips, low, high) == 0.0)
    assert all(oracle.valid_one(q, tip, tol=1e-9) for q, tip in zip(ends, tips))
    assert len(np.unique(np.round(ends, 2), axis=0)) > 10  # spread, not one configuration copied


def test_the_walk_gives_up_on_a_region_out_of_reach():
    oracle = Oracle()
    assert walk_into_region(oracle, [1.5, -0.1, 0.4], [1.6, 0.1, 0.5], np.random.default_rng(0), SMALL_WALK) is None


@pytest.mark.parametrize("distance_to", [np.zeros(3), np.array([1.0, 2.0, 3.0]), np.array([-4.0, 0.5, 0.5])])
def test_region_distance_is_zero_inside_and_the_euclidean_gap_outside(distance_to):
    low, high = np.zeros(3), np.ones(3)
    inside = np.random.default_rng(0).uniform(low, high, size=(50, 3))
    assert np.all(region_distance(inside, low, high) == 0.0)
    clamped = np.clip(distance_to, low, high)
    assert region_distance(distance_to, low, high) == pytest.approx(np.linalg.norm(distance_to - clamped))


def test_walk_certified_goals_are_their_witnesses_tips():
    """The long tunnel's goals (witnesses first: random restarts certify none) are valid by the oracle and
    lie in its region; a fresh small run of the same method gives goals that are too."""
    scene = load_scene("long_tunnel")
    assert scene.certified_by == "walk" and len(scene.targets) >= 30
    oracle = scene.oracle()
    goals, witnesses = scene.targets.double().numpy(), scene.witnesses.double().numpy()
    assert all(oracle.valid_one(w, g, tol=1e-4) for w, g in zip(witnesses, goals))
    assert region_contains(scene, goals).all()
    shallow = load_scene("tunnel")
    fresh, fresh_witnesses = walk_goals(shallow, 4, seed=2, walks=2, config=SMALL_WALK, log=lambda *_: None)
    assert fresh.shape == (4, 3) and region_contains(shallow, fresh).all()
    assert all(shallow.oracle().valid_one(w, g, tol=1e-4) for w, g in zip(fresh_witnesses, fresh))


def test_scene_targets_walk_writes_goals_the_oracle_accepts(tmp_path):
    """`mace-ros scene-targets FILE --walk` end to end: the file gets the walk's record and goals, each with
    a witness the oracle accepts, and keeps the method on a rerun."""
    from mace_ros.cli import main

    text = (Path("bench/scenes/tunnel.yaml")).read_text().split("\ncertification:")[0] + "\n"
    path = tmp_path / "tunnel_copy.yaml"
    path.write_text(text)
    assert main(["scene-targets", str(path), "--walk", "--n", "2", "--walks", "1"]) == 0
    scene = load_scene(path)
    assert scene.certified_by == "walk" and len(scene.targets) == 2
    oracle = scene.oracle()
    assert all(oracle.valid_one(w, g, tol=1e-4) for w, g in zip(scene.witnesses.double().numpy(), scene.targets.double().numpy()))
    assert region_contains(scene, scene.targets.numpy()).all()
    assert main(["scene-targets", str(path), "--n", "2", "--walks", "1", "--seed", "1"]) == 0  # no --walk: the file's method
    again = load_scene(path)
    assert again.certified_by == "walk" and len(again.targets) == 2 and not torch.equal(again.targets, scene.targets)
