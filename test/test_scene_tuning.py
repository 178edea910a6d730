"""Scene tuning (MACE over a scene) without ROS: the scene model raises the share of raw samples that
refine into valid answers on targets it never trained on (judged by the independent oracle); it serves
requests of its own scene version only; after a small change the next run starts from it, after a
large one from the prior."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from bench.oracle import Oracle
from bench.scenes import load_scene
from mace_ros.ik.refine import refine
from mace_ros.ik.solver import SolveOptions
from mace_ros.mace.scene_tuner import Region, SceneTuneConfig, SceneTuner, mixed_targets
from mace_ros.service.ik_service import IKService, ServiceConfig
from mace_ros.service.tune_queue import JobState, SceneTuneGoal, TuneJob
from mace_ros.service.scene_models import SceneTuningConfig, serving_margin
from mace_ros.world.collision import AddObject, MoveObject
from mace_ros.world.shapes import Pose, box

pytestmark = pytest.mark.unit

ITERATIONS = 40  # work, not time: the same on any machine


def oracle_share(model, scene_def, world, robot, k: int = 8) -> float:
    """Share of `model`'s raw samples for the scene's certified goals that refine (as the solver does)
    into answers the oracle accepts."""
    oracle = Oracle(scene_def.obstacles)
    scene = world.scene
    targets = scene_def.targets
    with torch.no_grad():
        samples = model.sample(model.condition(targets), k, generator=torch.Generator().manual_seed(3)).reshape(-1, robot.dof)
    goals = targets.repeat_interleave(k, dim=0)
    done = refine(robot, samples, goals, SolveOptions().refine_options(), scene.spheres, scene.field)
    valid = [bool(oracle.valid(q.double().numpy(), g.double().numpy())) for q, g in zip(done.q, goals)]
    return float(np.mean(valid))


def tuning_run(robot, world, model, scene_name: str, config: SceneTuneConfig = SceneTuneConfig(), full_pose: bool = False):
    """The named scene installed in `world`, a tuner and a fresh run of `model` in it, and a draw of
    targets in its first region: (scene file, world scene, tuner, run, draw)."""
    scene_def = load_scene(scene_name)
    scene_def.install(world)
    scene = world.scene
    tuner = SceneTuner(robot, SolveOptions().refine_options(), config)
    run = tuner.start(model, model, scene, full_pose=full_pose)
    draw = mixed_targets(robot, scene, Region(*scene_def.regions[0]), None, full_pose, [], 0.0)
    return scene_def, scene, tuner, run, draw


def test_scene_model_raises_valid_raw_samples_on_unseen_targets(robot, world, prior):
    """Trained on random targets of the slot's region (never the certified goals), the scene model's
    raw samples for the certified goals refine into oracle-valid answers more often than the prior's."""
    scene_def, scene, tuner, run, draw = tuning_run(robot, world, prior, "slot")
    checker = world.exact_checker()
    tuner.tune(run, float("inf"), draw, lambda q: world.verify(q, True, scene, checker), stop=lambda: run.iterations >= ITERATIONS)
    assert run.iterations == ITERATIONS
    before, after = oracle_share(prior, scene_def, world, robot), oracle_share(tuner.frozen(run), scene_def, world, robot)
    assert after > before + 0.05, (before, after)


@pytest.fixture
def service(world, prior):
    # Tuned only when asked, and every model served: the test is about which version a model serves.
    config = ServiceConfig(scene_tuning=SceneTuningConfig(enabled=False, publish_margin=-1.0))
    service = IKService(world, prior, config)
    yield service
    service.shutdown()


def tune_scene(service: IKService, seconds: float, region: Region | None = None) -> TuneJob:
    job = service.submit(TuneJob(None, None, "action", scene=SceneTuneGoal(region, False, seconds)))
    assert job.wait(seconds + 60)
    assert job.state is JobState.DONE and not job.error, job.error
    return job


