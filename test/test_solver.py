"""Contracts of the solve pipeline, on a small prior trained in-session (shared across tests)."""

import time

import pytest
import torch

from mace_ros.errors import InvalidInputError
from mace_ros.ik.score import IKScore
from mace_ros.prior.conditioned import TargetConditioned
from mace_ros.ik.refine import RefineOptions, contact_cost, refine
from mace_ros.ik.solver import BatchSolver, SolveOptions, SolveRequest, Status, solve
from mace_ros.world.shapes import Obstacle, Pose, Primitive, box


@pytest.fixture(scope="module")
def target(robot):
    return robot.tip_position(torch.tensor([0.3, 0.2, -0.2, -2.0, 0.1, 2.2, 0.5]))[0]


def test_refinement_converges_to_a_millimetre(robot):
    gen = torch.Generator().manual_seed(0)
    q_true = robot.uniform(64, gen)
    targets = robot.tip_position(q_true)
    start = robot.clamp(q_true + 0.15 * torch.randn(64, 7, generator=gen))
    refined = refine(robot, start, targets, RefineOptions(iterations=0, polish=30))
    assert (refined.error <= 1e-3).float().mean() >= 0.95
    assert robot.within_limits(refined.q).all()


def test_obstacle_aware_refinement_moves_candidates_out_of_contact(world, robot, prior):
    """Behind a wall, position-only refinement leaves most prior candidates in contact; the null-space
    collision term clears most of them while keeping the tip on the target (judged by the exact check)."""
    world.add(box("wall", (0.02, 1.0, 0.40), (0.45, 0.0, 0.2)))
    field = world.scene.field
    gen = torch.Generator().manual_seed(0)
    blind_free = aware_free = converged = 0
    for target in ([0.55, 0.0, 0.38], [0.6, 0.1, 0.37], [0.55, 0.2, 0.38]):
        target = torch.tensor(target)
        q = prior.sample(target, 64, generator=gen)
        blind = refine(robot, q, target, RefineOptions(iterations=0, polish=12))
        aware = refine(robot, q, target, RefineOptions(), world.spheres, field)
        assert (aware.contact.sum() < contact_cost(world.spheres, field, world.spheres.centres(blind.q), RefineOptions().clearance).sum())
        ok = aware.error <= 1e-3
        converged += int(ok.sum())
        blind_free += int(world.verify(blind.q[blind.error <= 1e-3]).sum())
        aware_free += int(world.verify(aware.q[ok]).sum())
    assert converged >= 0.9 * 3 * 64
    assert aware_free >= 2 * blind_free + 20, (blind_free, aware_free)


def test_the_solver_keeps_the_spheres_the_worlds_padding_farther_from_obstacles(robot, prior, target):
    """The exact check keeps `padding` from obstacles, so refinement aims its sphere margin that much farther:
    without it, answers refined against the bare spheres failed the padded check (side_box at 2 cm: 12 of 30
    solved at 0.1 s, 23 with it)."""
    from mace_ros.world.collision import CollisionWorld
    padded = CollisionWorld(robot, padding=0.03)
    try:
        padded.add(box("wall", (0.02, 1.0, 0.40), (0.45, 0.0, 0.2)))
        solver = BatchSolver(padded, prior, SolveOptions())
        solver.admit(SolveRequest(target, deadline=time.monotonic() + 0.1))
        (group,) = solver._groups.values()
        assert group.options.clearance == pytest.approx(SolveOptions().refine.clearance + 0.03)
        solver.abandon()
    finally:
        padded.close()


def test_solutions_are_valid_distinct_and_ranked(world, robot, prior, target):
    result = solve(target, world, prior, n_solutions=6, budget_s=2.0)
    assert result.ok and len(result.solutions) == 6
    q = result.solutions
    assert robot.within_limits(q).all()
    errors = (robot.tip_position(q) - target).norm(dim=1)
    assert (errors <= 1e-3).all()
    torch.testing.assert_close(errors, result.errors, atol=1e-5, rtol=0)
    assert world.verify(q).all()
    assert torch.cdist(q, q).add(torch.eye(6) * 10).min() > SolveOptions().distinct_threshold
    assert (result.errors.diff() >= 0).all()


def test_seed_ranks_by_joint_distance(world, prior, target):
    seed = torch.tensor([0.3, 0.2, -0.2, -2.0, 0.1, 2.2, 0.5])
    result = solve(target, world, prior, n_solutions=4, budget_s=2.0, seed_q=seed)
    distances = (result.solutions - seed).norm(dim=1)
    assert (distances.diff() >= 0).all()


