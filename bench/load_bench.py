"""`mace-ros bench load`: many clients, scene churn, a tune and bad requests against a real ik_server.

The node runs as a subprocess (as installed) and everything reaches it through real rclpy clients:
K client threads call `compute_ik` and `~/sample_ik` (4 solutions) with short timeouts on a scene's
certified goals, each at most once per timeout (a planner's pace: an early TIMED_OUT is not retried
at once), a driver (a process of its own, as an obstacle streamer is) flips a churn obstacle between
two places at a fixed rate (alternately through `~/apply_collision_objects` and the `collision_object`
topic), a thread keeps a `~/tune`
running, and every tenth request is malformed. Every SUCCESS answer is judged by the independent
oracle (Pinocchio + Coal) in the scene version the answer names. Phases: one client alone (the
baseline success), the load, and closed-loop clients (each sends again as soon as it has an answer)
in free space, for throughput.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import re
import statistics
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bench import write_report
from bench.oracle import Oracle
from bench.scenes import load_scene
from bench.server import POSITION_ONLY, ServerProcess
from mace_ros.ros.client import IKClient, box_object, scene_objects
from mace_ros.world.shapes import Obstacle, Pose, Primitive
from moveit_msgs.msg import MoveItErrorCodes

LATE_S = 0.02  # an answer later than its timeout + this counts as a timeout (the bound clients are promised)
NO_REPLY_S = 2.0  # the client gives up after this
CHURN_SIZE = (0.1, 0.1, 0.1)
CHURN_PLACES = ((-0.5, 0.5, 0.15), (-0.5, -0.5, 0.15))  # behind the robot: the goals stay certified
SUCCESS = MoveItErrorCodes.SUCCESS
SCENE_IN_MESSAGE = re.compile(r"verified in scene (\d+)")


@dataclass(frozen=True)
class LoadSettings:
    scene: str = "wall"
    clients: int = 8
    duration_s: float = 60.0
    timeout_s: float = 0.1
    churn_hz: float = 10.0
    sample_n: int = 4  # solutions per sample_ik; 0: compute_ik only
    tune_budget_s: float = 3.0
    bad_every: int = 10  # every n-th request of a client is malformed
    node_args: tuple[str, ...] = ()  # extra `-p name:=value` for the node (always position_only_ik: these goals are positions)
    paced: bool = True  # each client sends at most one request per timeout; False: closed loop


@dataclass
class Call:
    kind: str  # compute_ik | sample_ik | bad
    latency_s: float
    code: int  # 0: no reply within NO_REPLY_S
    timeout_s: float
    valid: bool | None = None  # oracle verdict on a SUCCESS answer (None: nothing to judge)
    expected: int = SUCCESS  # the code a bad request must get
    answer: tuple | None = None  # (scene version, solutions, target) of a SUCCESS, judged after the phase


@dataclass
class SceneLog:
    """Which churn place each scene version holds, and how long edits took."""

    place_of: dict[int, int] = field(default_factory=dict)
    apply_s: list[float] = field(default_factory=list)
    topic_s: list[float] = field(default_factory=list)
    lost_topic: int = 0
    edits: int = 0
    elapsed_s: float = 0.0


def _percentile(values: Sequence[float], q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else math.nan


def _rss_mb(pid: int) -> float:
    """Resident memory of the node and its child processes (the solver process), MB."""
    total = 0.0
    try:
        with open(f"/proc/{pid}/status") as status:
            total += next(int(line.split()[1]) for line in status if line.startswith("VmRSS:")) / 1024
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except (OSError, StopIteration):
        return math.nan
    return total + sum(_rss_mb(int(child)) for child in children)


class Judge:
    """Oracle verdicts per scene version (the scene's own obstacles plus the churn box at its place)."""

    def __init__(self, base: Sequence[Obstacle], log: SceneLog):
        self.log = log
        churn = [Obstacle("churn", Pose(p), (Primitive("box", CHURN_SIZE),)) for p in CHURN_PLACES]
        self.oracles = {k: Oracle([*base, churn[k]]) for k in range(len(CHURN_PLACES))}
        self.oracles[-1] = Oracle(base)  # before the first churn edit
        self._lock = threading.Lock()  # one oracle is not thread-safe (shared data buffers)

    def valid(self, version: int, solutions: Sequence[Sequence[float]], target: Sequence[float]) -> bool:
        place = self.log.place_of.get(version)
        if place is None:
            return False  # an answer naming a version the driver never made is a false claim
        with self._lock:
            return all(self.oracles[place].valid(np.array(q, dtype=float), target) for q in solutions)


def _bad_request(client: IKClient, i: int, target: Sequence[float], timeout: float):
    """A malformed request and the code it must get."""
    kind = i % 4
    if kind == 0:
        return client.compute_ik((math.nan, target[1], target[2]), timeout=timeout), MoveItErrorCodes.INVALID_GOAL_CONSTRAINTS
    if kind == 1:
        return client.compute_ik(target, timeout=timeout, frame_id="map"), MoveItErrorCodes.FRAME_TRANSFORM_FAILURE
    if kind == 2:
        return client.compute_ik(target, timeout=timeout, group_name="left_arm"), MoveItErrorCodes.INVALID_GROUP_NAME
    return client.sample_ik(target, num_solutions=0, timeout=timeout), MoveItErrorCodes.FAILURE


def _one_call(client: IKClient, judge: Judge | None, i: int, target: Sequence[float], s: LoadSettings, bad: bool) -> Call:
    start = time.perf_counter()
    try:
        if bad:
            response, expected = _bad_request(client, i, target, s.timeout_s)
            kind = "bad"
        elif i % 2 and s.sample_n:
            response, expected, kind = client.sample_ik(target, num_solutions=s.sample_n, timeout=s.timeout_s), SUCCESS, "sample_ik"
        else:
            response, expected, kind = client.compute_ik(target, timeout=s.timeout_s), SUCCESS, "compute_ik"
    except TimeoutError:
        return Call("bad" if bad else ("sample_ik" if i % 2 and s.sample_n else "compute_ik"), time.perf_counter() - start, 0, s.timeout_s)
    call = Call(kind, time.perf_counter() - start, response.error_code.val, s.timeout_s, expected=expected)
    if call.code == SUCCESS and kind != "bad" and judge is not None:
        if kind == "sample_ik":
            version, solutions = response.scene_version, [js.position for js in response.solutions]
        else:
            found = SCENE_IN_MESSAGE.search(response.error_code.message)
            version = int(found.group(1)) if found else -2
            solutions = [response.solution.joint_state.position]
        # Judged once the phase is over: the driver may learn a version's scene after the node served it.
        call.answer = (version, [list(q) for q in solutions], target)
    return call


def _client_loop(client: IKClient, judge: Judge | None, targets: np.ndarray, s: LoadSettings, k: int,
                 stop: threading.Event, out: list[Call], lock: threading.Lock) -> None:
    i = 0
    while not stop.is_set():
        target = targets[(k * 7 + i) % len(targets)].tolist()
        call = _one_call(client, judge, i, target, s, bad=s.bad_every > 0 and i % s.bad_every == s.bad_every - 1)
        with lock:
            out.append(call)
        i += 1
        if s.paced:  # a planner asking at its own rate: the next request once this one's timeout is over
            stop.wait(max(0.0, s.timeout_s - call.latency_s))


class MarkerWatch:
    """Where the server's `~/markers` (published on each scene change) last showed the churn box."""

    def __init__(self, client: IKClient):
        self._cv = threading.Condition()
        self._place: int | None = None
        client.watch_markers(self._on_markers)

    def _on_markers(self, msg) -> None:
        for marker in msg.markers:
            if marker.ns == "churn":
                p = marker.pose.position
                place = min(range(len(CHURN_PLACES)), key=lambda k: math.dist((p.x, p.y, p.z), CHURN_PLACES[k]))
                with self._cv:
                    self._place = place
                    self._cv.notify_all()

    def forget(self) -> None:
        """From now on only markers that arrive count (call before an edit, then `wait_for` its place)."""
        with self._cv:
            self._place = None

    def wait_for(self, place: int, timeout: float) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: self._place == place, timeout)


