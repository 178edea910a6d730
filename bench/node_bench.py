"""Service round-trip latency of a running `ik_server` subprocess, seen by a real rclpy client: IK calls
(compute_ik is moveit_msgs', sample_ik the project's), and scene edits through the project's service
and MoveIt's planning scene (service and topic), each timed until the next request sees it."""

from __future__ import annotations

import os
import statistics
import time

import numpy as np

from bench import write_report
from bench.scenes import load_scene
from moveit_msgs.msg import CollisionObject, PlanningScene, PlanningSceneComponents

from bench.server import POSITION_ONLY, ServerProcess
from mace_ros.ros.client import IKClient, box_object, scene_objects
from mace_ros.ros.planning_scene import world_diff

PROBE = (-0.4, 0.4, 0.3)  # the edited box's centre: clear of every scene's goals


def _diff(operation: bytes) -> PlanningScene:
    return world_diff([box_object("probe", (0.1, 0.1, 0.1), PROBE, operation=operation)])


def _in_effect(client: IKClient, present: bool) -> bool:
    """Does the next request see the edit? A target inside the box is refused while it is there."""
    message = client.compute_ik(PROBE, timeout=0.05).error_code.message
    return ("inside obstacle 'probe'" in message) == present


def _until_seen(client: IKClient, present: bool, limit_s: float = 2.0) -> bool:
    """Poll the scene until the box is (or is no longer) there; False after `limit_s`."""
    end = time.perf_counter() + limit_s
    while time.perf_counter() < end:
        names = [o.id for o in client.planning_scene(PlanningSceneComponents.WORLD_OBJECT_NAMES).world.collision_objects]
        if ("probe" in names) == present:
            return True
        time.sleep(0.002)
    return False


def _latencies(fn, n: int, pace_s: float = 0.0) -> tuple[list[float], int]:
    """Time n calls of fn(i) -> success; `pace_s`: an untimed pause before each (a stream's period)."""
    times, ok = [], 0
    for i in range(n):
        time.sleep(pace_s)
        start = time.perf_counter()
        ok += fn(i)
        times.append(time.perf_counter() - start)
    return times, ok


def run(report_dir: str | os.PathLike = "bench/reports", calls: int = 40) -> dict:
    server = ServerProcess(POSITION_ONLY)
    results = {}
    try:
        client = IKClient(timeout=120)
        for scene_name in ("free", "shelf"):
            scene = load_scene(scene_name)
            client.clear()
            client.apply(scene_objects(scene.obstacles))
            targets = scene.targets.tolist()
            rows = {}
            rows["ping (empty apply)"] = _latencies(lambda i: client.apply([]).success, calls)
            rows["compute_ik (timeout 0.1 s)"] = _latencies(
                lambda i: client.compute_ik(targets[i % len(targets)], timeout=0.1).error_code.val == 1, calls)
            rows["sample_ik 8 (timeout 0.1 s)"] = _latencies(
                lambda i: client.sample_ik(targets[i % len(targets)], num_solutions=8, timeout=0.1).error_code.val == 1, calls)
            # Scene edits, adding and removing a box in turn; success: the next request sees the edit.
            ops = (CollisionObject.ADD, CollisionObject.REMOVE)
            rows["~/apply_collision_objects, then in effect"] = _latencies(
                lambda i: client.apply([box_object("probe", (0.1, 0.1, 0.1), PROBE, operation=ops[i % 2])]).success
                and _in_effect(client, i % 2 == 0), calls)
            rows["apply_planning_scene (moveit_msgs), then in effect"] = _latencies(
                lambda i: client.apply_planning_scene(_diff(ops[i % 2])) and _in_effect(client, i % 2 == 0), calls)
            # At a scene stream's pace (10 Hz): back-to-back bursts meet DDS repair delays of up to ~0.7 s here.
            rows["planning_scene diff at 10 Hz, until get_planning_scene shows it"] = _latencies(
                lambda i: client.scene_pub.publish(_diff(ops[i % 2])) is None and _until_seen(client, i % 2 == 0), calls, pace_s=0.1)
            results[scene_name] = {
                name: {"median_ms": statistics.median(t) * 1e3, "p95_ms": float(np.percentile(t, 95)) * 1e3, "success": ok / calls}
                for name, (t, ok) in rows.items()
            }
        client.close()
    finally:
        server.stop()
    lines = ["| scene | call | median ms | p95 ms | SUCCESS rate |", "|---|---|---|---|---|"]
    for scene_name, rows in results.items():
        for name, r in rows.items():
            lines.append(f"| {scene_name} | {name} | {r['median_ms']:.1f} | {r['p95_ms']:.1f} | {r['success']:.2f} |")
    text = "\n".join(lines)
    print(text)
    write_report(
        report_dir, "node", results,
        f"# Node round-trip latency\n\n`mace-ros bench node`: `ik_server` as a subprocess, {calls} calls each from one rclpy "
        f"client over loopback Fast DDS, {os.cpu_count()} cores. The shelf scene is sent as CollisionObjects first. compute_ik "
        f"is `moveit_msgs/srv/GetPositionIK`; scene rows add and remove a box in turn and count a success when the next "
        f"request sees the edit (the topic row: until `get_planning_scene` shows it, a round trip per poll).\n\n{text}\n"
    )
    return results