def test_scene_model_serves_its_scene_version_only(service, robot):
    """After a tune the requests of that scene version are served by the scene model (and the answers
    say so); after any edit, by the prior again until the new version has a model of its own. A small
    edit (an object moved) warm-starts the next run from the scene model; a large one (two objects
    changed) from the prior."""
    scene_def = load_scene("shelf")
    version = service.apply([AddObject(o) for o in scene_def.obstacles])
    goal = scene_def.targets[0]
    assert service.solve(goal, timeout_s=0.5).source == "prior"
    job = tune_scene(service, 3.0)
    outcome = job.result
    assert outcome.scene_version == version and outcome.iterations > 0 and outcome.published, outcome
    answer = service.solve(goal, timeout_s=0.5)
    assert answer.ok and answer.source.startswith(f"scene model (scene {version},"), answer.source
    assert service.scene_models.starts_from(False) == "prior"  # the first scene's run
    assert outcome.serving
    service.scene_models.config = replace(service.scene_models.config, publish_margin=1.0)  # no run can beat the prior now
    again = tune_scene(service, 1.0).result
    assert not again.published and again.serving, again  # this run's model does not serve; the first one still does
    assert service.solve(goal, timeout_s=0.5).source.startswith(f"scene model (scene {version},")

    first = scene_def.obstacles[0]
    moved = service.apply([MoveObject(first.id, Pose((first.pose.position[0], first.pose.position[1], first.pose.position[2] + 0.001),
                                                     first.pose.orientation))])
    answer = service.solve(goal, timeout_s=0.5)
    assert answer.scene_version == moved and answer.source == "prior", answer.source
    assert service.scene_models.starts_from(False) == f"scene model (scene {version})"  # a small change: warm start

    service.apply([AddObject(box("a", (0.05, 0.05, 0.05), (-0.5, 0.5, 0.1))), AddObject(box("b", (0.05, 0.05, 0.05), (-0.5, -0.5, 0.1)))])
    assert service.scene_models.starts_from(False) == "prior"  # a large change: from the prior


def test_background_tuning_serves_a_scene_that_stays(world, prior):
    """With scene tuning on, a scene that stays gets its model in the background, without being asked."""
    config = ServiceConfig(scene_tuning=SceneTuningConfig(enabled=True, settle_s=0.2, slice_s=1.0, budget_s=3.0, publish_margin=-1.0))
    service = IKService(world, prior, config)
    try:
        scene_def = load_scene("shelf")
        version = service.apply([AddObject(o) for o in scene_def.obstacles])
        for goal in scene_def.targets[:4]:  # requests whose targets the background run trains near
            service.solve(goal, timeout_s=0.5)
        served = service.scene_models.wait_served(False, timeout=60.0)
        assert served is not None and served.scene_version == version
        assert service.solve(scene_def.targets[5], timeout_s=0.5).source.startswith("scene model")
    finally:
        service.shutdown()


def test_a_model_not_measurably_better_than_the_prior_does_not_serve(world, prior):
    """The publish rule: a scene model serves only where its validation success beats the prior's by
    the margin; short of it the requests keep the prior (an equal model only costs an easy scene time)."""
    config = ServiceConfig(scene_tuning=SceneTuningConfig(enabled=False, publish_margin=1.0))  # no model can beat it
    service = IKService(world, prior, config)
    try:
        scene_def = load_scene("shelf")
        version = service.apply([AddObject(o) for o in scene_def.obstacles])
        outcome = tune_scene(service, 2.0).result
        assert outcome.scene_version == version and outcome.iterations > 0 and not outcome.published and not outcome.serving, outcome
        assert service.scene_models.served(False) is None
        assert service.solve(scene_def.targets[0], timeout_s=0.5).source == "prior"
    finally:
        service.shutdown()


