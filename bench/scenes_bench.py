"""`mace-ros bench scenes`: the running node on every scene's certified goals, judged by the oracle.

`ik_server` runs as a subprocess and is driven through rclpy, so every time is a round trip. Each
scene is installed as CollisionObjects; for every certified goal the bench calls `compute_ik` and
`~/sample_ik` (0.1 s timeouts) and judges EVERY answer with the independent oracle (Pinocchio + Coal,
official meshes, zero padding): a SUCCESS the oracle rejects is a false claim. The peers
(`bench.peers`) get the same goals and budget in this process, their answers judged the
same way. On the hard scenes it also measures what tuning buys: after a `~/tune`, distinct
oracle-valid answers of `sample_ik(use_tuned=true)` against the prior alone in the same time.
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from bench import write_report
from bench.oracle import Oracle, arm_config
from bench.peers import DISTINCT, DLSPeer, PeerRun, PyBulletPeer, count_distinct
from bench.scenes import HARD_SCENES, SCENE_NAMES, arm_world, by_robot, load_scene
from bench.server import POSITION_ONLY, ServerProcess, arm_args
from mace_ros.ros.client import IKClient, scene_objects
from mace_ros.world.collision import CollisionWorld

SUCCESS = 1  # moveit_msgs/MoveItErrorCodes.SUCCESS


@dataclass(frozen=True)
class ScenesBenchSettings:
    timeout_s: float = 0.1  # per request, and the peers' budget per goal
    sample_n: int = 16
    tune_s: float = 3.0
    tuned_n: int = 32
    tuned_timeout_s: float = 0.5
    tune_goals: int = 5  # per hard scene
    goals: int | None = None  # per scene; None: every certified goal
    # The node's targets (the verdict column reads these).
    min_success: float = 0.99
    max_median_ttf_ms: float = 30.0
    min_distinct_ratio_vs_peer: float = 3.0


@dataclass
class Tally:
    """One method on one scene, over its goals.

    success: a valid answer within the budget; ttf: time to the first valid answer (a compute_ik
    round trip, a peer's first find; not defined for sample_ik, whose answers arrive together);
    distinct valid answers per second of call (not defined for compute_ik's single answer)."""

    success: int = 0
    goals: int = 0
    ttf_s: list[float] = field(default_factory=list)
    call_s: list[float] = field(default_factory=list)
    distinct_per_s: list[float] = field(default_factory=list)
    answers: int = 0
    false_claims: int = 0

    def add(self, ok_within: bool, elapsed_s: float, answers: int, false: int, ttf_s: float | None = None,
            distinct_valid: int | None = None) -> None:
        self.goals += 1
        self.success += ok_within
        self.call_s.append(elapsed_s)
        if ttf_s is not None and np.isfinite(ttf_s):
            self.ttf_s.append(ttf_s)
        if distinct_valid is not None:
            self.distinct_per_s.append(distinct_valid / max(elapsed_s, 1e-9))
        self.answers += answers
        self.false_claims += false

    def summary(self) -> dict:
        def median(values: list[float], scale: float = 1.0) -> float:
            return statistics.median(values) * scale if values else float("nan")

        return {
            "goals": self.goals,
            "success_0.1s": self.success / max(self.goals, 1),
            "median_ttf_ms": median(self.ttf_s, 1e3),
            "median_call_ms": median(self.call_s, 1e3),
            "median_distinct_per_s": median(self.distinct_per_s),
            "answers": self.answers,
            "false_claims": self.false_claims,
        }


def _judge_peer(run: PeerRun, oracle: Oracle, goal: np.ndarray, budget_s: float, tally: Tally) -> None:
    valid = [oracle.valid_one(q, goal) for q in run.solutions]
    first = next((t for t, v in zip(run.found_s, valid) if v), float("nan"))
    tally.add(first <= budget_s, run.elapsed_s, len(valid), valid.count(False), ttf_s=first,
              distinct_valid=count_distinct([q for q, v in zip(run.solutions, valid) if v]))


def _timed(call):
    start = time.perf_counter()
    result = call()
    return result, time.perf_counter() - start


def _sample_valid(client: IKClient, oracle: Oracle, goal: np.ndarray, n: int, timeout_s: float, use_tuned: bool) -> dict:
    """One sample_ik call judged answer by answer."""
    r, rt = _timed(lambda: client.sample_ik(goal.tolist(), num_solutions=n, timeout=timeout_s, use_tuned=use_tuned))
    configs = [arm_config(js, oracle.robot.arm_joints) for js in r.solutions] if r.error_code.val == SUCCESS else []
    valid = [q for q in configs if oracle.valid_one(q, goal)]
    return {"round_trip_s": rt, "answers": len(configs), "valid": valid, "false": len(configs) - len(valid),
            "distinct_valid": count_distinct(valid), "message": r.error_code.message}


def bench_scene(name: str, client: IKClient, world: CollisionWorld, settings: ScenesBenchSettings) -> dict:
    scene = load_scene(name)
    goals = scene.targets.double().numpy()[: settings.goals]
    oracle = scene.oracle()
    scene.install(world)
    client.clear()
    applied = client.apply(scene_objects(scene.obstacles))
    if not applied.success:
        raise RuntimeError(f"the node refused scene {name}: {applied.message}")
    tallies = {m: Tally() for m in ("node compute_ik", f"node sample_ik {settings.sample_n}", "peer DLS", "peer PyBullet")}
    dls, pybullet = DLSPeer(world), PyBulletPeer(world)
    generator, rng = torch.Generator().manual_seed(0), np.random.default_rng(0)
    budget = settings.timeout_s
    for goal in goals:
        r, rt = _timed(lambda: client.compute_ik(goal.tolist(), timeout=budget))
        claimed = r.error_code.val == SUCCESS
        valid = claimed and oracle.valid_one(arm_config(r.solution.joint_state, oracle.robot.arm_joints), goal)
        tallies["node compute_ik"].add(valid and rt <= budget, rt, int(claimed), int(claimed and not valid),
                                       ttf_s=rt if valid else None)
        s = _sample_valid(client, oracle, goal, settings.sample_n, budget, use_tuned=True)
        # A sample_ik call may use its whole timeout to collect answers: success is a valid one among them.
        tallies[f"node sample_ik {settings.sample_n}"].add(s["distinct_valid"] > 0, s["round_trip_s"], s["answers"], s["false"],
                                                          distinct_valid=s["distinct_valid"])
        target = torch.as_tensor(goal, dtype=world.robot.dtype)
        _judge_peer(dls.solve(target, budget, generator), oracle, goal, budget, tallies["peer DLS"])
        _judge_peer(pybullet.solve(target, budget, rng), oracle, goal, budget, tallies["peer PyBullet"])
    pybullet.close()
    out = {"goals": len(goals), "drawn": scene.drawn, "methods": {m: t.summary() for m, t in tallies.items()}}
    print(f"  {name}: " + ", ".join(f"{m} {t['success_0.1s']:.2f}" for m, t in out["methods"].items()), flush=True)
    if name in HARD_SCENES:
        out["tuning"] = tuning(client, oracle, goals[: settings.tune_goals], settings)
    return out


def tuning(client: IKClient, oracle: Oracle, goals: np.ndarray, settings: ScenesBenchSettings) -> list[dict]:
    """Per goal: distinct oracle-valid answers of the prior alone, then of the posterior after a tune."""
    rows = []
    for goal in goals:
        prior = _sample_valid(client, oracle, goal, settings.tuned_n, settings.tuned_timeout_s, use_tuned=False)
        accepted, _, result = client.tune(goal.tolist(), time_budget=settings.tune_s)
        tuned = _sample_valid(client, oracle, goal, settings.tuned_n, settings.tuned_timeout_s, use_tuned=True)
        rows.append({
            "goal": goal.tolist(), "tune_accepted": accepted,
            "tune_success_rate": result.success_rate if result else None,
            "tune_message": result.error_code.message if result else "",
            "tuned_distinct_valid": tuned["distinct_valid"], "tuned_false": tuned["false"], "tuned_message": tuned["message"],
            "tuned_call_s": tuned["round_trip_s"], "prior_distinct_valid": prior["distinct_valid"], "prior_false": prior["false"],
            "prior_call_s": prior["round_trip_s"], "prior_message": prior["message"],
        })
        print(f"    tune {goal.round(3).tolist()}: tuned {tuned['distinct_valid']} vs prior {prior['distinct_valid']} distinct valid", flush=True)
    return rows


def _fmt(v: float, spec: str) -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


def _verdict(name: str, methods: dict, settings: ScenesBenchSettings) -> str:
    """Issue 7's bar, read off the measured node compute_ik and sample_ik rows."""
    node, sample = methods["node compute_ik"], methods[f"node sample_ik {settings.sample_n}"]
    misses = []
    if node["success_0.1s"] < settings.min_success:
        misses.append("success")
    if not node["median_ttf_ms"] <= settings.max_median_ttf_ms:
        misses.append("ttf")
    if node["false_claims"] + sample["false_claims"]:
        misses.append("false claims")
    if name in HARD_SCENES:
        peers = [methods["peer DLS"], methods["peer PyBullet"]]
        if node["success_0.1s"] < max(p["success_0.1s"] for p in peers):
            misses.append("< best peer success")
        best_rate = max(p["median_distinct_per_s"] for p in peers)
        rate = sample["median_distinct_per_s"]
        if not (rate > 0 and rate >= settings.min_distinct_ratio_vs_peer * best_rate):  # 0 vs 0 is no win
            misses.append(f"< {settings.min_distinct_ratio_vs_peer:g}x peer distinct/s")
    return "meets" if not misses else "misses: " + ", ".join(misses)


def tables(results: dict, settings: ScenesBenchSettings) -> str:
    lines = ["| scene | certified / drawn | method | success within 0.1 s | median ttf ms | median call ms | distinct valid /s (median) | answers | false claims |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, row in results.items():
        for method, r in row["methods"].items():
            lines.append(f"| {name} | {row['goals']} / {row['drawn'] or '-'} | {method} | {r['success_0.1s']:.3f} | {_fmt(r['median_ttf_ms'], '.1f')} | "
                         f"{_fmt(r['median_call_ms'], '.1f')} | {_fmt(r['median_distinct_per_s'], '.0f')} | {r['answers']} | {r['false_claims']} |")
    lines += ["", "| scene | verdict (node vs the target) |", "|---|---|"]
    lines += [f"| {name} | {_verdict(name, row['methods'], settings)} |" for name, row in results.items()]
    tuned_rows = [(name, t) for name, row in results.items() for t in row.get("tuning", [])]
    if tuned_rows:
        lines += ["", f"After a {settings.tune_s:g} s `~/tune`: distinct oracle-valid answers of `sample_ik({settings.tuned_n}, "
                  f"{settings.tuned_timeout_s:g} s)`, tuned posterior vs the prior alone", "",
                  "| scene | goal | tune success rate (reported) | tuned | its call s | prior | its call s | false claims |",
                  "|---|---|---|---|---|---|---|---|"]
        for name, t in tuned_rows:
            lines.append(f"| {name} | {[round(v, 3) for v in t['goal']]} | {_fmt(t['tune_success_rate'], '.2f')} | "
                         f"{t['tuned_distinct_valid']} | {t['tuned_call_s']:.2f} | {t['prior_distinct_valid']} | {t['prior_call_s']:.2f} | "
                         f"{t['tuned_false'] + t['prior_false']} |")
        tuned = [t["tuned_distinct_valid"] for _, t in tuned_rows]
        prior = [t["prior_distinct_valid"] for _, t in tuned_rows]
        share = sum(v >= settings.tuned_n // 2 for v in tuned) / len(tuned)
        ratio = sum(tuned) / max(sum(prior), 1)
        bar = "meets" if share >= 0.9 and ratio >= 2 else "misses"
        lines += ["", f"Goals with >= {settings.tuned_n // 2} tuned answers: {share:.0%}; total tuned {sum(tuned)} vs prior "
                  f"{sum(prior)} ({ratio:.2f}x); the target (>= {settings.tuned_n // 2} on >= 90 % of goals, >= 2x the prior): {bar}. "
                  f"A call stops at {settings.tuned_n} answers, so where both reach it the call times tell them apart."]
    return "\n".join(lines)


def run(report_dir: str | os.PathLike = "bench/reports", settings: ScenesBenchSettings = ScenesBenchSettings(),
        scenes: tuple[str, ...] = SCENE_NAMES, server_args: tuple[str, ...] = POSITION_ONLY) -> dict:
    torch.set_num_threads(1)  # the node has its own threads; the peers run one at a time here
    started = time.perf_counter()
    results, log = {}, ""
    arms = by_robot(scenes)
    for robot_name, names in arms.items():  # one node per arm, started for it
        world = arm_world(robot_name)
        server = ServerProcess(arm_args(robot_name, server_args))
        try:
            client = IKClient(timeout=120)
            try:
                for name in names:
                    results[name] = bench_scene(name, client, world, settings)
            finally:
                client.close()
        finally:
            log += server.stop()
    report = "scenes" if list(arms) == ["panda"] else "scenes_" + "_".join(arms)
    text = tables(results, settings)
    print(text)
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}"
    write_report(
        report_dir, report, {"settings": asdict(settings), "machine": machine, "server_args": list(server_args), "scenes": results},
        f"# Scenes benchmark: the node on certified goals, judged by an independent oracle\n\n"
        f"`mace-ros bench scenes` on {machine}; {time.perf_counter() - started:.0f} s. `ik_server` ran as a subprocess "
        f"({' '.join(server_args) or 'default parameters'}) and every call is a round trip through rclpy. Goals were drawn "
        f"uniformly in each scene's region and certified by `bench.certify` (random-restart DLS on Pinocchio); "
        f"every answer, the node's and the peers', is judged by `bench.oracle` (Pinocchio + Coal on the arm's official "
        f"meshes and SRDF, zero padding, tolerance 1 mm; arms: {', '.join(arms)}). A false claim is a SUCCESS the oracle rejects.\n\n"
        f"Node rows: compute_ik and sample_ik({settings.sample_n}) with a {settings.timeout_s:g} s timeout. compute_ik: success = "
        f"a valid answer within {settings.timeout_s:g} s of round trip, ttf = the round trip of a valid answer. sample_ik: "
        f"success = a valid answer among those returned, distinct = oracle-valid answers more than {DISTINCT} rad apart, per "
        f"second of round trip. Peers: {settings.timeout_s:g} s per goal, the node's exact check (`CollisionWorld.verify`, "
        f"padding 0) to accept, ttf = first valid answer, distinct per second of budget.\n\n{text}\n\nNode log tail:\n\n```\n{log[-1500:]}\n```\n",
    )
    return results
