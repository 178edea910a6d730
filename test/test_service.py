"""IKService without ROS: deadlines under concurrent requests, scene edits during solves, the tune
queue, tuning that yields to requests, no tuned model kept alive by finished jobs."""

from __future__ import annotations

import gc
import threading
import time
import weakref
from dataclasses import replace

import numpy as np
import pytest
import torch

from bench.oracle import Oracle
from pace import StallProbe, one_answer_s
from mace_ros.errors import InvalidInputError, MaceError
from mace_ros.ik.solver import SolveOptions, SolveRequest, SolveResult, Status
from mace_ros.mace import TunerConfig
from mace_ros.service.ik_service import IKService, ServiceConfig, UnreachableTargetError
from mace_ros.service.tune_queue import JobState, TuneJob, TuneQueueFullError
from mace_ros.paths import DEFAULT_POSE_PRIOR, DEFAULT_PRIOR
from mace_ros.service.solver_pool import SolverPool
from mace_ros.service.solver_process import EngineSpec, split_cpus
from mace_ros.world.collision import AddObject, CollisionWorld
from mace_ros.world.robot import DEFAULT_ROBOT_CONFIG
from mace_ros.world.shapes import Obstacle, Pose, Primitive, box

pytestmark = pytest.mark.timeout(300)
TARGET = torch.tensor([0.5, 0.1, 0.4])
FAR = torch.tensor([2.0, 0.0, 0.5])
LATE_MARGIN = 0.02  # an answer may come this long after its timeout (the bound clients are promised)


# No early stop (rate 0): in free space the prior is already collision-free and would stop at once.
CONFIG = ServiceConfig(tuner=TunerConfig(n_samples=64, time_budget_s=1.0), default_time_budget_s=1.0,
                       default_target_success_rate=0.0, tune_queue_size=1)


@pytest.fixture()
def service(world, prior):
    s = IKService(world, prior, CONFIG)
    yield s
    s.shutdown()


@pytest.fixture(scope="module")
def process_service(robot, prior):
    """The service with its solver in a process of its own (what the node runs)."""
    world = CollisionWorld(robot)
    spec = EngineSpec(str(DEFAULT_ROBOT_CONFIG), robot.spec.base_link, robot.spec.tip_link, "cpu", str(DEFAULT_PRIOR),
                      str(DEFAULT_POSE_PRIOR), "auto", 0.0, CONFIG.solve)
    s = IKService(world, prior, CONFIG, solver_process=SolverPool([spec]))
    yield s
    s.shutdown()
    world.close()


@pytest.fixture(params=["thread", "process"])
def either_service(request):
    """Both ways to solve: in this process's solver thread, and in the solver process."""
    s = request.getfixturevalue("service" if request.param == "thread" else "process_service")
    s.clear()
    return s


def test_tuned_posterior_is_cached_per_scene_version_and_dropped_on_change(service):
    job = service.submit(TuneJob(TARGET, service.tuner_config(0.5), "action"))
    assert job.wait(30) and job.result is not None and job.result.iterations > 0 and job.result.cached
    assert service.posterior_for(TARGET) is not None
    assert "tuned posterior" in service.solve(TARGET, timeout_s=0.3).source
    assert service.solve(TARGET, timeout_s=0.3, use_tuned=False).source == "prior"
    service.apply([])  # no change: the cache stays
    assert service.posterior_for(TARGET) is not None
    service.apply([AddObject(box("far", (0.1, 0.1, 0.1), (-0.6, -0.6, 0.1)))])
    assert service.posterior_for(TARGET) is None


def test_newer_goal_supersedes_and_cancel_stops(service):
    done = []
    first = service.submit_goal(TARGET, on_done=done.append)
    time.sleep(0.2)
    second = service.submit_goal(torch.tensor([0.4, -0.2, 0.3]), on_done=done.append)
    assert first.wait(30) and second.wait(30)
    assert first.cancel_requested and not second.cancel_requested
    assert second.result is not None and second.state is JobState.DONE
    assert done == [first, second]
    long = service.submit(TuneJob(TARGET, service.tuner_config(30.0), "action"))
    time.sleep(0.3)
    service.cancel(long)
    assert long.wait(5) and long.result.cancelled and not long.result.cached