def _churn(client: IKClient, log: SceneLog, hz: float, stop) -> None:
    """Flip the churn box between its two places at `hz` until `stop` (a threading or multiprocessing
    Event) is set: even edits by the service, odd ones by the topic.

    A topic edit is in effect once the server's markers show the box at its new place (the server
    publishes them after the edit is applied; watching costs the server nothing, where polling its
    version would be a service call every few ms). Its version is the one after the last apply's,
    which the next apply confirms (the driver is the only editor)."""
    watch = MarkerWatch(client)
    period, start, n = 1.0 / hz, time.perf_counter(), 0
    topic_version: int | None = None  # the version a topic edit made, until the next apply confirms it
    while not stop.is_set():
        place = n % 2
        msg = box_object("churn", CHURN_SIZE, CHURN_PLACES[place])
        if n % 2 == 0:
            t = time.perf_counter()
            response = client.apply([msg])
            log.apply_s.append(time.perf_counter() - t)
            log.place_of[response.scene_version] = place
            if topic_version is not None and response.scene_version != topic_version + 1:
                log.place_of.pop(topic_version, None)  # another edit came between: that version is unknown
                log.lost_topic += 1
            version = response.scene_version
        else:
            watch.forget()
            t = time.perf_counter()
            client.collision_pub.publish(msg)
            topic_version = None
            if watch.wait_for(place, 1.0):
                log.topic_s.append(time.perf_counter() - t)
                topic_version = version + 1
                log.place_of[topic_version] = place
            else:
                log.lost_topic += 1
        n += 1
        log.edits = n
        next_at = start + n * period
        stop.wait(max(0.0, next_at - time.perf_counter()))
    log.elapsed_s = time.perf_counter() - start


