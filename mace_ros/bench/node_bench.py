"""Service round-trip latency of a running `ik_server` subprocess, seen by a real rclpy client."""

from __future__ import annotations

import os
import statistics
import time

import numpy as np

from mace_ros.bench import write_report
from mace_ros.bench.scenes import load_scene
from mace_ros.ros.client import POSITION_ONLY, IKClient, ServerProcess, scene_objects


def _latencies(fn, n: int) -> tuple[list[float], int]:
    times, ok = [], 0
    for i in range(n):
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
        f"client over loopback Fast DDS, {os.cpu_count()} cores. The shelf scene is sent as CollisionObjects first.\n\n{text}\n"
    )
    return results