def test_requests_are_validated(service):
    with pytest.raises(InvalidInputError):
        service.solve(torch.tensor([float("nan"), 0, 0]))
    with pytest.raises(InvalidInputError):
        service.solve(TARGET, n_solutions=10_000)
    with pytest.raises(InvalidInputError):
        service.solve(TARGET, timeout_s=-1)
    with pytest.raises(InvalidInputError):
        service.tuner_config(time_budget_s=-2)
    with pytest.raises(InvalidInputError):
        service.tuner_config(target_success_rate=1.5)


def test_concurrent_requests_are_answered_by_their_deadline(either_service):
    """Eight clients at once, 0.1 s each (or four single answers' worth where this machine is slower
    now): no answer later than timeout + 20 ms; what the solver could not serve in time is shed with
    that cause, the rest were solved."""
    timeout = max(0.1, 4 * one_answer_s(lambda: either_service.solve(TARGET, 1, 1.0)))
    latencies, answers = [], []
    lock = threading.Lock()

    def client(k: int) -> None:
        for i in range(6):
            target = TARGET + torch.tensor([0.0, 0.02 * ((k + i) % 5), 0.0])
            ticket = either_service.submit_solve(target, 1 + (k % 2) * 3, timeout)
            answer = ticket.wait(5)
            with lock:
                latencies.append(time.monotonic() - ticket.submitted)
                answers.append(answer)

    threads = [threading.Thread(target=client, args=(k,)) for k in range(8)]
    with StallProbe() as stalls:
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    assert len(answers) == 48
    # The promise is timeout + 20 ms of the service's own time; what the machine stalled this process
    # (other work preempting it, ~1 ms on a quiet machine) is not the service's to keep.
    latest = sorted(zip(latencies, answers), key=lambda entry: entry[0])[-3:]
    assert max(latencies) <= timeout + LATE_MARGIN + stalls.worst_s, (
        timeout, stalls.worst_s, [(round(t, 3), a.timed_out or a.result.message) for t, a in latest])
    # What is not answered was shed (never started, or waited for rows) or ran out of time, and says so.
    missed = [a for a in answers if not a.ok]
    assert all("overloaded" in a.timed_out if a.result is None else a.result.status in (Status.OVERLOADED, Status.TIMED_OUT)
               for a in missed), [a.timed_out or a.result.message for a in missed]
    assert sum(a.ok for a in answers) >= 8, ("the solver should still answer a good share", sum(a.ok for a in answers),
                                             sorted({(a.timed_out or a.result.message)[:90] for a in missed})[:4])


def test_scene_edits_during_solves_are_seen_by_the_version_the_answer_names(either_service):
    """A wall flips between two places while requests run; each answer is judged by the independent
    oracle in the scene it names."""
    walls = {
        "right": Obstacle("wall", Pose((0.3, -0.3, 0.4)), (Primitive("box", (0.6, 0.02, 0.8)),)),
        "left": Obstacle("wall", Pose((0.3, 0.3, 0.4)), (Primitive("box", (0.6, 0.02, 0.8)),)),
    }
    oracles = {name: Oracle([wall]) for name, wall in walls.items()}
    scene_of: dict[int, str] = {}
    apply_times: list[float] = []
    stop = threading.Event()

    def churn() -> None:
        i = 0
        while not stop.is_set():
            name = ("left", "right")[i % 2]
            start = time.monotonic()
            scene_of[either_service.apply([AddObject(walls[name])])] = name
            apply_times.append(time.monotonic() - start)
            i += 1
            time.sleep(0.02)

    scene_of[either_service.apply([AddObject(walls["right"])])] = "right"
    driver = threading.Thread(target=churn)
    driver.start()
    answered = 0
    try:
        i = 0
        # At least 24 solves, and on until the scene has changed ten times meanwhile (a fast machine
        # does 24 solves in fewer edits): what the answers name must be followed through many edits.
        while (i < 24 or len(scene_of) < 10) and i < 500:
            target = (0.5, -0.15 + 0.3 * (i % 4) / 3, 0.4)
            i += 1
            answer = either_service.solve(torch.tensor(target), 2, 0.15)
            if answer.result is None or not answer.ok:
                continue
            answered += 1
            oracle = oracles[scene_of[answer.scene_version]]
            for q in answer.result.solutions.double().numpy():
                assert oracle.valid(q, target), (answer.scene_version, q)
    finally:
        stop.set()
        driver.join()
    assert answered >= 6
    assert len(scene_of) >= 10, "the scene should have changed many times meanwhile"  # else 500 solves ran
    assert np.percentile(apply_times, 99) < 0.05, "scene edits must not wait behind solves"


