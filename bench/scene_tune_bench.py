"""`mace-ros bench scene-tune`: does a scene that stays get easier? compute_ik and sample_ik(16) at 0.1 s
on a scene's certified goals with the prior, then after 10, 30 and 120 s of `~/tune_scene`, through the
node; the DLS peer beside them on the same goals. Every answer judged by the independent oracle.

The tune draws its targets at random in the scene's goal region (as a cell that knows where its work
is would ask); the certified goals are never among them, and background tuning is off so that the
tuning time is the action's alone.
"""

from __future__ import annotations

import platform
import statistics
import time

import numpy as np
import torch

from bench import publish
from bench.oracle import Oracle, arm_config
from bench.peers import DLSPeer, count_distinct
from bench.scenes import load_scene
from bench.server import POSITION_ONLY, running_server
from mace_ros.ros.client import IKClient, scene_objects
from mace_ros.world.collision import CollisionWorld
from mace_ros.world.robot import RobotModel

# The hardest scenes whose goals the independent certifier certifies (tunnel and back_cubby: a few
# hundred to a few thousand random restarts a goal, half the drawn goals not within 3,000), then two
# of moderate clearance and an easy one: the scene model must not make those worse.
SCENES = ("tunnel", "back_cubby", "slot", "side_box", "shelf")
HARD_BELOW = 0.60  # a scene is hard where compute_ik with the prior solves less than this within 0.1 s
STAGES_S = (10.0, 30.0, 120.0)  # cumulative tuning time at each evaluation
TIMEOUT_S = 0.1
SAMPLES = 16


def _evaluate(client: IKClient, scene, oracle: Oracle) -> dict:
    """compute_ik success and median round trip of valid answers; sample_ik(16)'s distinct valid answers per goal."""
    valid, times, distinct, served = 0, [], [], 0
    for goal in scene.targets.tolist():
        start = time.perf_counter()
        answer = client.compute_ik(goal, timeout=TIMEOUT_S)
        elapsed = time.perf_counter() - start
        if answer.error_code.val == 1 and bool(oracle.valid(arm_config(answer.solution.joint_state), goal)):
            valid += 1
            times.append(elapsed * 1e3)
        many = client.sample_ik(goal, num_solutions=SAMPLES, timeout=TIMEOUT_S)
        served += "scene model" in many.error_code.message
        good = [q for q in (arm_config(js) for js in many.solutions) if bool(oracle.valid(q, goal))]
        distinct.append(count_distinct(good))
    n = len(scene.targets)
    return {"success": valid / n, "median_ms": statistics.median(times) if times else float("nan"),
            "distinct": float(np.mean(distinct)), "scene_model_share": served / n}


def _peer(world: CollisionWorld, scene, oracle: Oracle) -> float:
    peer, g = DLSPeer(world), torch.Generator().manual_seed(0)
    solved = 0
    for goal in scene.targets.tolist():
        run = peer.solve(torch.tensor(goal), TIMEOUT_S, g, first_only=True)
        solved += bool(run.solutions) and bool(oracle.valid(run.solutions[0], goal))
    return solved / len(scene.targets)


def _scene_row(client: IKClient, world: CollisionWorld, name: str) -> dict:
    """One scene: its goals with the prior, then after each stage's cumulative tuning; the peer beside them."""
    scene = load_scene(name)
    scene.install(world)
    client.clear()
    client.apply(scene_objects(scene.obstacles))
    oracle = Oracle(scene.obstacles)
    low, high = scene.regions[0]
    for goal in scene.targets[:5].tolist():  # warm-up: the node's cost model learns this machine
        client.compute_ik(goal, timeout=TIMEOUT_S)
    row = {"scene": name, "goals": len(scene.targets), "peer_success": _peer(world, scene, oracle),
           "stages": [{"tuned_s": 0.0, **_evaluate(client, scene, oracle)}],
           "prior_again": _evaluate(client, scene, oracle)}  # the same measure twice: how far it moves untuned
    print(f"{name}: prior {row['stages'][0]}, peer DLS {row['peer_success']:.0%}", flush=True)
    tuned = 0.0
    for total in STAGES_S:
        accepted, _, result = client.tune_scene(low, high, time_budget=total - tuned, timeout=total + 300)
        assert accepted, "tune_scene refused"
        tuned = total
        stage = {"tuned_s": total, "iterations": result.iterations, "validation_before": result.success_before,
                 "validation_after": result.success_after, "message": result.error_code.message, **_evaluate(client, scene, oracle)}
        row["stages"].append(stage)
        print(f"{name}: after {total:.0f} s {stage}", flush=True)
    return row


