"""The anytime solver and its one time budget: measured stage costs, the seed as the first candidate,
answers with what was found by the deadline, and overload shed at once instead of spread thin.

No test here asserts a wall-clock latency: each asserts codes, counts, validity and ordering, so that
it holds on a machine of any speed.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch

from bench.oracle import Oracle
from pace import one_answer_s
from mace_ros.ik.budget import MAX_OVERRUN_S, OVERRUN_HALF_LIFE_S, REPLY_RESERVE_S, LinearCost, ReplyCost, SolveTime, StageCosts, TimeBudget
from mace_ros.ik.solver import DRAW_SHARE, MIN_ROWS, SPLIT_MARGIN, BatchSolver, SolveOptions, SolveRequest, Status, solve
from mace_ros.world.shapes import box

FREE_TARGET = torch.tensor([0.5, 0.1, 0.4])


@pytest.mark.parametrize("timeout", [0.001, 0.04, 0.1, 1.0, 30.0])
def test_the_budget_keeps_at_most_a_fifth_of_the_timeout_for_the_reply(timeout):
    budget = TimeBudget.starting(timeout, received=100.0)
    assert budget.reply_reserve_s == pytest.approx(min(REPLY_RESERVE_S, 0.2 * timeout))
    assert 100.0 + 0.8 * timeout <= budget.deadline < 100.0 + timeout


@pytest.mark.parametrize("slowdown", [0.3, 1.0, 3.0, 10.0])
def test_a_stage_cost_follows_the_machine_it_runs_on_and_never_goes_negative(slowdown):
    rng = np.random.default_rng(0)
    cost = LinearCost(0.002, 5e-5)
    for _ in range(120):
        units = float(rng.integers(1, 200))
        cost.observe(units, slowdown * (0.002 + 5e-5 * units) * rng.uniform(0.9, 1.1))
    assert cost(64) == pytest.approx(slowdown * (0.002 + 5e-5 * 64), rel=0.1)
    for units, seconds in ((0.0, 0.0), (10.0, -1.0), (10.0, math.nan), (0.0, 1e-9)):  # degenerate calls are ignored or bounded
        cost.observe(units, seconds)
        assert cost(10.0) > 0 and math.isfinite(cost(10.0))


def test_one_slow_call_moves_a_stage_cost_a_bounded_step():
    cost = LinearCost(0.002, 5e-5)
    before = cost(64)
    cost.observe(64, 1000 * before)  # a preemption, a cold cache
    assert before < cost(64) <= cost.max_jump * before


def test_a_slower_machine_measured_makes_the_costs_follow():
    costs = StageCosts.defaults()
    before = costs.iterate(64)
    for _ in range(60):
        costs.iterate.observe(64, 3 * before)
    assert costs.iterate(64) == pytest.approx(3 * before, rel=0.15)
    assert costs.draw_size(0.0, 8, 256) == 8 and costs.draw_size(10.0, 8, 256) == 256


def test_the_solve_time_follows_what_requests_take_and_sheds_on_a_quick_solve():
    """Shedding is for what cannot be served: a request is turned away only when even a quick solve
    (the mean less the spread, at least a quarter of the mean) would not fit."""
    solve = SolveTime()
    for seconds in [0.05, 0.07] * 60:
        solve.observe(seconds)
    assert solve.mean_s == pytest.approx(0.06, abs=0.005) and solve.deviation_s == pytest.approx(0.01, abs=0.003)
    assert solve.needed_s == pytest.approx(0.05, abs=0.005)
    wild = SolveTime()
    for seconds in [0.001, 0.2] * 60:
        wild.observe(seconds)
    assert wild.needed_s == pytest.approx(0.25 * wild.mean_s)


def test_a_seed_one_small_step_from_an_answer_yields_that_answer_along_a_path(world, robot, prior):
    """Continuity: each target a centimetre along a line, seeded with the previous answer, gets the
    answer next to it (MoveIt's solvers start from the seed; random draws would jump between branches)."""
    gen = torch.Generator().manual_seed(3)
    # Budgets far beyond need (a solve stops once it has its answer): the first solve of a process pays
    # its cold start, seconds on a loaded machine.
    start = solve(FREE_TARGET, world, prior, budget_s=10.0, generator=gen)
    assert start.ok
    q, path = start.solutions[0], []
    oracle = Oracle([])
    for k in range(1, 6):
        target = FREE_TARGET + torch.tensor([0.0, 0.01 * k, 0.0])
        step = solve(target, world, prior, budget_s=10.0, seed_q=q, generator=gen)
        assert step.ok, step.message
        assert oracle.valid(step.solutions[0].double().numpy(), target.tolist())
        path.append(float((step.solutions[0] - q).norm()))
        q = step.solutions[0]
    assert max(path) < 0.1, path  # a 1 cm move of the tip is a few hundredths of a radian near the seed


def test_the_seed_is_refined_first_and_answers_are_ranked_by_distance_to_it(world, robot, prior):
    seed = torch.tensor([0.3, 0.2, -0.2, -2.0, 0.1, 2.2, 0.5])
    target = robot.tip_position((seed + 0.02).unsqueeze(0))[0]
    result = solve(target, world, prior, n_solutions=4, budget_s=2.0, seed_q=seed)
    assert result.ok and float((result.solutions[0] - seed).norm()) < 0.1
    distances = (result.solutions - seed).norm(dim=1)
    assert (distances.diff() >= 0).all()


def test_many_answers_in_a_short_time_answers_with_what_it_found(world, prior):
    """256 asked in three single answers' worth of time: SUCCESS with the k found (k >= 1), and the
    result says how many were asked and why it stopped. The budget is a ratio to this machine's pace:
    a fixed 40 ms held all 256 on a fast quiet machine (33 ms) and not one answer on a core shared with
    a CPU-bound process. Whether 40 ms suffices where is `bench contention`'s."""
    one = one_answer_s(lambda: solve(FREE_TARGET, world, prior, n_solutions=1, budget_s=1.0))
    result = solve(FREE_TARGET, world, prior, n_solutions=256, budget_s=3 * one)
    assert result.ok, result.message
    assert 1 <= len(result.solutions) < 256 and result.requested == 256 and result.stopped == "deadline"
    assert world.verify(result.solutions).all()


class ManualClock:
    """The solver's clock, moved by the test: what happens by a deadline then depends on the steps
    taken, not on how fast this machine runs them."""

    def __init__(self) -> None:
        self.now = 1000.0

    def monotonic(self) -> float:
        return self.now


def test_overload_is_shed_before_its_work_runs_and_the_admitted_are_served(world, robot, prior, monkeypatch):
    """Eight requests due in 1 s (a quick solve measured at 0.4 s) and rows for four at a time: the
    first four start; the others wait, and once their time left no longer holds a quick solve they are
    answered OVERLOADED without a candidate drawn for them. A request due too soon is shed at admission."""
    clock = ManualClock()
    monkeypatch.setattr("mace_ros.ik.solver.time", clock)
    world.add(box("wall", (0.02, 1.0, 0.40), (0.45, 0.0, 0.2)))
    costs = StageCosts.defaults()
    costs.solve = SolveTime(mean_s=0.5, deviation_s=0.1)
    # Rows for four: a one-answer request near an obstacle refines refine_top_k // 2 = 32 rows.
    solver = BatchSolver(world, prior, generator=torch.Generator().manual_seed(0), costs=costs, max_rows=4 * 32)
    deadline = clock.now + 1.0
    targets = [torch.tensor([0.55, -0.15 + 0.05 * k, 0.38]) for k in range(8)]
    jobs = [solver.admit(SolveRequest(t, deadline)) for t in targets]
    assert all(j.result is None for j in jobs), "each could still be served: none is turned away on a forecast"
    hopeless = solver.admit(SolveRequest(targets[0], clock.now + 0.01))
    assert hopeless.result.status is Status.OVERLOADED and "ms left" in hopeless.result.message
    solver.step()
    started = [j for j in jobs if j.stats.rounds]
    assert len(started) == 4 and all(j.result is None or j.result.ok for j in started)
    clock.now = deadline - 0.35  # less than a quick solve left for the four still waiting
    while solver.active:
        solver.step()
        clock.now += 0.001
    shed = [j for j in jobs if j.result.status is Status.OVERLOADED]
    assert shed == [j for j in jobs if j not in started], "the waiting ones are shed, the started ones are not"
    assert all(len(j.result.solutions) == 0 and j.result.stats.sampled == 0 for j in shed), "shed work never ran"
    assert "waited" in shed[0].result.message and "ms left" in shed[0].result.message
    for job in started:
        assert job.result.ok, job.result.message
        assert world.verify(job.result.solutions).all()


def test_a_stage_remembers_its_worst_recent_overrun_and_forgets_it_in_seconds(monkeypatch):
    """A call that ran 30 ms past its cost (the process was preempted) is kept as the margin for the
    calls after it, halves every OVERRUN_HALF_LIFE_S unless renewed, and is capped; calls on time
    leave it at 0."""
    clock = ManualClock()
    monkeypatch.setattr("mace_ros.ik.budget.time", clock)
    cost = LinearCost(0.002, 5e-5)
    for _ in range(20):
        cost.observe(10, cost(10))
    assert cost.overrun_s == 0.0
    cost.observe(10, cost(10) + 0.03)
    assert cost.overrun_s == pytest.approx(0.03, rel=0.01)
    clock.now += OVERRUN_HALF_LIFE_S
    cost.observe(10, cost(10))
    assert cost.overrun_s == pytest.approx(0.015, rel=0.01), "calls on time do not renew it"
    clock.now += 10 * OVERRUN_HALF_LIFE_S
    assert cost.overrun_s < 1e-4
    cost.observe(10, 5.0)
    assert cost.overrun_s == MAX_OVERRUN_S
    costs = StageCosts.defaults()
    costs.iterate.observe(64, costs.iterate(64) + 0.02)
    assert costs.overrun_s == pytest.approx(0.02, rel=0.01), "a step's margin holds its iteration's overrun"


@pytest.mark.parametrize("slowdown, budget", [(1.0, 0.1), (5.0, 0.1), (SPLIT_MARGIN, 2.0)])
def test_a_sampling_pass_that_runs_slower_than_measured_stops_at_its_share_of_the_time(world, prior, monkeypatch, slowdown, budget):
    """The core becomes `slowdown` times slower than the costs measured so far (another process took
    it). Where the planned pass is a large part of its share of the time left, it reads its own pace
    after the rows the request needs and draws only what still fits, instead of overrunning it by the
    slowdown; where the share holds SPLIT_MARGIN such passes, it is one call (a split pays the pass's
    fixed cost twice) and ends within the share at that slowdown. At the measured pace it draws the
    whole batch it planned."""
    clock = ManualClock()
    monkeypatch.setattr("mace_ros.ik.solver.time", clock)
    costs = StageCosts.defaults()
    model_sample = prior.sample
    calls = []

    def slow_sample(conditions, n, generator=None, temperature=1.0):  # takes `slowdown` x what the cost model predicts
        calls.append(n)
        clock.now += slowdown * costs.sample(n * len(conditions))
        return model_sample(conditions, n, generator=generator, temperature=temperature)

    monkeypatch.setattr(prior, "sample", slow_sample)
    solver = BatchSolver(world, prior, generator=torch.Generator().manual_seed(0), costs=costs)
    started = clock.now
    job = solver.admit(SolveRequest(FREE_TARGET, started + budget, n_solutions=4))
    planned = costs.draw_size(DRAW_SHARE * budget, job.top_k, job.batch)
    solver.step()
    if slowdown == 1.0:
        assert job.stats.sampled == planned
    elif budget > 1.0:
        assert job.stats.sampled == planned and calls == [planned]
    else:
        assert job.top_k <= job.stats.sampled < planned and len(calls) == 2
    assert clock.now - started <= DRAW_SHARE * budget, "the pass ended within its share of the time left"


def test_a_request_that_arrives_while_others_refine_gets_a_round_cut_to_the_time_not_shed(world, prior, monkeypatch):
    """Sampling has become expensive (a busy core: 32 draws would take 0.5 s) and one request is
    refining. A second one arrives with 0.25 s left, more than a quick solve needs: it is not shed for
    the cost of a full sampling pass it need not take; it gets a first round of the draws that fit a
    share of its time (MIN_ROWS at the least), and every open request waits no longer than that pass."""
    clock = ManualClock()
    monkeypatch.setattr("mace_ros.ik.solver.time", clock)
    costs = StageCosts(LinearCost(0.01, 0.015), LinearCost(0.0025, 2e-5), LinearCost(0.001, 2e-4), SolveTime(0.05, 0.01))
    solver = BatchSolver(world, prior, generator=torch.Generator().manual_seed(0), costs=costs)
    running = solver.admit(SolveRequest(FREE_TARGET, clock.now + 2.0))
    solver.step()
    assert running.stats.rounds == 1 and running.result is None
    arrived = solver.admit(SolveRequest(FREE_TARGET + torch.tensor([0.0, 0.05, 0.0]), clock.now + 0.25))
    solver.step()
    assert arrived.result is None or arrived.result.status is not Status.OVERLOADED, arrived.result.message
    assert arrived.stats.rounds == 1
    fits = int(costs.sample.units_in(DRAW_SHARE * 0.25))
    assert arrived.stats.sampled == max(MIN_ROWS, fits) < arrived.batch
    while solver.active:
        solver.step()
        clock.now += 0.005
    assert running.result.ok and arrived.result.ok, (running.result.message, arrived.result.message)
    assert world.verify(torch.cat([running.result.solutions, arrived.result.solutions])).all()


def test_requests_get_rows_earliest_deadline_first(world, prior):
    """With rows for only one request at a time, the one due first is refined first."""
    rows = SolveOptions().free_space_rows  # a one-answer request's in free space
    solver = BatchSolver(world, prior, max_rows=rows, generator=torch.Generator().manual_seed(0))
    now = time.monotonic()
    late = solver.admit(SolveRequest(FREE_TARGET, now + 5.0))
    soon = solver.admit(SolveRequest(FREE_TARGET + torch.tensor([0.0, 0.05, 0.0]), now + 2.0))
    solver.step()
    assert soon.stats.rounds == 1 and late.stats.rounds == 0
    while solver.active:
        solver.step()
    assert soon.result.ok and late.result.ok


def test_a_many_goal_reply_keeps_a_reserve_that_grows_with_its_goals_and_its_measured_cost():
    """1,000 full-pose answers overran a 0.5 s timeout by 50-80 ms with the fixed 20 ms reserve: the
    reserve grows with the goals, by the measured cost of building one answer (and as much again to send it)."""
    cost = ReplyCost(per_goal_s=1e-5)
    assert cost.reserve_s(0, 0.02) == 0.02 and cost.reserve_s(1000, 0.02) == pytest.approx(0.04)
    for _ in range(40):
        cost.observe(1000, 0.05)  # 50 us an answer, as measured by the edge
    assert cost.per_goal_s == pytest.approx(5e-5, rel=1e-3) and cost.reserve_s(1000, 0.02) == pytest.approx(0.12, rel=1e-2)
    budget = TimeBudget.starting(0.5, reply_reserve_s=cost.reserve_s(1000, 0.02))
    assert budget.reply_reserve_s == pytest.approx(0.1)  # never more than a fifth of the timeout


def test_a_one_answer_request_where_no_obstacle_matters_takes_fewer_rows(world, prior):
    """Without obstacles (or ignoring them) nearly every converged candidate is valid: a one-answer request
    refines `free_space_rows`; among obstacles it keeps the larger round; each is answered."""
    options = SolveOptions()
    solver = BatchSolver(world, prior, options, generator=torch.Generator().manual_seed(0))
    now = time.monotonic()
    free = solver.admit(SolveRequest(FREE_TARGET, now + 2.0))
    world.add(box("wall", (0.02, 1.0, 0.40), (0.45, 0.0, 0.2)))
    near_wall = solver.admit(SolveRequest(torch.tensor([0.55, 0.0, 0.38]), now + 2.0))
    ignoring = solver.admit(SolveRequest(torch.tensor([0.55, 0.0, 0.38]), now + 2.0, avoid_collisions=False))
    many = solver.admit(SolveRequest(FREE_TARGET, now + 2.0, n_solutions=4, avoid_collisions=False))
    assert (free.top_k, free.batch) == (options.free_space_rows, 2 * options.free_space_rows) == (ignoring.top_k, ignoring.batch)
    assert (near_wall.top_k, near_wall.batch) == (options.refine_top_k // 2, options.batch_size // 4)
    assert (many.top_k, many.batch) == (options.refine_top_k, options.batch_size)
    while solver.active:
        solver.step()
    assert all(job.result.ok for job in (free, near_wall, ignoring, many))


def test_a_cancelled_request_is_answered_at_once_and_only_once(world, prior):
    """Another solver answered it: it stops, is answered TIMED_OUT ("cancelled") with nothing, and leaves the solver."""
    solver = BatchSolver(world, prior, generator=torch.Generator().manual_seed(0))
    answers = []
    job = solver.admit(SolveRequest(FREE_TARGET, time.monotonic() + 5.0, n_solutions=256), on_done=answers.append)
    solver.step()
    solver.cancel(job)
    solver.cancel(job)
    assert len(answers) == 1 and answers[0].status is Status.TIMED_OUT and "cancelled" in answers[0].message
    assert answers[0].stopped == "cancelled" and not solver.active