def test_a_dead_solver_process_costs_answers_not_the_service(robot, prior):
    """If the solver process dies, requests are answered with the error at once (no hang, no crash)."""
    world = CollisionWorld(robot)
    spec = EngineSpec(str(DEFAULT_ROBOT_CONFIG), robot.spec.base_link, robot.spec.tip_link, "cpu", str(DEFAULT_PRIOR), None, "auto", 0.0,
                      CONFIG.solve)
    s = IKService(world, prior, CONFIG, solver_process=SolverPool([spec]))
    try:
        assert s.solve(TARGET, 1, 0.3).ok
        s._process.members[0]._process.kill()
        s._process.members[0]._process.join(5)
        start = time.monotonic()
        answer = s.solve(TARGET, 1, 0.3)
        assert not answer.ok and "solver process" in answer.error and time.monotonic() - start < 0.5
        version = s.scene_version
        assert s.apply([AddObject(box("crate", (0.1, 0.1, 0.1), (-0.5, 0.5, 0.2)))]) == version + 1  # edits go on
        assert "solver process" in s.solve(TARGET, 1, 0.3).error
    finally:
        s.shutdown()
        world.close()


def test_a_solver_pool_spreads_concurrent_requests_keeps_every_member_in_the_scene_and_outlives_a_member(robot, prior, monkeypatch):
    """Two solver processes: a request alone goes to the first; concurrent ones are spread, each
    answer valid in the scene every member was given; when one member dies, what it held is answered
    with the error once and the other goes on serving."""
    world = CollisionWorld(robot)
    spec = EngineSpec(str(DEFAULT_ROBOT_CONFIG), robot.spec.base_link, robot.spec.tip_link, "cpu", str(DEFAULT_PRIOR), None, "auto", 0.0,
                      CONFIG.solve)
    pool = SolverPool([spec, spec])
    admitted = [0, 0]
    for i, member in enumerate(pool.members):
        def counting(requests, i=i, admit=member.admit_many):
            admitted[i] += len(requests)
            return admit(requests)
        member.admit_many = counting
    s = IKService(world, prior, CONFIG, solver_process=pool)
    wall = box("wall", (0.02, 1.0, 0.40), (0.45, 0.0, 0.2))
    try:
        s.apply([AddObject(wall)])
        oracle = Oracle([wall])
        for _ in range(3):
            assert s.solve(TARGET, 1, 0.5).ok
        # One request at a time: the first member, on its own core (unless it is still finishing a copy a
        # hedge won: then the second); hedges may add copies on the second.
        assert admitted[0] >= 2, admitted
        from mace_ros.service import solver_pool
        monkeypatch.setattr(solver_pool, "HEDGE_AFTER_S", 0.0)  # a one-answer request hedged at the next step
        answer = s.solve(TARGET, 1, 0.5)
        assert answer.ok and oracle.valid(answer.result.solutions[0].double().numpy(), TARGET.tolist())
        monkeypatch.undo()
        targets = [torch.tensor([0.55, -0.15 + 0.04 * k, 0.38]) for k in range(8)]
        answers = [t.wait(10) for t in [s.submit_solve(target, 4, 1.0) for target in targets]]
        assert admitted[1] >= 1, admitted
        for target, answer in zip(targets, answers):
            assert answer.ok, answer.result.message if answer.result else answer.error
            assert all(oracle.valid(q, target.tolist()) for q in answer.result.solutions.double().numpy())
        pool.members[0]._process.kill()
        pool.members[0]._process.join(5)
        replies = [s.solve(TARGET, 1, 0.5) for _ in range(3)]
        assert all(r.ok for r in replies[1:]), [r.error for r in replies]
    finally:
        s.shutdown()
        world.close()