@pytest.mark.parametrize("n", [16, 192, 1536])
def test_the_serving_margin_needs_evidence_even_where_both_shares_are_zero(n):
    """Two standard errors, smoothed: zero against zero never clears it, a gain of many samples does, and a
    larger validation sees a smaller gain."""
    assert 0 < serving_margin(0.0, 0.0, n) < serving_margin(0.0, 0.0, n // 2)
    assert not 0.0 >= 0.0 + serving_margin(0.0, 0.0, n)
    assert serving_margin(1.0, 1.0, n) == pytest.approx(serving_margin(0.0, 0.0, n))  # symmetric
    assert 0.5 >= 0.0 + serving_margin(0.0, 0.5, n)
    plain = 2 * (0.3 * 0.7 * 2 / n) ** 0.5
    assert serving_margin(0.3, 0.3, n) == pytest.approx(plain, rel=0.1)


def test_each_iteration_counts_its_fresh_draws_before_training_on_them(robot, world, prior):
    """Half of every iteration's samples from the model, half from the prior, for the same fresh targets:
    all of them counted, before the step on those targets."""
    config = SceneTuneConfig()
    _, scene, tuner, run, draw = tuning_run(robot, world, prior, "long_tunnel", config)
    checker = world.exact_checker()
    tuner.tune(run, float("inf"), draw, lambda q: world.verify(q, True, scene, checker), stop=lambda: run.iterations >= 6)
    rows = 6 * config.targets_per_iteration * (config.samples_per_target // 2)
    assert run.fresh.own_rows == run.fresh.prior_rows == rows
    assert 0 <= run.fresh.own_valid <= rows and 0 <= run.fresh.prior_valid <= rows
    mark = run.fresh
    tuner.tune(run, float("inf"), draw, lambda q: world.verify(q, True, scene, checker), stop=lambda: run.iterations >= 7)
    assert run.fresh.since(mark).own_rows == rows // 6


def test_where_the_validation_is_too_sparse_the_fresh_draws_decide(world, prior):
    """In the long tunnel the prior's validation samples almost never refine into valid answers, so the
    validation cannot show a gain; the serving decision compares the tuning's fresh draws there, by the
    same margin (a margin no model can clear keeps the prior)."""
    scene_def = load_scene("long_tunnel")
    for margin, may_serve in ((None, True), (1.0, False)):
        service = IKService(world, prior, ServiceConfig(scene_tuning=SceneTuningConfig(enabled=False, publish_margin=margin)))
        try:
            service.apply([AddObject(o) for o in scene_def.obstacles])
            outcome = tune_scene(service, 2.0, Region(*scene_def.regions[0])).result
            rows = SceneTuneConfig().validation_targets * SceneTuneConfig().validation_samples
            assert outcome.success_before * rows < SceneTuneConfig().rare_successes
            assert outcome.judged_on == "fresh draws" and outcome.iterations > 0, outcome
            assert may_serve or not outcome.published
            assert (service.scene_models.served(False) is not None) == outcome.published
        finally:
            service.shutdown()


@pytest.mark.parametrize("elite, learns", [("answers", False), ("best", True)])
def test_an_iteration_without_a_valid_answer_teaches_only_with_the_nearest_miss(robot, world, prior, elite, learns):
    """Where no sample refines into a valid answer (every check fails here), the "answers" elite is empty and
    the model stays as it was; the "best" elite trains on each target's nearest miss."""
    _, _, tuner, run, draw = tuning_run(robot, world, prior, "long_tunnel", replace(SceneTuneConfig(), elite=elite))
    before = [p.detach().clone() for p in run.model.parameters()]
    tuner.tune(run, float("inf"), draw, lambda q: np.zeros(len(q), dtype=bool), stop=lambda: run.iterations >= 2)
    moved = any(not torch.equal(a, b.detach()) for a, b in zip(before, run.model.parameters()))
    assert moved == learns and run.fresh.own_valid == 0


def test_full_pose_scene_tuning_trains_on_pose_misses_too(robot, world):
    """The pose prior over the shelf's region with pose targets: the nearest miss counts the rotation
    error as well, every iteration takes a step, and its fresh draws are all counted."""
    from mace_ros.paths import DEFAULT_POSE_PRIOR
    from mace_ros.prior.checkpoint import load_prior

    pose_prior = load_prior(DEFAULT_POSE_PRIOR, robot.spec)
    config = SceneTuneConfig()
    _, _, tuner, run, draw = tuning_run(robot, world, pose_prior, "shelf", config, full_pose=True)
    before = [p.detach().clone() for p in run.model.parameters()]
    assert draw(4, torch.Generator().manual_seed(0)).rotations.shape == (4, 3, 3)
    tuner.tune(run, float("inf"), draw, lambda q: np.zeros(len(q), dtype=bool), stop=lambda: run.iterations >= 2)
    assert any(not torch.equal(a, b.detach()) for a, b in zip(before, run.model.parameters()))
    assert run.fresh.own_rows == 2 * config.targets_per_iteration * (config.samples_per_target // 2) and run.fresh.own_valid == 0
