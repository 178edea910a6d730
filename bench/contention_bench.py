"""`mace-ros bench contention`: the node's answers when it does not have the CPUs to itself.

A robot's computer runs perception, planning and control beside the IK server, so contention is the
normal case. `ik_server` runs as a subprocess and every call is an rclpy round trip on a
scene's certified goals, under four conditions: quiet; one and two CPU-bound processes beside the node
(started once the node is up, killed when the condition ends); and the node pinned to one core
(`taskset -c 0`, so its `solver_cpus` sees one CPU). Then 1, 2, 4, 8 closed-loop clients (service clients
on one lean node) call compute_ik on a static cluttered scene for goodput. Every returned solution is judged by
the independent oracle (zero padding): an invalid one is a false claim.
"""

from __future__ import annotations

import contextlib
import math
import os
import platform
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from bench import write_report
import rclpy
from bench.load_bench import LATE_S, SCENE_IN_MESSAGE, _percentile
from bench.oracle import Oracle, arm_config
from bench.scenes import SCENE_NAMES, Scene, load_scene
from bench.server import POSITION_ONLY, running_server
from mace_ros.ros.client import IKClient, compute_ik_request, scene_objects
from mace_ros.ros.response_loop import ResponseLoop
from moveit_msgs.msg import MoveItErrorCodes
from moveit_msgs.srv import GetPositionIK
from rclpy.context import Context

SUCCESS = MoveItErrorCodes.SUCCESS
CODE_NAMES = {v: k for k, v in vars(MoveItErrorCodes).items() if k.isupper() and isinstance(v, int)}
NO_REPLY = "no reply"  # the histogram's name for a call the client gave up on
PIN = ("taskset", "-c", "0")
# One core's worth of pure Python; it says so once it runs, so a condition holds from its first call.
HOG = (sys.executable, "-c", "print(flush=True)\nwhile True: pass")
KINDS = ("compute_ik", "sample_ik")
QUANTILES = (50, 90, 99)


@dataclass(frozen=True)
class Condition:
    hogs: int = 0  # CPU-bound processes beside the node
    pinned: bool = False  # the node under `taskset -c 0`
    min_vs_quiet: float | None = None  # the target: compute_ik success relative to quiet, in every scene


CONDITIONS = {
    "quiet": Condition(),
    "1 hog": Condition(hogs=1, min_vs_quiet=0.95),
    "2 hogs": Condition(hogs=2, min_vs_quiet=0.80),
    "pinned": Condition(pinned=True, min_vs_quiet=0.90),
}


@dataclass(frozen=True)
class ContentionSettings:
    goals: int | None = 30  # per scene and condition, the first ones (None: every certified goal)
    # Each goal asked this many times per condition, in rounds over the goals. The ratio to quiet
    # compares the same goals, so what moves it is the solver's own randomness: in the hardest scene
    # (slot, ~88 % success) one pass over 30 goals moves by two or three goals between identical runs,
    # and three passes still moved its ratio by about ±0.05 (0.93 and 1.08 in two runs of one code),
    # as much as the 0.95 bar's margin; six halve the variance.
    rounds: int = 6
    scenes: tuple[str, ...] = SCENE_NAMES
    conditions: tuple[str, ...] = tuple(CONDITIONS)
    timeout_s: float = 0.1
    sample_n: int = 4
    loop_scene: str = "wall"  # static and cluttered: the closed loop's scene, and where a fresh node warms up
    client_counts: tuple[int, ...] = (1, 2, 4, 8)
    duration_s: float = 15.0  # per client count
    warmup_goals: int = 5
    # Issue 15: goodput of this many clients >= ratio x that of that many.
    goodput_bar: tuple[int, int, float] = (8, 1, 2.0)
    # Issue 15: sample_ik(256, 0.04 s) in free space, SUCCESS in every call and none late, per condition.
    many: tuple[int, float] = (256, 0.04)
    many_scene: str = "free"


@dataclass(frozen=True)
class Call:
    """One request as its client saw it (code None: no reply within the client's wait)."""

    kind: str
    code: int | None
    round_trip_s: float
    answers: int  # solutions returned
    valid: int  # of them, the oracle accepts
    message: str = ""

    def success(self, timeout_s: float) -> bool:
        """A valid answer within the timeout ("success within 0.1 s")."""
        return self.valid > 0 and self.round_trip_s <= timeout_s

    def late(self, timeout_s: float) -> bool:
        return self.code is None or self.round_trip_s > timeout_s + LATE_S


