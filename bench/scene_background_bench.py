"""`mace-ros bench scene-background`: the node as shipped, asked nothing but compute_ik, in a scene that
stays. Background scene tuning is on by default (`scene_tuning`); this measures what a cell gets from it
without calling `~/tune_scene`: compute_ik at 0.1 s on the scene's certified goals, round after round,
each answer judged by the independent oracle, and the share that a scene model served.

The goals are the requests, and the background job tunes on the recent requests' targets among the
others: these goals are in-sample, as they are for a cell that asks again where it works. Held-out
goals are `bench scene-tune`'s.
"""

from __future__ import annotations

import platform
import statistics
import time

import torch

from bench import publish
from bench.oracle import Oracle, arm_config
from bench.scenes import load_scene
from bench.server import POSITION_ONLY, running_server
from mace_ros.ros.client import IKClient, scene_objects

SCENES = ("long_tunnel",)  # the hard scene of `bench scene-tune`: the prior solves about half of it
ROUNDS = 6
PAUSE_S = 25.0  # between rounds: the background job has the solver to itself then
TIMEOUT_S = 0.1
WARMUP_CALLS = 5  # in free space, before the scene arrives: the node's cost model learns this machine


def _round(client: IKClient, scene, oracle: Oracle) -> dict:
    """compute_ik on every goal: oracle-valid share, median round trip of the valid ones, share served by a scene model."""
    valid, times, served = 0, [], 0
    for goal in scene.targets.tolist():
        start = time.perf_counter()
        answer = client.compute_ik(goal, timeout=TIMEOUT_S)
        elapsed = time.perf_counter() - start
        if answer.error_code.val != 1:
            continue
        served += "scene model" in answer.error_code.message
        if bool(oracle.valid(arm_config(answer.solution.joint_state), goal)):
            valid += 1
            times.append(elapsed * 1e3)
    n = len(scene.targets)
    return {"success": valid / n, "median_ms": statistics.median(times) if times else float("nan"), "scene_model_share": served / n}


def _scene_row(client: IKClient, name: str, rounds: int, pause_s: float) -> dict:
    scene = load_scene(name)
    client.clear()
    for goal in scene.targets[:WARMUP_CALLS].tolist():
        client.compute_ik(goal, timeout=TIMEOUT_S)
    client.apply(scene_objects(scene.obstacles))
    oracle = Oracle(scene.obstacles)
    arrived = time.perf_counter()
    row = {"scene": name, "goals": len(scene.targets), "rounds": []}
    for index in range(rounds):
        if index:
            time.sleep(pause_s)
        at_s = time.perf_counter() - arrived
        row["rounds"].append({"at_s": at_s, **_round(client, scene, oracle)})
        print(f"{name}: round {index} at {at_s:.0f} s {row['rounds'][-1]}", flush=True)
    return row


def run(report_dir: str = "bench/reports", scenes: tuple[str, ...] = SCENES, rounds: int = ROUNDS, pause_s: float = PAUSE_S) -> dict:
    started = time.perf_counter()
    with running_server(POSITION_ONLY) as (_, client):
        rows = [_scene_row(client, name, rounds, pause_s) for name in scenes]
    results = {"machine": f"{platform.machine()}, {torch.__version__}", "rounds": rounds, "pause_s": pause_s, "rows": rows}
    return publish(report_dir, "scene_background", results, started, tables)


def tables(results: dict) -> str:
    lines = [
        "# Background scene tuning: the shipped node in a scene that stays",
        "",
        f"`mace-ros bench scene-background` on {results['machine']}; {results['elapsed_s']:.0f} s. `ik_server` as a subprocess with",
        "its defaults (background scene tuning on) but `position_only_ik`; nothing asks for tuning. The scene arrives at 0 s; each",
        f"round calls compute_ik at {TIMEOUT_S} s on every certified goal, {results['pause_s']:.0f} s apart. Valid: the independent oracle",
        "(Pinocchio + Coal, zero padding). The goals are the requests, so the background job may tune on them: in-sample, as for a",
        "cell that asks again where it works (held-out goals: `bench scene-tune`).",
        "",
        "| scene | round | at s | compute_ik success | median ms | answers from the scene model |",
        "|---|---|---|---|---|---|",
    ]
    for r in results["rows"]:
        for index, s in enumerate(r["rounds"]):
            lines.append(f"| {r['scene']} | {index} | {s['at_s']:.0f} | {s['success']:.0%} | {s['median_ms']:.1f} | {s['scene_model_share']:.0%} |")
    lines.append("")
    return "\n".join(lines)