def test_obstacles_are_avoided_and_can_be_ignored(world, robot, prior, target):
    free = solve(target, world, prior, n_solutions=1, budget_s=2.0).solutions[0]
    # Put a sphere on the elbow of that solution: it must no longer be returned.
    elbow = robot.chain.forward_kinematics(free.unsqueeze(0), end_only=False)["panda_link4"].get_matrix()[0, :3, 3]
    world.add(Obstacle("ball", Pose(tuple(elbow.tolist())), (Primitive("sphere", (0.08,)),)))
    assert world.collides(free).item()
    avoided = solve(target, world, prior, n_solutions=3, budget_s=2.0)
    assert avoided.ok and world.verify(avoided.solutions).all()
    ignored = solve(target, world, prior, n_solutions=1, budget_s=2.0, avoid_collisions=False)
    assert ignored.ok and robot.within_limits(ignored.solutions).all()


def test_a_request_for_more_than_the_time_allows_answers_what_it_found_by_the_deadline(world, prior, target):
    result = solve(target, world, prior, n_solutions=10_000, budget_s=0.3)
    assert result.ok and 0 < len(result.solutions) < 10_000 and result.requested == 10_000
    assert result.stopped == "deadline" and f"{len(result.solutions)} of 10000 solutions" in result.message


def test_failure_causes(world, prior):
    far = solve(torch.tensor([3.0, 0.0, 0.5]), world, prior, budget_s=0.2)
    assert far.status is Status.UNREACHABLE and "reaches" in far.message
    world.add(box("block", (0.2, 0.2, 0.2), (0.5, 0.0, 0.4)))
    inside = solve(torch.tensor([0.5, 0.0, 0.4]), world, prior, budget_s=0.2)
    assert inside.status is Status.TARGET_IN_OBSTACLE and "block" in inside.message
    # Enclose the target in a closed cage: candidates reach it but all collide.
    world.add(Obstacle("cage", Pose((0.45, 0.3, 0.3)), (Primitive("box", (0.3, 0.3, 0.02), Pose((0, 0, 0.15))),
                                                      Primitive("box", (0.3, 0.3, 0.02), Pose((0, 0, -0.15))),
                                                      Primitive("box", (0.02, 0.3, 0.3), Pose((0.15, 0, 0))),
                                                      Primitive("box", (0.02, 0.3, 0.3), Pose((-0.15, 0, 0))),
                                                      Primitive("box", (0.3, 0.02, 0.3), Pose((0, 0.15, 0))),
                                                      Primitive("box", (0.3, 0.02, 0.3), Pose((0, -0.15, 0))))))
    caged = solve(torch.tensor([0.45, 0.3, 0.3]), world, prior, budget_s=1.0)
    assert caged.status is Status.NO_COLLISION_FREE and not caged.ok and len(caged.solutions) == 0
    assert "collide on the robot's meshes" in caged.message and caged.stopped == "collisions"


@pytest.mark.parametrize(
    "kwargs",
    [dict(target=torch.tensor([float("nan"), 0, 0])), dict(target=torch.zeros(2)), dict(n_solutions=0), dict(budget_s=-1.0)],
)
def test_bad_requests_raise(world, prior, kwargs):
    args = dict(target=torch.tensor([0.4, 0.0, 0.4]), n_solutions=1, budget_s=0.1) | kwargs
    with pytest.raises(InvalidInputError):
        solve(args.pop("target"), world, prior, **args)


def test_ik_score_matches_the_paper(world, robot, target):
    # The first reaches the target, the second folds the hand into the base (self-collision).
    q = torch.tensor([[0.3, 0.2, -0.2, -2.0, 0.1, 2.2, 0.5], [0.0, 1.5, 0.0, -3.0, 0.0, 0.0, 0.0]])
    scores = IKScore(robot, world, target)(q)
    assert scores.valid.tolist() == [True, False]
    assert scores.score[0].item() == pytest.approx(1.0, abs=1e-4) and scores.score[1].item() == 0.0


def test_target_conditioned_view(prior, target):
    view = TargetConditioned(prior, target)
    q = view.sample(8)
    torch.testing.assert_close(view.log_prob(q), prior.log_prob(q, target))


def test_a_batch_of_requests_is_solved_together_with_per_request_answers(world, robot, prior):
    from mace_ros.ik.solver import SolveRequest, solve_batch

    world.add(box("wall", (0.02, 1.0, 0.40), (0.45, 0.0, 0.2)))
    targets = [torch.tensor(t) for t in ([0.55, 0.0, 0.38], [0.3, 0.3, 0.5], [0.6, 0.1, 0.37], [3.0, 0.0, 0.0], [0.45, 0.0, 0.2])]
    counts = [1, 4, 2, 1, 1]
    requests = [SolveRequest(t, time.monotonic() + 2.0, n) for t, n in zip(targets, counts)]
    results = solve_batch(requests, world, prior, generator=torch.Generator().manual_seed(0))
    assert [r.status for r in results] == [Status.SUCCESS] * 3 + [Status.UNREACHABLE, Status.TARGET_IN_OBSTACLE]
    for result, target, n in zip(results[:3], targets, counts):
        assert len(result.solutions) == n and result.scene_version == world.version
        assert world.verify(result.solutions).all()
        assert ((robot.tip_position(result.solutions) - target).norm(dim=1) <= 1e-3).all()