@contextlib.contextmanager
def cpu_hogs(n: int) -> Iterator[list[subprocess.Popen]]:
    """`n` CPU-bound processes, running while the block runs and killed when it ends."""
    procs: list[subprocess.Popen] = []
    try:
        for _ in range(n):
            procs.append(subprocess.Popen(HOG, stdout=subprocess.PIPE, text=True))
        for proc in procs:
            proc.stdout.readline()
        yield procs
    finally:
        for proc in procs:
            proc.kill()
        for proc in procs:
            proc.wait()
            proc.stdout.close()


def _judged(kind: str, request: Callable, oracle: Oracle, goal: np.ndarray) -> Call:
    """Send one request and judge every solution it returns."""
    start = time.perf_counter()
    try:
        response = request()
    except TimeoutError:
        return Call(kind, None, time.perf_counter() - start, 0, 0)
    round_trip = time.perf_counter() - start
    code = response.error_code.val
    if code != SUCCESS:
        configs = []
    elif kind == "compute_ik":
        configs = [arm_config(response.solution.joint_state)]
    else:
        configs = [arm_config(js) for js in response.solutions]
    valid = sum(oracle.valid_one(q, goal) for q in configs)
    return Call(kind, code, round_trip, len(configs), valid, response.error_code.message)


def _install(client: IKClient, scene: Scene) -> int:
    """Make `scene`'s obstacles the node's whole world; returns the scene version."""
    client.clear()
    applied = client.apply(scene_objects(scene.obstacles))
    if not applied.success:
        raise RuntimeError(f"the node refused scene {scene.name}: {applied.message}")
    return applied.scene_version


def _warm_up(client: IKClient, scene: Scene, s: ContentionSettings) -> None:
    """A fresh node's first requests pay one-off costs (first allocations, kernels, cost estimates);
    unrecorded here, they would count against whichever condition came first."""
    _install(client, scene)
    for goal in scene.targets.tolist()[: s.warmup_goals]:
        client.compute_ik(goal, timeout=s.timeout_s)
        client.sample_ik(goal, num_solutions=s.sample_n, timeout=s.timeout_s)


def summarise(calls: Sequence[Call], timeout_s: float) -> dict:
    """Shares, percentiles (ms), codes and false claims of a set of calls."""
    n = max(len(calls), 1)
    codes = Counter(NO_REPLY if c.code is None else CODE_NAMES.get(c.code, str(c.code)) for c in calls)
    messages: dict[str, str] = {}
    for c in calls:
        if c.code not in (None, SUCCESS) and c.message:
            messages.setdefault(CODE_NAMES.get(c.code, str(c.code)), c.message[:200])
    ttf = [c.round_trip_s for c in calls if c.valid]
    replied = [c.round_trip_s for c in calls if c.code is not None]
    return {
        "calls": len(calls),
        "success": sum(c.success(timeout_s) for c in calls) / n,
        "ttf_ms": {f"p{q}": _percentile(ttf, q) * 1e3 for q in QUANTILES},
        "round_trip_ms": {f"p{q}": _percentile(replied, q) * 1e3 for q in QUANTILES},
        "late": sum(c.late(timeout_s) for c in calls) / n,
        "codes": dict(codes.most_common()),
        "answers": sum(c.answers for c in calls),
        "false_claims": sum(c.answers - c.valid for c in calls),
        "messages": messages,
    }


def bench_condition(name: str, client: IKClient, scenes: dict[str, Scene], oracles: dict[str, Oracle],
                    s: ContentionSettings) -> dict:
    """compute_ik and sample_ik on every scene's goals under one condition."""
    calls: dict[str, dict[str, list[Call]]] = {}
    started = time.perf_counter()
    with cpu_hogs(CONDITIONS[name].hogs):
        for scene_name in s.scenes:
            scene, oracle = scenes[scene_name], oracles[scene_name]
            _install(client, scene)
            calls[scene_name] = {kind: [] for kind in KINDS}
            for goal in [g for _ in range(s.rounds) for g in scene.targets.double().numpy()[: s.goals]]:
                target = goal.tolist()
                calls[scene_name]["compute_ik"].append(
                    _judged("compute_ik", lambda: client.compute_ik(target, timeout=s.timeout_s), oracle, goal))
                calls[scene_name]["sample_ik"].append(_judged(
                    "sample_ik", lambda: client.sample_ik(target, num_solutions=s.sample_n, timeout=s.timeout_s), oracle, goal))
            print(f"  {name}, {scene_name}: " + ", ".join(
                f"{kind} {summarise(calls[scene_name][kind], s.timeout_s)['success']:.0%}" for kind in KINDS), flush=True)
        many = many_answers(client, scenes[s.many_scene], oracles[s.many_scene], s)
        load = os.getloadavg()[0]
    return {
        "elapsed_s": time.perf_counter() - started,
        "load_average_1min": load,
        "scenes": {scene: {kind: summarise(c, s.timeout_s) for kind, c in by_kind.items()} for scene, by_kind in calls.items()},
        "all": {kind: summarise([c for by_kind in calls.values() for c in by_kind[kind]], s.timeout_s) for kind in KINDS},
        "many_answers": many,
    }