def test_tune_queue_is_bounded_and_cancelling_a_queued_job_frees_its_place(service):
    running = service.submit(TuneJob(TARGET, service.tuner_config(20.0), "action"))
    waiting = service.submit(TuneJob(TARGET, service.tuner_config(20.0), "action"))
    with pytest.raises(TuneQueueFullError, match="tune queue full"):
        service.submit(TuneJob(TARGET, service.tuner_config(1.0), "action"))
    # A ~/goal job supersedes goals only and is always taken.
    goal = service.submit_goal(TARGET)
    start = time.monotonic()
    service.cancel(waiting)
    assert waiting.wait(1) and time.monotonic() - start < 0.5, "a queued job is answered at once"
    assert waiting.result is None and waiting.cancelled
    replacement = service.submit(TuneJob(TARGET, service.tuner_config(1.0), "action"))
    for job in (running, goal, replacement):
        service.cancel(job)
    assert running.wait(5) and goal.wait(5) and replacement.wait(5)


def test_unreachable_targets_are_refused_before_tuning(service):
    with pytest.raises(UnreachableTargetError, match="unreachable"):
        service.submit(TuneJob(FAR, service.tuner_config(1.0), "action"))
    with pytest.raises(UnreachableTargetError, match="unreachable"):
        service.submit_goal(FAR)
    assert not service.scheduler.busy and service.tune_queue.idle


def test_tuning_pauses_while_requests_wait(service):
    """Requests for 256 distinct solutions each hold the solver for a while: the tuner makes no progress meanwhile."""
    service.reconfigure(replace(service.config, max_batch=1))  # one after another: the solver stays busy longer
    stamps: list[float] = []
    job = service.submit(TuneJob(TARGET, service.tuner_config(6.0), "action", on_progress=lambda p: stamps.append(time.monotonic())))
    deadline = time.monotonic() + 10
    while not stamps and time.monotonic() < deadline:
        time.sleep(0.01)
    assert stamps, "the job never started"
    start = time.monotonic()
    tickets: list = []
    # Always two waiting or being solved, for 0.6 s and at least ten (a fast machine answers ten in
    # less): the solver is never idle meanwhile.
    while len(tickets) < 10 or time.monotonic() - start < 0.6:
        while sum(not t.done() for t in tickets) < 2:
            tickets.append(service.submit_solve(TARGET + torch.tensor([0.0, 0.02 * (len(tickets) % 10), 0.0]), 256, 5.0))
        time.sleep(0.002)
    answers = [t.wait(10) for t in tickets]
    end = time.monotonic()
    service.cancel(job)
    assert job.wait(5)
    assert all(a.result is not None for a in answers) and end - start > 0.5
    during = [t for t in stamps if start + 0.2 < t < end - 0.05]
    assert not during, f"{len(during)} tuning iterations ran while a request was being solved"


def test_a_tune_under_load_that_never_pauses_still_ends_by_its_budget(service):
    """Tuning yields to requests, but a load with no idle moment must not hold its result back."""
    stop = threading.Event()

    def load() -> None:
        while not stop.is_set():
            tickets = [service.submit_solve(TARGET + torch.tensor([0.0, 0.01 * k, 0.0]), 256, 0.3) for k in range(3)]
            for ticket in tickets:
                ticket.wait(10)

    clients = [threading.Thread(target=load) for _ in range(2)]
    for client in clients:
        client.start()
    try:
        time.sleep(0.2)
        start = time.monotonic()
        job = service.submit(TuneJob(TARGET, service.tuner_config(1.0), "action"))
        assert job.wait(6), "the tune never ended"
        assert time.monotonic() - start < 4.0
        assert job.error == "" and job.result is not None and not job.result.reached_target
    finally:
        stop.set()
        for client in clients:
            client.join()