def _driver_main(hz: float, go, halt, out) -> None:
    """The scene driver's process: connect, wait for `go`, churn until `halt`, send the log back."""
    client = IKClient(timeout=60)
    out.put("ready")
    go.wait()
    log = SceneLog()
    _churn(client, log, hz, halt)
    out.put(log)
    client.close()


class SceneDriver:
    """The churn driver in a process of its own, as an obstacle-streaming system would be: its edits
    and their timings do not queue behind the load clients' interpreter lock in the bench's process."""

    def __init__(self, hz: float):
        context = multiprocessing.get_context("spawn")
        self._go, self._halt, self._out = context.Event(), context.Event(), context.Queue()
        self._process = context.Process(target=_driver_main, args=(hz, self._go, self._halt, self._out), daemon=True)
        self._process.start()
        if self._out.get(timeout=120) != "ready":
            raise RuntimeError("the scene driver did not start")

    def run(self, log: SceneLog, stop: threading.Event) -> None:
        """Churn from now until `stop`; then `log` holds what the driver did."""
        self._go.set()
        stop.wait()
        self._halt.set()
        done: SceneLog = self._out.get(timeout=60)
        self._process.join(timeout=30)
        place_of = {**log.place_of, **done.place_of}
        vars(log).update(vars(done))
        log.place_of = place_of


def _progress_line(progress: dict[str, list]) -> str:
    """How far the tunes got: iterations and the success rate each ended with."""
    iterations, rates = progress["iterations"], progress["success_rate"]
    if not iterations:
        return "no tune result"
    return (f"iterations per tune median {statistics.median(iterations):g} (min {min(iterations)}, max {max(iterations)}), "
            f"final success rate median {statistics.median(rates):.2f}")


def _goals_back_to_back(send: Callable[[], tuple[bool, str, object]], stop: threading.Event, outcomes: list[str],
                        on_accepted: Callable[[object], None] | None = None) -> None:
    """Action goals back to back, `send()` one and wait for its (accepted, status, result): each one's
    status:code in `outcomes`, and each accepted one's result to `on_accepted`."""
    while not stop.is_set():
        try:
            accepted, status, result = send()
        except TimeoutError:
            outcomes.append("no result")
            continue
        outcomes.append(f"{status}:{result.error_code.val}" if accepted else "rejected")
        if accepted and on_accepted is not None:
            on_accepted(result)


def _tune_loop(client: IKClient, target: Sequence[float], budget: float, stop: threading.Event, outcomes: list[str],
               progress: list[tuple[int, float]] | None = None) -> None:
    """Tune goals back to back: each one's status:code in `outcomes`, and (iterations, success rate)
    of each accepted one in `progress` (does tuning still advance under the load?)."""
    record = None if progress is None else (lambda result: progress.append((result.iterations, result.success_rate)))
    _goals_back_to_back(lambda: client.tune(target, time_budget=budget, timeout=budget + 30), stop, outcomes, record)