def run(report_dir: str = "bench/reports", scenes: tuple[str, ...] = SCENES) -> dict:
    started = time.perf_counter()
    torch.set_num_threads(1)
    world = CollisionWorld(RobotModel.from_config())  # the peer's
    results: dict = {"machine": f"{platform.machine()}, {torch.__version__}", "rows": []}
    try:
        with running_server([*POSITION_ONLY, "-p", "scene_tuning:=false"]) as (server, client):
            try:
                results["rows"] = [_scene_row(client, world, name) for name in scenes]
            finally:
                server.stop()
    finally:
        world.close()
    return publish(report_dir, "scene_tune", results, started, tables)


def tables(results: dict) -> str:
    lines = [
        "# Scene tuning: the same scene's certified goals before and after `~/tune_scene`",
        "",
        f"`mace-ros bench scene-tune` on {results['machine']}; {results['elapsed_s']:.0f} s. `ik_server` as a subprocess (position only,",
        f"background scene tuning off), every call a round trip through rclpy at {TIMEOUT_S} s. Tuning targets: random points of the",
        "scene's goal region, never the certified goals. Valid: the independent oracle (Pinocchio + Coal, zero padding).",
        f"Peer: random-restart DLS in process with the node's exact check, {TIMEOUT_S} s a goal.",
        "",
        "| scene | tuned s | iterations | compute_ik success | median ms | sample_ik(16) distinct valid | sample_ik answers from the scene model | "
        "validation raw valid (before -> after) | peer DLS |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results["rows"]:
        for s in r["stages"]:
            validation = f"{s['validation_before']:.2f} -> {s['validation_after']:.2f}" if "validation_after" in s else "-"
            lines.append(f"| {r['scene']} | {s['tuned_s']:.0f} | {s.get('iterations', '-')} | {s['success']:.0%} | {s['median_ms']:.1f} | "
                         f"{s['distinct']:.1f} | {s['scene_model_share']:.0%} | {validation} | {r['peer_success']:.0%} |")
    lines += ["", "## Against the targets", "",
              f"Hard (the prior solves < {HARD_BELOW:.0%} within {TIMEOUT_S} s): after 30 s, >= 30 points more and >= the peer + 20;"
              " after 120 s, >= 90 %. Otherwise: at every stage, success no lower and median no higher than the prior's, beyond"
              " the difference between two runs of the prior before tuning.", ""]
    lines += [f"- {r['scene']}: {verdict(r)}" for r in results["rows"]]
    lines.append("")
    return "\n".join(lines)


def verdict(row: dict) -> str:
    """The issue's targets for one scene, as the stages measured them (a stage not run is not judged)."""
    prior, *tuned = row["stages"]
    at = {round(s["tuned_s"]): s for s in tuned}
    if prior["success"] < HARD_BELOW:
        checks = []
        if 30 in at:
            gain, over_peer = at[30]["success"] - prior["success"], at[30]["success"] - row["peer_success"]
            checks.append(f"30 s: +{gain * 100:.0f} points, {over_peer * 100:+.0f} over the peer "
                          f"({'met' if gain >= 0.30 and over_peer >= 0.20 else 'missed'})")
        if 120 in at:
            checks.append(f"120 s: {at[120]['success']:.0%} ({'met' if at[120]['success'] >= 0.90 else 'missed'})")
        return f"hard (prior {prior['success']:.0%}); " + "; ".join(checks)
    # "No lower", "no higher": beyond the difference between the prior's two runs (the measure's own spread).
    again = row["prior_again"]
    success_spread, median_spread = abs(again["success"] - prior["success"]), abs(again["median_ms"] - prior["median_ms"])
    worse = [f"{round(s['tuned_s'])} s" for s in tuned if s["success"] < prior["success"] - success_spread]
    slower = [f"{round(s['tuned_s'])} s ({s['median_ms']:.1f} ms)" for s in tuned if s["median_ms"] > prior["median_ms"] + median_spread]
    parts = [f"not hard (prior {prior['success']:.0%}, {prior['median_ms']:.1f} ms; again {again['success']:.0%}, "
             f"{again['median_ms']:.1f} ms)",
             f"success lower at {', '.join(worse)}" if worse else "success no lower",
             f"median higher at {', '.join(slower)}" if slower else "median no higher"]
    return "; ".join(parts) + (" (met)" if not worse and not slower else " (missed)")