def test_finished_jobs_and_evicted_posteriors_free_the_tuned_model(service):
    """No reference cycle keeps a tuned model: with the collector off, eviction frees it."""
    gc.collect()
    gc.disable()
    try:
        progress = []
        job = service.submit(TuneJob(TARGET, service.tuner_config(0.3), "action", on_progress=progress.append))
        assert job.wait(30) and job.result.cached
        assert job.on_progress is None and job.on_done is None
        model = weakref.ref(service.posterior_for(TARGET).model)
        service.apply([AddObject(box("elsewhere", (0.1, 0.1, 0.1), (-0.6, 0.6, 0.1)))])  # drops the cache
        assert model() is None, gc.get_referrers(model()) if model() is not None else ""
    finally:
        gc.enable()


def test_reconfigure_applies_to_later_requests(service):
    service.reconfigure(ServiceConfig(max_solutions=4, tune_queue_size=0))
    with pytest.raises(InvalidInputError):
        service.solve(TARGET, n_solutions=5)
    running = service.submit(TuneJob(TARGET, service.tuner_config(20.0), "action"))  # starts at once: no wait
    with pytest.raises(TuneQueueFullError):
        service.submit(TuneJob(TARGET, service.tuner_config(1.0), "action"))
    service.cancel(running)
    assert running.wait(5)
    with pytest.raises(InvalidInputError):
        service.reconfigure(ServiceConfig(max_solutions=0))
    service.reconfigure(ServiceConfig(solve=SolveOptions(position_tolerance=1e-4)))
    answer = service.solve(TARGET, 4, 0.5)
    assert answer.ok and float(answer.result.errors.max()) <= 1e-4
    assert service.scene_models.tuner.refine_options.position_tolerance == 1e-4  # the scene tuner refines as the solver does


@pytest.mark.parametrize("setting, available, expected", [
    ("auto", {0, 1}, ((1,), (0,))),
    ("auto", {0, 1, 2, 3}, ((3,), (0, 1, 2))),
    ("auto", {2}, ((), ())),  # one CPU: nothing to give the solver alone
    ("none", {0, 1}, ((), ())),
    (" 2,3 ", {0, 1, 2, 3}, ((2, 3), (0, 1))),
])
def test_solver_cpus_split_the_cpus_between_solver_and_node(setting, available, expected):
    assert split_cpus(setting, available) == expected


@pytest.mark.parametrize("setting", ["every", "0,1", "5", "1.5", ""])
def test_solver_cpus_that_leave_the_node_nothing_or_do_not_exist_are_refused(setting):
    with pytest.raises(MaceError, match="solver_cpus"):
        split_cpus(setting, {0, 1})


class _Entrant:
    """A stand-in pool member for `_Race`: records the requests it is told to stop."""

    def __init__(self):
        self.cancelled: list[int] = []

    def cancel(self, rid: int) -> None:
        self.cancelled.append(rid)


def _result(ok: bool) -> SolveResult:
    return SolveResult(Status.SUCCESS if ok else Status.TIMED_OUT, "", torch.zeros(int(ok), 7), torch.zeros(int(ok)))


@pytest.mark.parametrize("first_ok", [True, False])
def test_a_hedged_request_is_answered_once_by_the_first_success_and_the_other_copy_is_stopped(first_ok):
    from mace_ros.service.solver_pool import _Race
    delivered = []
    race, a, b = _Race(delivered.append), _Entrant(), _Entrant()
    race.entered(0, a, 1)
    assert race.hedge()
    race.entered(1, b, 2)
    early, late = _result(first_ok), _result(True)
    race.entrant(0)(early)
    if first_ok:  # answered now; the copy still running is told to stop, and its answer is ignored
        assert delivered == [early] and b.cancelled == [2] and a.cancelled == []
    else:  # a miss waits for the other copy
        assert delivered == [] and b.cancelled == []
    race.entrant(1)(late)
    assert delivered == [early if first_ok else late] and a.cancelled == []