def many_answers(client: IKClient, scene: Scene, oracle: Oracle, s: ContentionSettings) -> dict:
    """sample_ik(n, timeout) for every goal of `scene` once: far more answers than fit the time, so the
    call must come back by its deadline with what it found."""
    n, timeout_s = s.many
    _install(client, scene)
    calls = [_judged("sample_ik", lambda: client.sample_ik(goal.tolist(), num_solutions=n, timeout=timeout_s), oracle, goal)
             for goal in scene.targets.double().numpy()[: s.goals]]
    row = summarise(calls, timeout_s)
    row["answers_median"] = float(np.median([c.valid for c in calls])) if calls else math.nan
    # The target's reading: a SUCCESS holding a valid answer, replied by timeout + LATE_S (the bench's
    # "success" asks for the reply within the timeout itself).
    row["answered"] = sum(c.code == SUCCESS and c.valid > 0 and not c.late(timeout_s) for c in calls) / max(len(calls), 1)
    return row


class ClosedLoopClients:
    """`count` compute_ik clients (each its own ROS service client) on one node, whose responses one
    thread takes (`ResponseLoop`, as `IKClient`'s): each sends again from its reply's callback. A load
    generator that costs a fraction of a millisecond per call, so the CPU goes to the node under test:
    eight `IKClient`s, each with a context, ~15 entities and an executor of its own, took most of a core
    themselves on 2 cores."""

    def __init__(self, count: int, timeout: float = 60.0):
        self.context = Context()
        rclpy.init(context=self.context)
        self.responses = ResponseLoop(self.context, "mace_closed_loop")
        self.clients = [self.responses.create_client(GetPositionIK, "/compute_ik") for _ in range(count)]
        self.responses.start()
        for client in self.clients:
            if not client.wait_for_service(timeout_sec=timeout):
                raise TimeoutError(f"service {client.srv_name} not available after {timeout} s")

    def run(self, k: int, targets: np.ndarray, timeout_s: float, seconds: float) -> tuple[list[tuple], float, float]:
        """The first `k` clients in closed loop for `seconds`: (round trip or None, response or None,
        target) per request, the wall time and this process's CPU seconds meanwhile. A request without a
        reply 5 s after the end counts as none."""
        records: list[tuple] = []
        lock, finished = threading.Lock(), threading.Event()
        running = [k]
        stop_at = time.perf_counter() + seconds

        def send(i: int, n: int) -> None:
            target = targets[(i * 7 + n) % len(targets)]
            request = compute_ik_request(target, timeout_s)
            sent = time.perf_counter()
            future = self.clients[i].call_async(request)
            future.add_done_callback(lambda f: answered(i, n, sent, target, f))

        def answered(i: int, n: int, sent: float, target: np.ndarray, future) -> None:
            now = time.perf_counter()
            with lock:
                records.append((now - sent, future.result(), target))
            if now < stop_at:
                send(i, n + 1)
                return
            with lock:
                running[0] -= 1
                if not running[0]:
                    finished.set()

        cpu, started = os.times(), time.perf_counter()
        for i in range(k):
            send(i, 0)
        finished.wait(seconds + 5.0)
        elapsed, used = time.perf_counter() - started, os.times()
        with lock:
            records += [(None, None, None)] * running[0]
        return records, elapsed, (used.user + used.system) - (cpu.user + cpu.system)

    def close(self) -> None:
        self.responses.stop()
        rclpy.try_shutdown(context=self.context)