def test_requests_that_finish_together_share_their_exact_checks(world, robot, prior):
    """Many goals of one batch finish in the same iterations: their candidates go to the exact check
    together (a call costs more before its first configuration than for each one after), yet each
    request gets its own verified answer and only the checks it needs."""
    from mace_ros.ik.solver import BatchSolver, SolveRequest

    gen = torch.Generator().manual_seed(3)
    targets = robot.tip_position(robot.uniform(24, gen))
    calls, checked = [], []
    verify = world.verify

    def counting(q, *args, **kwargs):
        calls.append(len(q))
        return verify(q, *args, **kwargs)

    world.verify = counting
    try:
        solver = BatchSolver(world, prior, generator=gen, max_rows=24 * 4)
        jobs = [solver.admit(SolveRequest(t, time.monotonic() + 5.0, rows=4)) for t in targets]
        while solver.active:
            solver.step()
    finally:
        world.verify = verify
    assert all(job.result.ok for job in jobs)
    for job, target in zip(jobs, targets):
        assert world.verify(job.result.solutions).all()
        assert (robot.tip_position(job.result.solutions) - target).norm(dim=1).max() <= 1e-3
        checked.append(job.result.stats.checked)
    assert len(calls) <= len(jobs) // 2  # one call per request before
    assert sum(checked) == sum(calls) and max(checked) <= 2  # free space: a clear candidate is checked alone


def test_batch_goals_waiting_for_rows_are_drawn_for_in_the_pass_made_anyway(world, robot, prior):
    """With rows for only four of 32 batch goals at once, the others' candidates come from the
    sampling passes made for the first ones (a pass costs more before its first row than for each
    after): far fewer passes than goals, and every goal still its own valid answer. A seeded goal
    is not drawn ahead (its seed goes in with its first draws)."""
    from mace_ros.ik.solver import BatchSolver, SolveRequest

    gen = torch.Generator().manual_seed(5)
    targets = robot.tip_position(robot.uniform(32, gen))
    seed = robot.uniform(1, gen)[0]
    passes = []
    sample = prior.sample

    def counting(*args, **kwargs):
        passes.append(args[1] if len(args) > 1 else kwargs["n"])
        return sample(*args, **kwargs)

    prior.sample = counting
    try:
        solver = BatchSolver(world, prior, generator=gen, max_rows=4 * 4)
        jobs = [solver.admit(SolveRequest(t, time.monotonic() + 10.0, rows=4)) for t in targets]
        seeded = solver.admit(SolveRequest(robot.tip_position(seed[None])[0], time.monotonic() + 10.0, seed_q=seed, rows=4))
        solver.step()
        assert not len(seeded.reserve) and seeded.stats.sampled == 0  # waits for its rows undrawn
        drawn_ahead = sum(1 for job in jobs if job.stats.sampled and not job.stats.rounds)
        assert drawn_ahead >= 8
        while solver.active:
            solver.step()
    finally:
        prior.sample = sample
    for job, target in zip(jobs, targets):
        assert job.result.ok and world.verify(job.result.solutions).all()
        assert (robot.tip_position(job.result.solutions) - target).norm(dim=1).max() <= 1e-3
    assert seeded.result.ok and seeded.result.stats.rounds >= 1
    assert len(passes) <= len(jobs) // 3


def test_a_scene_models_one_answer_request_draws_its_first_round_from_it_alone(world, robot, prior):
    """A model's sampling pass costs more before its first row than for each one after: the first
    round of a one-answer request comes from the scene model alone, the prior's share from the second
    round on; a request for many answers gets the prior's share in its first round too."""
    import copy

    from mace_ros.ik.solver import BatchSolver, SceneModel, SolveRequest

    scene_model = copy.deepcopy(prior).eval().requires_grad_(False)
    drawn = {"prior": 0, "scene": 0}

    def counting(model, key):
        sample = model.sample

        def wrapped(*args, **kwargs):
            drawn[key] += 1
            return sample(*args, **kwargs)
        model.sample = wrapped

    counting(prior, "prior")
    counting(scene_model, "scene")
    try:
        solver = BatchSolver(world, prior, generator=torch.Generator().manual_seed(2))
        solver.set_scene_model(SceneModel(scene_model, world.version, False, "scene model"))
        target = robot.tip_position(robot.uniform(1, torch.Generator().manual_seed(4)))[0]
        one = solver.admit(SolveRequest(target, time.monotonic() + 5.0))
        solver.step()
        assert one.served_by == "scene model" and drawn == {"prior": 0, "scene": 1}
        many = solver.admit(SolveRequest(target, time.monotonic() + 5.0, 8))
        solver.step()
        assert drawn["prior"] == 1 and drawn["scene"] == 2
        while solver.active:
            solver.step()
    finally:
        del prior.sample
    assert one.result.ok and world.verify(one.result.solutions).all()
    assert many.result.ok and world.verify(many.result.solutions).all()


