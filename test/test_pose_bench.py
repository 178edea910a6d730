"""The full-pose bench's machinery on 2 goals of one scene, peers only (no node): goals, judge, tallies."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bench import pose_bench
from bench.oracle import Oracle
from bench.peers import PeerRun
from bench.scenes import load_scene, region_contains

SCENE = "table"


@pytest.fixture(scope="module")
def scene_oracle():
    scene = load_scene(SCENE)
    return scene, Oracle(scene.obstacles)


def test_certified_goals_are_their_witness_pose(scene_oracle):
    scene, oracle = scene_oracle
    goals = pose_bench.certify_pose_goals(scene, n=2, seed=3, log=lambda *_: None)
    assert len(goals) == 2 and goals.drawn >= goals.in_region >= 2
    assert region_contains(scene, goals.positions).all()
    for q, p, o in zip(goals.witnesses, goals.positions, goals.orientations):
        assert not oracle.collides(q) and oracle.within_limits(q)
        assert abs(np.linalg.norm(o) - 1) < 1e-12 and o[3] >= 0
        assert pose_bench.judge(oracle, q, p, o)


def test_stored_goals_load_and_pass_the_judge(scene_oracle):
    _, oracle = scene_oracle
    goals = pose_bench.load_goals(SCENE)
    assert len(goals) == 30 and goals.witnesses.shape == (30, 7) and goals.orientations.shape == (30, 4)
    assert all(pose_bench.judge(oracle, q, p, o) for q, p, o in zip(goals.witnesses, goals.positions, goals.orientations))


def test_wrong_answers_are_judged_invalid(scene_oracle):
    _, oracle = scene_oracle
    goals = pose_bench.load_goals(SCENE)
    q, p, o = goals.witnesses[0], goals.positions[0], goals.orientations[0]
    # Joint 7 turns panda_hand about its own z axis, through the hand's origin: the position stays,
    # the orientation is 0.02 rad off. A position-only judge accepts it; the full-pose one must not.
    rotated = q.copy()
    rotated[6] += 0.02 if rotated[6] < 2.8 else -0.02
    distance, angle = oracle.pose_errors(rotated, p, o)
    assert distance < 1e-6 and angle == pytest.approx(0.02, abs=1e-6)
    assert oracle.valid_one(rotated, p)
    assert not pose_bench.judge(oracle, rotated, p, o)
    # The goal's orientation turned instead: the witness is wrong for it.
    turned = (Rotation.from_rotvec([0.0, 0.015, 0.0]) * Rotation.from_quat(o)).as_quat()
    assert oracle.pose_errors(q, p, turned)[1] == pytest.approx(0.015, abs=1e-6)
    assert not pose_bench.judge(oracle, q, p, turned)
    shifted = p + np.array([0.0, 0.0, 0.002])
    assert not pose_bench.judge(oracle, q, shifted, o)
    # A peer that claims the rotated witness is counted as a false claim.
    tally = pose_bench.Tally()
    run = PeerRun()
    run.add(rotated, 0.0, 0.01)
    run.elapsed_s = 0.1
    pose_bench.judge_peer(run, oracle, p, o, 0.1, tally)
    assert tally.false_claims == 1 and tally.success == 0
    summary = tally.summary()
    assert summary["success_0.1s"] == 0 and summary["false_claims"] == 1


def test_peers_on_two_goals(tmp_path):
    """The peers' rows, judged by the oracle: no false claim, and the 6-D DLS peer solves free space
    around a table given time (a 1 s budget: how much it solves in the bench's 0.1 s is the bench's figure)."""
    settings = pose_bench.PoseBenchSettings(goals=2, node=False, timeout_s=1.0)
    results = pose_bench.run(tmp_path, settings, scenes=(SCENE,), log=lambda *_: None)
    methods = results[SCENE]["methods"]
    assert set(methods) == {"peer 6-D DLS", "peer PyBullet"}
    for row in methods.values():
        assert row["goals"] == 2 and row["false_claims"] == 0
    assert methods["peer 6-D DLS"]["success_0.1s"] > 0
    assert (tmp_path / "pose.md").is_file() and (tmp_path / "pose.json").is_file()


@pytest.mark.parametrize("name", ["ur5_free", "ur5_table", "ur5_shelf"])
def test_the_second_arms_stored_goals_pass_its_judge(name):
    oracle = load_scene(name).oracle()
    goals = pose_bench.load_goals(name)
    assert len(goals) == 30 and goals.witnesses.shape == (30, 6)
    assert all(pose_bench.judge(oracle, q, p, o) for q, p, o in zip(goals.witnesses, goals.positions, goals.orientations))