def _tune_scene_loop(client: IKClient, region, budget: float, stop: threading.Event, outcomes: list[str]) -> None:
    """`~/tune_scene` goals over the scene's region back to back: each one's status:code in `outcomes`."""
    _goals_back_to_back(lambda: client.tune_scene(*region, time_budget=budget, timeout=budget + 30), stop, outcomes)


def _phase(clients: Sequence[IKClient], judge: Judge | None, targets: np.ndarray, s: LoadSettings, seconds: float,
           background: Sequence[Callable[[threading.Event], None]] = ()) -> tuple[list[Call], float]:
    stop, lock, calls = threading.Event(), threading.Lock(), []
    threads = [threading.Thread(target=_client_loop, args=(clients[k % len(clients)], judge, targets, s, k, stop, calls, lock))
               for k in range(s.clients)]
    threads += [threading.Thread(target=fn, args=(stop,)) for fn in background]
    start = time.perf_counter()
    for t in threads:
        t.start()
    stop.wait(seconds)
    stop.set()
    for t in threads:
        t.join(timeout=s.tune_budget_s + 40)
    elapsed = time.perf_counter() - start
    for call in calls:
        if call.answer is not None and judge is not None:
            call.valid = judge.valid(*call.answer)
    return calls, elapsed


def _summary(calls: Sequence[Call], elapsed: float) -> dict:
    good = [c for c in calls if c.kind != "bad"]
    bad = [c for c in calls if c.kind == "bad"]
    answered = [c for c in good if c.code != 0]
    latencies = [c.latency_s for c in answered]
    judged = [c for c in good if c.valid is not None]
    return {
        "requests": len(good),
        "bad_requests": len(bad),
        "bad_refused_right": sum(c.code == c.expected for c in bad),
        "success": sum(c.code == SUCCESS for c in good) / max(1, len(good)),
        "success_by_kind": {kind: sum(c.code == SUCCESS for c in good if c.kind == kind) / max(1, sum(c.kind == kind for c in good))
                            for kind in ("compute_ik", "sample_ik")},
        "timed_out_code": sum(c.code == MoveItErrorCodes.TIMED_OUT for c in good) / max(1, len(good)),
        "late_or_lost": sum(c.code == 0 or c.latency_s > c.timeout_s + LATE_S for c in calls) / max(1, len(calls)),
        "no_reply": sum(c.code == 0 for c in calls),
        "p50_ms": _percentile(latencies, 50) * 1e3,
        "p99_ms": _percentile(latencies, 99) * 1e3,
        "max_ms": max(latencies, default=math.nan) * 1e3,
        "throughput_per_s": len(answered) / elapsed,
        "success_per_s": sum(c.code == SUCCESS for c in good) / elapsed,
        "judged": len(judged),
        "false_claims": sum(not c.valid for c in judged),
        "elapsed_s": elapsed,
    }