def closed_loop(scene: Scene, s: ContentionSettings) -> dict[int, dict]:
    """Per client count: that many clients sending compute_ik again as soon as they have an answer, for
    `duration_s`; answers judged by the oracle in the scene version they name."""
    installer, clients = IKClient(timeout=60), ClosedLoopClients(max(s.client_counts))
    try:
        version = _install(installer, scene)
        oracle, targets = Oracle(scene.obstacles), scene.targets.numpy()
        out = {}
        for k in s.client_counts:
            records, elapsed, cpu_s = clients.run(k, targets, s.timeout_s, s.duration_s)
            calls = []
            for round_trip, response, target in records:
                if response is None:
                    calls.append(Call("compute_ik", None, s.timeout_s + 5.0, 0, 0))
                    continue
                code, found = response.error_code.val, SCENE_IN_MESSAGE.search(response.error_code.message)
                # An answer naming another scene version than the one installed is a false claim.
                valid = code == SUCCESS and found is not None and int(found.group(1)) == version and \
                    oracle.valid_one(arm_config(response.solution.joint_state), target)
                calls.append(Call("compute_ik", code, round_trip, int(code == SUCCESS), int(valid), response.error_code.message))
            row = summarise(calls, s.timeout_s)
            row.update(clients=k, elapsed_s=elapsed, requests_per_s=len(calls) / elapsed, client_cpu=cpu_s / elapsed,
                       goodput_per_s=sum(c.success(s.timeout_s) for c in calls) / elapsed,
                       timed_out=sum(c.code == MoveItErrorCodes.TIMED_OUT for c in calls) / max(len(calls), 1))
            out[k] = row
            print(f"  closed loop, {k} clients: goodput {row['goodput_per_s']:.1f}/s, success {row['success']:.0%}, "
                  f"clients' CPU {row['client_cpu']:.2f} cores", flush=True)
        return out
    finally:
        clients.close()
        installer.close()


def versus_quiet(conditions: dict[str, dict]) -> None:
    """Add each condition's success relative to quiet's: over all scenes, and its lowest scene (the
    target holds in every scene; a scene where quiet found nothing has no ratio)."""
    quiet = conditions.get("quiet")
    for row in conditions.values():
        row["vs_quiet"] = {}
        for kind in KINDS:
            if quiet is None:
                row["vs_quiet"][kind] = {"all": None, "lowest": None, "lowest_scene": None}
                continue
            base = quiet["all"][kind]["success"]
            ratios = {scene: r[kind]["success"] / quiet["scenes"][scene][kind]["success"]
                      for scene, r in row["scenes"].items() if quiet["scenes"][scene][kind]["success"] > 0}
            lowest = min(ratios, key=ratios.get, default=None)
            row["vs_quiet"][kind] = {"all": row["all"][kind]["success"] / base if base else None,
                                     "lowest": ratios.get(lowest), "lowest_scene": lowest}


def goodput_ratio(loop: dict[int, dict], s: ContentionSettings) -> float | None:
    """Goodput of the bar's many clients over its few (None: a count not run)."""
    many, few, _ = s.goodput_bar
    if many not in loop or few not in loop:
        return None
    base = loop[few]["goodput_per_s"]
    return loop[many]["goodput_per_s"] / base if base else float("nan")


def verdicts(results: dict, s: ContentionSettings) -> dict:
    """Issue 15's targets read off the measured rows: per condition, the closed loop's goodput, and
    false claims everywhere."""
    out: dict[str, str] = {}
    for name, row in results["conditions"].items():
        bar, lowest = CONDITIONS[name].min_vs_quiet, row["vs_quiet"]["compute_ik"]["lowest"]
        if bar is not None:
            out[name] = "-" if lowest is None else ("meets" if lowest >= bar else "misses")
    loop = results["closed_loop"]
    ratio = goodput_ratio(loop, s)
    if ratio is not None:
        out["goodput"] = "meets" if ratio >= s.goodput_bar[2] else "misses"
    for name, row in results["conditions"].items():
        many = row.get("many_answers")
        if many is not None:
            out[f"many answers, {name}"] = "meets" if many["answered"] == 1.0 and many["late"] == 0.0 else "misses"
    false = sum(r[kind]["false_claims"] for row in results["conditions"].values() for r in row["scenes"].values() for kind in KINDS)
    false += sum(row["many_answers"]["false_claims"] for row in results["conditions"].values() if "many_answers" in row)
    false += sum(r["false_claims"] for r in loop.values())
    out["false claims"] = "meets" if false == 0 else f"misses ({false})"
    return out


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None or not np.isfinite(value) else format(value, spec)