def test_an_unhedged_request_is_answered_by_its_one_copy_and_a_late_hedge_is_not_sent_or_is_stopped():
    from mace_ros.service.solver_pool import _Race
    delivered = []
    race, a = _Race(delivered.append), _Entrant()
    race.entered(0, a, 1)
    miss = _result(False)
    race.entrant(0)(miss)  # no hedge went out: its one answer, a miss, is the answer
    assert delivered == [miss] and not race.hedge()
    other, c, d = _Race(delivered.append), _Entrant(), _Entrant()
    other.entered(0, c, 3)
    assert other.hedge()
    other.entrant(0)(_result(True))  # won before the copy was named: the copy is stopped once it is
    other.entered(1, d, 4)
    assert len(delivered) == 2 and d.cancelled == [4] and c.cancelled == []


class _Member:
    """A stand-in solver process for the pool's hedging: records what it is sent, answers when told."""

    def __init__(self):
        self.sent: list[tuple[int, SolveRequest]] = []
        self.callbacks: dict[int, object] = {}
        self.cancelled: list[int] = []
        self.dead = ""
        self._ids = iter(range(1000))

    @property
    def active(self) -> int:
        return len(self.callbacks)

    def admit_many(self, requests):
        rids = []
        for request, on_done in requests:
            rid = next(self._ids)
            self.sent.append((rid, request))
            self.callbacks[rid] = on_done
            rids.append(rid)
        return rids

    def cancel(self, rid: int) -> None:
        self.cancelled.append(rid)

    def answer(self, rid: int, result: SolveResult) -> None:
        self.callbacks.pop(rid)(result)


def _pool_of(members):
    pool = SolverPool.__new__(SolverPool)  # its members stand-ins: no processes
    pool.members, pool._wake, pool._reported, pool._hedges = members, threading.Event(), set(), []
    return pool


def test_a_lone_slow_request_is_hedged_on_the_idle_member_and_answered_once():
    from mace_ros.service.solver_pool import HEDGE_AFTER_S
    first, second = _Member(), _Member()
    pool, delivered = _pool_of([first, second]), []
    request = SolveRequest(TARGET, time.monotonic() + 1.0)
    pool.admit_many([(request, delivered.append)])
    assert [r for _, r in first.sent] == [request] and not second.sent
    assert pool._send_hedges(time.monotonic()) is not None and not second.sent  # not due yet
    pool._send_hedges(time.monotonic() + HEDGE_AFTER_S)
    assert [r for _, r in second.sent] == [request]
    won = _result(True)
    second.answer(0, won)
    assert delivered == [won] and first.cancelled == [0]
    first.answer(0, _result(False))  # the cancelled copy's answer: ignored
    assert delivered == [won]


def test_no_hedge_for_a_batch_goal_a_busy_pool_or_a_short_deadline():
    from mace_ros.service.solver_pool import HEDGE_AFTER_S, HEDGE_MIN_LEFT_S
    first, second = _Member(), _Member()
    pool, delivered = _pool_of([first, second]), []
    now = time.monotonic()
    batch_goal = SolveRequest(TARGET, now + 1.0, rows=8)
    short = SolveRequest(TARGET, now + HEDGE_AFTER_S + HEDGE_MIN_LEFT_S / 2)
    pool.admit_many([(batch_goal, delivered.append), (short, delivered.append)])
    assert pool._hedges == []
    lone = SolveRequest(TARGET, now + 1.0)
    pool.admit_many([(lone, delivered.append)])  # hedged, but the pool is busy when it is due
    pool._send_hedges(now + 1.0)
    assert len(first.sent) + len(second.sent) == 3 and pool._hedges == []


def test_the_scene_tuner_refines_with_the_padding_in_force(service):
    """Padding widens the spheres' margin in refinement: the solver's and the scene tuner's alike."""
    base = service.config.solve.refine.clearance
    try:
        service.set_padding(0.02)
        assert service.scene_models.tuner.refine_options.clearance == pytest.approx(base + 0.02)
    finally:
        service.set_padding(0.0)
    assert service.scene_models.tuner.refine_options.clearance == pytest.approx(base)