def run(report_dir: str | os.PathLike = "bench/reports", settings: LoadSettings = LoadSettings()) -> dict:
    s = settings
    scene, free = load_scene(s.scene), load_scene("free")
    targets, free_targets = scene.targets.numpy(), free.targets.numpy()
    side = min(15.0, max(3.0, s.duration_s / 4))
    server = ServerProcess([*POSITION_ONLY, *s.node_args])
    results: dict = {"settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(s).items()}}
    try:
        requests = IKClient(timeout=120)
        extra = [IKClient(timeout=30) for _ in range(1 if s.clients > 4 else 0)]
        tuner = IKClient(timeout=30)
        driver = SceneDriver(s.churn_hz)
        pool = [requests, *extra]
        log = SceneLog()
        requests.clear()
        log.place_of[requests.apply(scene_objects(scene.obstacles)).scene_version] = -1
        judge = Judge(scene.obstacles, log)
        rss = {"start_mb": _rss_mb(server.process.pid)}

        alone = LoadSettings(**{**vars(s), "clients": 1, "bad_every": 0})
        calls, elapsed = _phase([requests], judge, targets, alone, side)
        results["one client"] = _summary(calls, elapsed)

        tunes: list[str] = []
        progress: list[tuple[int, float]] = []
        peak = [rss["start_mb"]]

        def watch(stop: threading.Event) -> None:
            while not stop.wait(1.0):
                peak.append(_rss_mb(server.process.pid))

        background = [lambda stop: driver.run(log, stop),
                      lambda stop: _tune_loop(tuner, targets[0].tolist(), s.tune_budget_s, stop, tunes, progress), watch]
        calls, elapsed = _phase(pool, judge, targets, s, s.duration_s, background)
        results["load"] = _summary(calls, elapsed)
        rss.update(end_mb=_rss_mb(server.process.pid), peak_mb=max(peak))
        results["scene"] = {
            "edits": log.edits, "achieved_hz": log.edits / max(log.elapsed_s, 1e-9),
            "apply_p50_ms": _percentile(log.apply_s, 50) * 1e3, "apply_p99_ms": _percentile(log.apply_s, 99) * 1e3,
            "topic_effect_p50_ms": _percentile(log.topic_s, 50) * 1e3, "topic_effect_p99_ms": _percentile(log.topic_s, 99) * 1e3,
            "topic_edits_not_seen": log.lost_topic,
        }
        results["tunes"] = {outcome: tunes.count(outcome) for outcome in sorted(set(tunes))}
        results["tune_progress"] = {"iterations": [i for i, _ in progress], "success_rate": [r for _, r in progress]}
        results["rss"] = rss

        # The same load on the scene standing still while `~/tune_scene` runs back to back over its region
        # (and the background job with it): requests during scene tuning.
        requests.clear()
        log.place_of[requests.apply(scene_objects(scene.obstacles)).scene_version] = -1
        scene_tunes: list[str] = []
        calls, elapsed = _phase(pool, judge, targets, s, 2 * side,
                                [lambda stop: _tune_scene_loop(tuner, scene.regions[0], 2 * s.tune_budget_s, stop, scene_tunes)])
        results["load, scene tuning"] = _summary(calls, elapsed)
        results["scene_tunes"] = {outcome: scene_tunes.count(outcome) for outcome in sorted(set(scene_tunes))}

        requests.clear()
        free_log = SceneLog(place_of={requests.scene_version(): -1})
        calls, elapsed = _phase(pool, Judge(free.obstacles, free_log), free_targets,
                                LoadSettings(**{**vars(s), "bad_every": 0, "sample_n": 0, "paced": False}), side)
        results["free space, closed loop"] = _summary(calls, elapsed)
        for client in [*pool, tuner]:
            client.close()
    finally:
        node_log = server.stop()
    results["node_alive_to_the_end"] = "Traceback" not in node_log
    text = _table(results, s)
    print(text)
    write_report(report_dir, "load", results,
                 f"# Load benchmark\n\n`mace-ros bench load --duration {s.duration_s:g}`: `ik_server` as a subprocess, "
                 f"{s.clients} client threads over loopback Fast DDS, scene `{s.scene}` (certified goals), {os.cpu_count()} cores "
                 f"shared with the clients; the scene driver is a process of its own, the node runs with its defaults "
                 f"(`solver_cpus: auto`: on 2 cores the solver process has one to itself and the node's threads the other; "
                 f"the bench's processes are not pinned).\n\n{text}\n")
    return results


def _table(r: dict, s: LoadSettings) -> str:
    lines = [
        f"| phase | requests | SUCCESS | late or no reply (> timeout + {LATE_S * 1e3:.0f} ms) | TIMED_OUT | p50 ms | p99 ms | "
        "answers/s | oracle: judged / false claims |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name in ("one client", "load", "load, scene tuning", "free space, closed loop"):
        if name not in r:  # reports from before the scene-tuning phase
            continue
        x = r[name]
        lines.append(f"| {name} | {x['requests']} | {x['success']:.1%} | {x['late_or_lost']:.1%} | {x['timed_out_code']:.1%} | "
                     f"{x['p50_ms']:.0f} | {x['p99_ms']:.0f} | {x['throughput_per_s']:.0f} | {x['judged']} / {x['false_claims']} |")
    load, one, scene, rss = r["load"], r["one client"], r["scene"], r["rss"]
    ratio = load["success"] / one["success"] if one["success"] else math.nan
    lines += [
        "",
        f"Load: {s.clients} clients, compute_ik and sample_ik({s.sample_n}) alternating, timeout {s.timeout_s * 1e3:.0f} ms; "
        f"success {ratio:.0%} of one client's; bad requests {load['bad_requests']}, refused with the right code "
        f"{load['bad_refused_right']}.",
        f"Scene churn: asked {s.churn_hz:g} Hz, achieved {scene['achieved_hz']:.1f} Hz ({scene['edits']} edits); "
        f"apply p50 / p99 {scene['apply_p50_ms']:.1f} / {scene['apply_p99_ms']:.1f} ms; topic edit in effect after "
        f"p50 / p99 {scene['topic_effect_p50_ms']:.1f} / {scene['topic_effect_p99_ms']:.1f} ms "
        f"({scene['topic_edits_not_seen']} not seen within 1 s).",
        f"Tune goals back to back ({s.tune_budget_s:g} s budget), status:code counts: {r['tunes']}; "
        f"{_progress_line(r['tune_progress'])}.",
        *([f"Load, scene tuning: the same load on the scene standing still while `~/tune_scene` goals "
           f"({2 * s.tune_budget_s:g} s) run back to back over its region, status:code counts: {r['scene_tunes']}; "
           f"success {r['load, scene tuning']['success'] / one['success']:.0%} of one client's."] if "scene_tunes" in r else []),
        f"Node RSS: {rss['start_mb']:.0f} MB before the load, {rss['end_mb']:.0f} MB after, peak {rss['peak_mb']:.0f} MB.",
    ]
    return "\n".join(lines)



def soak(report_dir: str | os.PathLike = "bench/reports", minutes: float = 10.0, settings: LoadSettings = LoadSettings()) -> dict:
    """RSS of the node over `minutes` of 10 Hz scene churn, back-to-back tunes and a paced client:
    a leak shows as growth after the first minute (allocator warm-up and caches fill in that one)."""
    s = settings
    scene = load_scene(s.scene)
    targets = scene.targets.numpy()
    server = ServerProcess([*POSITION_ONLY, *s.node_args])
    samples: list[tuple[float, float]] = []
    try:
        requests, tuner = IKClient(timeout=120), IKClient(timeout=30)
        driver = SceneDriver(s.churn_hz)
        log = SceneLog()
        requests.clear()
        log.place_of[requests.apply(scene_objects(scene.obstacles)).scene_version] = -1
        tunes: list[str] = []
        start = time.perf_counter()

        def watch(stop: threading.Event) -> None:
            while True:
                samples.append((time.perf_counter() - start, _rss_mb(server.process.pid)))
                if stop.wait(10.0):
                    return

        background = [lambda stop: driver.run(log, stop),
                      lambda stop: _tune_loop(tuner, targets[0].tolist(), s.tune_budget_s, stop, tunes), watch]
        calls, elapsed = _phase([requests], None, targets, LoadSettings(**{**vars(s), "clients": 1, "bad_every": 10}),
                                minutes * 60, background)
        samples.append((time.perf_counter() - start, _rss_mb(server.process.pid)))
        for client in (requests, tuner):
            client.close()
    finally:
        node_log = server.stop()
    warm = next(mb for t, mb in samples if t >= 60.0) if any(t >= 60.0 for t, _ in samples) else samples[0][1]
    result = {
        "minutes": minutes, "edits": log.edits, "tunes": {o: tunes.count(o) for o in sorted(set(tunes))},
        "requests": len(calls), "rss_mb": samples, "rss_start_mb": samples[0][1], "rss_after_1_min_mb": warm,
        "rss_end_mb": samples[-1][1], "growth_after_1_min_mb": samples[-1][1] - warm,
        "node_alive_to_the_end": "Traceback" not in node_log,
    }
    text = (f"| minutes | scene edits | tunes (status:code) | RSS start / after 1 min / end MB | growth after 1 min |\n"
            f"|---|---|---|---|---|\n| {minutes:g} | {log.edits} | {result['tunes']} | {samples[0][1]:.0f} / {warm:.0f} / "
            f"{samples[-1][1]:.0f} | {result['growth_after_1_min_mb']:+.1f} MB |")
    print(text)
    write_report(report_dir, "soak", result,
                 f"# Soak: node memory under churn and tuning\n\n`mace-ros bench soak --minutes {minutes:g}`: `ik_server` as a "
                 f"subprocess; {s.churn_hz:g} Hz scene churn (service and topic alternating), {s.tune_budget_s:g} s tunes back "
                 f"to back, one paced client with bad requests mixed in; RSS sampled every 10 s.\n\n{text}\n")
    return result