def _quantiles(ms: dict[str, float]) -> str:
    return " / ".join(_fmt(ms[f"p{q}"], ".0f") for q in QUANTILES)


def _codes(codes: dict[str, int]) -> str:
    return ", ".join(f"{name} {n}" for name, n in codes.items())


def tables(results: dict, s: ContentionSettings) -> str:
    """The summary per condition, the closed loop, the verdicts, then every condition and scene."""
    kind_name = {"compute_ik": "compute_ik", "sample_ik": f"sample_ik({s.sample_n})"}
    q = "/".join(f"p{v}" for v in QUANTILES)
    judged = results["verdicts"]
    lines = ["| condition | compute_ik success | vs quiet | lowest scene vs quiet | sample_ik success | vs quiet | late (compute / sample) | "
             "false claims | load average (1 min) | target: compute_ik vs quiet in every scene |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, row in results["conditions"].items():
        c, m, v = row["all"]["compute_ik"], row["all"]["sample_ik"], row["vs_quiet"]
        low = v["compute_ik"]
        bar = CONDITIONS[name].min_vs_quiet
        lines.append(f"| {name} | {c['success']:.1%} | {_fmt(low['all'], '.2f')} | {_fmt(low['lowest'], '.2f')} "
                     f"({low['lowest_scene'] or '-'}) | {m['success']:.1%} | {_fmt(v['sample_ik']['all'], '.2f')} | "
                     f"{c['late']:.1%} / {m['late']:.1%} | {c['false_claims'] + m['false_claims']} | {row['load_average_1min']:.1f} | "
                     f"{'-' if bar is None else f'>= {bar:.2f}: {judged[name]}'} |")
    loop = results["closed_loop"]
    if loop:
        lines += ["", f"Closed loop on `{s.loop_scene}` (quiet, compute_ik, {s.timeout_s:g} s timeouts, {s.duration_s:g} s per count):", "",
                  f"| clients | requests | requests/s | goodput (valid answers/s) | success | TIMED_OUT (shed or out of time) | late | "
                  f"round trip {q} ms | codes | false claims | clients' CPU (cores) |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        for k, x in loop.items():
            lines.append(f"| {k} | {x['calls']} | {x['requests_per_s']:.1f} | {x['goodput_per_s']:.1f} | {x['success']:.1%} | "
                         f"{x['timed_out']:.1%} | {x['late']:.1%} | {_quantiles(x['round_trip_ms'])} | {_codes(x['codes'])} | "
                         f"{x['false_claims']} | {x.get('client_cpu', float('nan')):.2f} |")
    ratio = goodput_ratio(loop, s)
    if ratio is not None:
        many, few, bar = s.goodput_bar
        lines += ["", f"Goodput of {many} clients / {few}: {_fmt(ratio, '.2f')}x (target: >= {bar:g}x): {judged['goodput']}."]
    many_rows = [(name, row["many_answers"]) for name, row in results["conditions"].items() if "many_answers" in row]
    if many_rows:
        n, timeout_s = s.many
        lines += ["", f"Many answers: `sample_ik({n})` at a {timeout_s:g} s timeout on every `{s.many_scene}` goal (target: "
                  f"SUCCESS with a valid answer in every call, none later than timeout + {LATE_S * 1e3:.0f} ms):", "",
                  f"| condition | calls | SUCCESS with a valid answer, by timeout + {LATE_S * 1e3:.0f} ms | within the timeout | late | "
                  f"valid answers (median) | round trip {q} ms | codes | false claims | target |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for name, m in many_rows:
            lines.append(f"| {name} | {m['calls']} | {m['answered']:.1%} | {m['success']:.1%} | {m['late']:.1%} | {_fmt(m['answers_median'], '.0f')} | "
                         f"{_quantiles(m['round_trip_ms'])} | {_codes(m['codes'])} | {m['false_claims']} | {judged[f'many answers, {name}']} |")
    lines += ["", f"False claims, everywhere (target: 0): {judged['false claims']}.", "",
              f"| condition | scene | call | calls | success | ttf {q} ms | round trip {q} ms | late | codes | false claims |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for name, row in results["conditions"].items():
        for scene, r in [*row["scenes"].items(), ("all scenes", row["all"])]:
            for kind in KINDS:
                x = r[kind]
                lines.append(f"| {name} | {scene} | {kind_name[kind]} | {x['calls']} | {x['success']:.1%} | {_quantiles(x['ttf_ms'])} | "
                             f"{_quantiles(x['round_trip_ms'])} | {x['late']:.1%} | {_codes(x['codes'])} | {x['false_claims']} |")
    return "\n".join(lines)


def run(report_dir: str | os.PathLike = "bench/reports", settings: ContentionSettings = ContentionSettings()) -> dict:
    s = settings
    unknown = set(s.conditions) - set(CONDITIONS)
    if unknown:
        raise ValueError(f"unknown conditions {sorted(unknown)}; known: {list(CONDITIONS)}")
    started = time.perf_counter()
    scenes = {name: load_scene(name) for name in dict.fromkeys([*s.scenes, s.loop_scene, s.many_scene])}
    oracles = {name: Oracle(scenes[name].obstacles) for name in dict.fromkeys([*s.scenes, s.many_scene])}
    results: dict = {"conditions": {}, "closed_loop": {}, "nodes": {}}
    for pinned in (False, True):  # one node for the unpinned conditions and the closed loop, a pinned one after
        names = [name for name in s.conditions if CONDITIONS[name].pinned == pinned]
        loop = not pinned and bool(s.client_counts)
        if not names and not loop:
            continue
        with running_server(POSITION_ONLY, prefix=PIN if pinned else ()) as (proc, client):
            try:
                _warm_up(client, scenes[s.loop_scene], s)
                for name in names:
                    results["conditions"][name] = bench_condition(name, client, scenes, oracles, s)
                if loop:
                    results["closed_loop"] = closed_loop(scenes[s.loop_scene], s)
            finally:
                alive = proc.alive()
                log = proc.stop()
        results["nodes"]["pinned" if pinned else "default"] = {"alive_to_the_end": alive and "Traceback" not in log, "log_tail": log[-1500:]}
    results["conditions"] = {name: results["conditions"][name] for name in s.conditions}  # in the order asked
    versus_quiet(results["conditions"])
    results["verdicts"] = verdicts(results, s)
    text = tables(results, s)
    print(text)
    elapsed = time.perf_counter() - started
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores ({len(os.sched_getaffinity(0))} usable)"
    data = {"settings": asdict(s), "machine": machine, "elapsed_s": elapsed, **results}
    logs = "\n\n".join(f"Node log tail ({name}):\n\n```\n{node['log_tail']}\n```" for name, node in results["nodes"].items())
    write_report(
        report_dir, "contention", data,
        f"# Contention benchmark: the node beside CPU-bound work and many clients\n\n"
        f"`mace-ros bench contention` on {machine}; {elapsed:.0f} s. `ik_server` ran as a subprocess "
        f"({' '.join(POSITION_ONLY)}), every call a round trip through rclpy from this process. Conditions: quiet; "
        f"1 and 2 CPU-bound processes (`python -c 'while True: pass'`) started once the node was up and killed at the "
        f"condition's end; pinned: the node started under `{' '.join(PIN)}` (its `solver_cpus` then sees one CPU; this "
        f"process is not pinned). A fresh node first answers {s.warmup_goals} unrecorded goals of `{s.loop_scene}`. "
        f"Per scene, its first {s.goals or 'all'} certified goals, {s.rounds} rounds over them, each goal with compute_ik and sample_ik({s.sample_n}) at a "
        f"{s.timeout_s:g} s timeout. Every returned solution is judged by `bench.oracle` (Pinocchio + Coal, "
        f"official meshes, zero padding, 1 mm): an invalid one is a false claim.\n\n"
        f"Success: an oracle-valid answer in a reply within the timeout. ttf: the round trip of a reply holding a valid "
        f"answer (sample_ik's answers arrive together). Late: a reply after timeout + {LATE_S * 1e3:.0f} ms, or none. "
        f"vs quiet: success over quiet's success, over all scenes and in the lowest scene (the targets hold in "
        f"every scene). Closed loop: each client its own ROS service client, all on one node of this process spun by one "
        f"executor thread, each sending again from its reply's callback (a load generator that costs the node's CPU "
        f"little: its own use is the last column); goodput = oracle-valid answers within the timeout per second.\n\n{text}\n\n{logs}\n",
    )
    return data