def test_only_the_priors_draws_for_many_full_pose_answers_are_tempered(world, robot, prior):
    """A full pose has few solutions, and a sharp prior's draws refine onto the same ones: a request for
    many full-pose answers draws from the prior at `pose_answers_temperature`; one answer, a position, or a
    scene model's share draw as trained."""
    import copy

    from mace_ros.ik.solver import BatchSolver, SceneModel, SolveOptions, SolveRequest
    from mace_ros.paths import DEFAULT_POSE_PRIOR
    from mace_ros.prior.checkpoint import load_prior

    pose_prior = load_prior(DEFAULT_POSE_PRIOR, robot.spec)
    scene_model = copy.deepcopy(pose_prior).eval().requires_grad_(False)
    seen: list[tuple[str, float]] = []

    def recording(model, key):
        sample = model.sample

        def wrapped(*args, temperature: float = 1.0, **kwargs):
            seen.append((key, temperature))
            return sample(*args, temperature=temperature, **kwargs)
        model.sample = wrapped

    for model, key in ((prior, "position"), (pose_prior, "pose"), (scene_model, "scene")):
        recording(model, key)
    tip = robot.tip_pose(robot.uniform(1, torch.Generator().manual_seed(6)))[0]

    def first_draws(n: int, full_pose: bool, with_scene_model: bool = False) -> set[tuple[str, float]]:
        solver = BatchSolver(world, prior, SolveOptions(pose_answers_temperature=3.0), torch.Generator().manual_seed(1),
                             pose_prior=pose_prior)
        if with_scene_model:
            solver.set_scene_model(SceneModel(scene_model, world.version, True, "scene model"))
        seen.clear()
        job = solver.admit(SolveRequest(tip[:3, 3], time.monotonic() + 5.0, n, rotation=tip[:3, :3] if full_pose else None))
        solver.step()
        while solver.active:
            solver.step()
        assert job.result.ok and world.verify(job.result.solutions).all()
        return set(seen)

    try:
        assert first_draws(8, full_pose=True) == {("pose", 3.0)}
        assert first_draws(1, full_pose=True) == {("pose", 1.0)}
        assert first_draws(8, full_pose=False) == {("position", 1.0)}
        assert first_draws(8, full_pose=True, with_scene_model=True) == {("scene", 1.0), ("pose", 3.0)}
    finally:
        del prior.sample  # the session's prior


def test_finished_rows_of_many_requests_are_ranked_per_request_clear_first(world, prior):
    """One ranking pass over a group's finished rows gives each request its own converged candidates,
    in the order they are checked: clear on the sphere model first (smallest error first), then the
    `checks_wanted` least in contact (least first); random rows of two requests, shuffled together."""
    solver = BatchSolver(world, prior)
    deadline = time.monotonic() + 5.0
    for target in ([0.4, 0.1, 0.5], [0.5, -0.1, 0.4]):
        solver.admit(SolveRequest(torch.tensor(target), deadline))
    (group,) = solver._groups.values()
    gen = torch.Generator().manual_seed(3)
    capped = False
    for n in (1, 7, 40):
        slot = torch.randint(0, 2, (n,), generator=gen)
        q = torch.randn(n, 7, generator=gen)
        residual = torch.rand(n, 3, generator=gen) * 1e-3
        converged = torch.rand(n, generator=gen) < 0.8
        contact = torch.where(torch.rand(n, generator=gen) < 0.5, torch.zeros(n), torch.rand(n, generator=gen))
        none = torch.zeros(n, dtype=torch.bool)
        before = [job.stats.converged for job in group.jobs]
        checks = {id(c.job): c for c in solver._checks(group, slot, q, residual, converged, contact, none, none)}
        for index, job in enumerate(group.jobs):
            mine = (converged & (slot == index)).nonzero().flatten().tolist()
            assert job.stats.converged - before[index] == len(mine)
            if not mine:
                assert id(job) not in checks
                continue
            ranked = sorted(mine, key=lambda i: (bool(contact[i] > 0), float(contact[i]) if contact[i] > 0 else float(residual[i].norm())))
            clear = sum(1 for i in mine if contact[i] <= 0)
            capped |= len(mine) - clear > job.checks_wanted
            c = checks[id(job)]
            assert torch.equal(c.q, q[ranked[: clear + job.checks_wanted]])
            assert c.clear == clear
    assert capped  # the 40 rows leave some request more candidates in contact than it checks
